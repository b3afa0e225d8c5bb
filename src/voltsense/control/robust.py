"""The robust (Bertsimas–Sim) voltage controller of docs/method.md.

:class:`RobustController` is formulated once for its plants and measured nodes and
re-solved every cycle with new coefficients, half-widths, measurements and forecasts.
``xi = 0`` is the non-robust controller; the ``oracle`` is the same QP fed with the true
coefficients and zero half-widths.

Two additions to the paper's formulation keep the robust controller acting when the
intervals are wide (issue 9; measured in ``docs/control.md``), both on by default:

- ``sign_prior``: the coefficient intervals are cut at 0 (an injection never lowers a
  voltage, :mod:`voltsense.control.uncertainty`), so a curtailment is never assumed to
  raise the voltage;
- ``nominal_floor``: the nominal (non-robust) prediction must meet the limits too, its
  slack costing ``nominal_weight`` times the robust slack's (1 by default: the controller
  minimises the worst-case plus the nominal violation, so it acts where no action provably
  helps, and a move that only the nominal estimate supports must pay for its worst case).
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Sequence
from typing import Any, Literal, NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from voltsense.control.backends import (
    BackendResult,
    ClarabelBackend,
    CvxpyBackend,
    OsqpBackend,
    QPBackend,
)
from voltsense.control.local import LocalSettings
from voltsense.control.standard_form import Capability, CycleData, StandardForm
from voltsense.control.types import ControlInputs, PlantSpec, Setpoints, Status
from voltsense.control.uncertainty import intervals
from voltsense.errors import ConfigError, InputDataError

__all__ = ["RobustController", "check_inputs_match", "predict_voltage"]

logger = logging.getLogger(__name__)

FloatArray = NDArray[np.float64]
Formulation = Literal["direct", "cvxpy"]
SolverName = Literal["clarabel", "osqp"]

DEFAULT_PENALTY = 1.0e7
"""Slack cost [kW² per pu of voltage slack, summed over nodes].

An exact (linear) penalty: the solution has no slack whenever the constrained problem is
feasible provided the penalty exceeds the largest voltage-constraint multiplier,
``≈ 2·curtailment / K`` [kW²/pu]; 1e7 covers 25 kW of curtailment with ``K`` down to
5e-6 pu/kW. When no setpoint can satisfy the limits, every plant whose coefficient helps
by more than ``2·(p̂ − p)/penalty`` pu/kW is curtailed (fully, for realistic ``K``)."""


DEFAULT_NOMINAL_WEIGHT = 1.0
"""Cost of the nominal floor's slack relative to ``penalty`` [-] (>= 1).

1: the robust and the nominal violation cost the same, and the controller minimises their
sum. With the sign prior a curtailment never raises the worst case, so the nominal term
alone decides where the robust one is flat (an interval across 0: no freeze), and a move
that trades one plant's P up for another's or for absorbed Q is taken only if its nominal
gain exceeds its worst-case cost. 1e3 (the earlier default) minimised the nominal violation
first; that took such trades on the nominal estimate alone (docs/control.md, "The floor's
weight"). Larger weights make the nominal prediction count more, up to lexicographic."""


SNAP_KW = 1e-2
"""Plants this close to their cap [kW] are moved onto it if admissible (see _snap_to_mpp)."""


def predict_voltage(
    vm_pu: ArrayLike,
    kp_pu_per_kw: ArrayLike,
    kq_pu_per_kvar: ArrayLike,
    dp_kw: ArrayLike,
    dq_kvar: ArrayLike,
) -> FloatArray:
    """Linear voltage prediction ``v + K̂p Δp + K̂q Δq`` [pu], shape (n_meas,)."""
    return np.asarray(
        np.asarray(vm_pu, dtype=np.float64)
        + np.asarray(kp_pu_per_kw) @ np.asarray(dp_kw)
        + np.asarray(kq_pu_per_kvar) @ np.asarray(dq_kvar),
        dtype=np.float64,
    )


def check_inputs_match(
    where: str, inputs: ControlInputs, plants: Sequence[PlantSpec], n_meas: int
) -> None:
    """Raise :class:`InputDataError` if ``inputs`` do not fit the controller's sizes."""
    problems = []
    if inputs.n_meas != n_meas:
        problems.append(f"n_meas is {inputs.n_meas}, the controller was built for {n_meas}")
    if inputs.n_pv != len(plants):
        problems.append(
            f"n_pv is {inputs.n_pv}, the controller was built for {len(plants)} plants "
            f"({', '.join(p.name for p in plants)})"
        )
    if problems:
        raise InputDataError(f"{where}: " + "; ".join(problems))


class _Evaluation(NamedTuple):
    """The closed-form check of a solution (all (n_meas,) [pu], 0 at nodes left out)."""

    predicted: FloatArray
    protection_upper: FloatArray
    protection_lower: FloatArray
    slack: FloatArray
    nominal_slack: FloatArray


class _BudgetTable:
    """:func:`~voltsense.control.budget.protection` of deviations shaped ``(2, n_meas, J)``
    with the node budgets ``xi``, the same numbers in fewer numpy calls: where each node's
    budget falls in its sorted deviations is fixed by ``xi`` and kept."""

    def __init__(self, xi: FloatArray, shape: tuple[int, ...]) -> None:
        n_dir, n_meas, n_terms = shape
        gamma = np.clip(
            np.broadcast_to(np.asarray(xi, dtype=np.float64)[None, :], (n_dir, n_meas)),
            0.0,
            n_terms,
        ).reshape(-1)
        whole = np.floor(gamma).astype(np.intp)
        self.fraction = gamma - whole
        row = np.arange(gamma.size) * n_terms
        self.has_full = whole > 0  # cumulative sum of the `whole` largest (0 for none)
        self.full_at = row + np.maximum(whole - 1, 0)
        self.has_next = whole < n_terms  # the next largest (0 past the last)
        self.next_at = row + np.minimum(whole, n_terms - 1)
        self.all_full = bool(self.has_full.all())
        self.all_next = bool(self.has_next.all())
        self.shape = (n_dir, n_meas)

    def protection(self, deviation: FloatArray) -> FloatArray:
        """``protection(deviation, xi[None, :])``, bit for bit."""
        ordered = -np.sort(-np.abs(deviation), axis=-1)  # descending
        total = np.cumsum(ordered, axis=-1).reshape(-1)
        full = total[self.full_at]
        if not self.all_full:
            full = np.where(self.has_full, full, 0.0)
        nxt = ordered.reshape(-1)[self.next_at]
        if not self.all_next:
            nxt = np.where(self.has_next, nxt, 0.0)
        return (full + self.fraction * nxt).reshape(self.shape)


class RobustController:
    """Robust voltage control by PV curtailment and reactive power (Bertsimas–Sim QP).

    Parameters
    ----------
    plants : sequence of PlantSpec
        Controllable plants, in the order of the inputs' columns.
    n_meas : int
        Number of measured (constrained) nodes.
    xi : float or sequence of float, optional
        Budget of uncertainty per node in ``[0, 2·n_pv]``: 0 is the non-robust controller,
        ``2·n_pv`` (the default) full box protection.
    penalty : float
        Slack cost [kW²/pu] (see :data:`DEFAULT_PENALTY`).
    capability : {"soc", "polygon"}
        Converter rating as the exact second-order cone or an inscribed polygon.
    n_sides : int
        Sides of the polygon (even, >= 8); its error is at most ``S (1 − cos(π/n_sides))``.
    formulation : {"direct", "cvxpy"}
        ``direct``: the standard form built once by hand and updated in place in the
        solver's own API (fast); ``cvxpy``: the same model in cvxpy with DPP parameters.
    solver : {"clarabel", "osqp"}
        OSQP needs ``capability="polygon"``.
    slack_tol_pu : float
        Violation above which a solution is reported ``optimal_with_slack`` [pu].
    sign_prior : bool
        Cut the coefficient intervals of the protected (``ξ > 0``) nodes at 0, where the
        estimate allows (:mod:`voltsense.control.uncertainty`); the nominal there is the
        estimate clipped into the cut interval. Nodes with ``ξ = 0`` use the estimates as
        given.
    nominal_floor : bool
        At the protected nodes, also constrain the nominal prediction, with a slack that
        costs ``nominal_weight · penalty``: the worst-case violation plus ``nominal_weight``
        times the nominal one is then never larger than the non-robust controller's
        setpoints give (with a large weight: the nominal violation alone is never larger).
        No effect if every ``ξ`` is 0.
    nominal_weight : float
        See :data:`DEFAULT_NOMINAL_WEIGHT` (>= 1).
    name : str
        Name reported by the controller (``"robust"``, ``"nonrobust"``, ``"oracle"``).
    shortcut : bool
        Skip the solver when no plant needs to move: if every plant at its cap
        ``min(p̂, S)`` with ``q = 0`` meets every enforced (robust and nominal) limit, that
        point is the optimum (the objective's minimum, up to the ``ε`` cost of the
        auxiliary variables) and is returned as such (issue 13: on the default day most
        daytime cycles, each a ~1 ms interior-point solve otherwise). The solver would
        return the same point within its tolerance (the cap after :meth:`_snap_to_mpp`).
    """

    local_settings: LocalSettings | None = None

    def __init__(
        self,
        plants: Sequence[PlantSpec],
        n_meas: int,
        *,
        xi: float | Sequence[float] | None = None,
        penalty: float = DEFAULT_PENALTY,
        capability: Capability = "soc",
        n_sides: int = 32,
        formulation: Formulation = "direct",
        solver: SolverName = "clarabel",
        slack_tol_pu: float = 1e-6,
        sign_prior: bool = True,
        nominal_floor: bool = True,
        nominal_weight: float = DEFAULT_NOMINAL_WEIGHT,
        name: str = "robust",
        shortcut: bool = True,
    ) -> None:
        where = f"controller {name!r}"
        self.plants = tuple(plants)
        problems: list[str] = []
        if not self.plants:
            problems.append("at least one plant is needed")
        bad = [p for p in self.plants if not isinstance(p, PlantSpec)]
        if bad:
            problems.append(f"plants must be PlantSpec, got {type(bad[0]).__name__}")
        names = [p.name for p in self.plants if isinstance(p, PlantSpec)]
        if len(set(names)) != len(names):
            problems.append(f"plant names must be unique, got {names}")
        if not (isinstance(n_meas, int | np.integer) and n_meas >= 1):
            problems.append(f"n_meas={n_meas!r} must be an integer >= 1")
            n_meas = 1
        n_pv = len(self.plants)
        xi_full = 2.0 * n_pv
        xi_arr = np.asarray(xi_full if xi is None else xi, dtype=np.float64)
        if xi_arr.ndim == 0:
            xi_arr = np.full(int(n_meas), float(xi_arr))
        if xi_arr.shape != (n_meas,):
            problems.append(f"xi: shape {xi_arr.shape}, expected a scalar or ({n_meas},)")
            xi_arr = np.zeros(int(n_meas))
        elif not np.all((xi_arr >= 0) & (xi_arr <= xi_full)):
            problems.append(f"xi={xi!r} must lie in [0, 2*n_pv] = [0, {xi_full:g}]")
        if not (isinstance(penalty, int | float) and math.isfinite(penalty) and penalty > 0):
            problems.append(f"penalty={penalty!r} must be a finite number > 0 [kW²/pu]")
        if capability not in ("soc", "polygon"):
            problems.append(f"capability={capability!r} is not allowed; allowed: 'soc', 'polygon'")
        if not (isinstance(n_sides, int) and n_sides >= 8 and n_sides % 2 == 0):
            problems.append(f"n_sides={n_sides!r} must be an even integer >= 8")
        if formulation not in ("direct", "cvxpy"):
            problems.append(
                f"formulation={formulation!r} is not allowed; allowed: 'direct', 'cvxpy'"
            )
        if solver not in ("clarabel", "osqp"):
            problems.append(f"solver={solver!r} is not allowed; allowed: 'clarabel', 'osqp'")
        elif solver == "osqp" and capability == "soc":
            problems.append("solver='osqp' solves QPs only: use capability='polygon'")
        if not (isinstance(slack_tol_pu, int | float) and slack_tol_pu >= 0):
            problems.append(f"slack_tol_pu={slack_tol_pu!r} must be >= 0")
        for flag, value in (("sign_prior", sign_prior), ("nominal_floor", nominal_floor)):
            if not isinstance(value, bool | np.bool_):
                problems.append(f"{flag}={value!r} must be True or False")
        if not (
            isinstance(nominal_weight, int | float)
            and math.isfinite(nominal_weight)
            and nominal_weight >= 1
        ):
            problems.append(f"nominal_weight={nominal_weight!r} must be a finite number >= 1")
        if problems:
            raise ConfigError(problems, source=where)

        self.name = name
        self.n_meas = int(n_meas)
        self.xi = xi_arr
        self.penalty = float(penalty)
        self.capability: Capability = capability
        self.n_sides = n_sides
        self.formulation: Formulation = formulation
        self.solver: SolverName = solver
        self.slack_tol_pu = float(slack_tol_pu)
        self.sign_prior = bool(sign_prior)
        self.nominal_floor = bool(nominal_floor) and bool(np.any(self.xi > 0))
        self.nominal_weight = float(nominal_weight)
        self.shortcut = bool(shortcut)
        self.shortcut_cycles = 0
        """Cycles so far answered without the solver (see ``shortcut``)."""
        self.sign_conflict_cycles = 0
        """Cycles so far in which some coefficient contradicted the sign prior."""
        self._protected = self.xi > 0
        self._all_protected = bool(self._protected.all())
        self._joined_for: tuple[CycleData, FloatArray, FloatArray] | None = None
        self._budget: tuple[Any, _BudgetTable] | None = None
        nominal_penalty = self.penalty * self.nominal_weight if self.nominal_floor else None
        self._s_kva = np.array([p.s_kva for p in self.plants])
        self._zeta = np.array([p.zeta for p in self.plants])
        self._q_control = np.array([p.q_control for p in self.plants], dtype=bool)
        # the columns of [kp | kq] that enter the QP: every P, the four-quadrant plants' Q
        self._columns = np.concatenate([np.ones(len(self.plants), dtype=bool), self._q_control])
        self._backend: QPBackend
        if formulation == "direct":
            form = StandardForm(
                self.plants,
                self.n_meas,
                xi=self.xi,
                penalty=self.penalty,
                nominal_penalty=nominal_penalty,
                capability=capability,
                n_sides=n_sides,
            )
            self._backend = ClarabelBackend(form) if solver == "clarabel" else OsqpBackend(form)
        else:
            self._backend = CvxpyBackend(
                self.plants,
                self.n_meas,
                xi=self.xi,
                penalty=self.penalty,
                nominal_penalty=nominal_penalty,
                capability=capability,
                n_sides=n_sides,
                solver=solver,
            )

    def __repr__(self) -> str:
        return (
            f"RobustController(name={self.name!r}, n_pv={len(self.plants)}, n_meas={self.n_meas}, "
            f"xi={self.xi.tolist()}, capability={self.capability!r}, "
            f"formulation={self.formulation!r}, solver={self.solver!r}, "
            f"sign_prior={self.sign_prior}, nominal_floor={self.nominal_floor})"
        )

    # ------------------------------------------------------------------ one cycle
    def solve(self, inputs: ControlInputs) -> Setpoints:
        """Setpoints for the next period.

        Never raises on data or numerical trouble: NaN nodes are left out (listed in
        ``dropped_nodes``), NaN plant quantities give ``invalid_input``, solver trouble
        gives ``solver_failed``; both with NaN setpoints (the loop keeps the previous ones).

        Raises
        ------
        InputDataError
            If ``inputs`` were built for other sizes (a programming error).
        """
        start = time.perf_counter()
        check_inputs_match(f"controller {self.name!r}", inputs, self.plants, self.n_meas)
        data, dropped, problem, conflicts = self._clean(inputs)
        if data is None:
            logger.warning("controller %s: invalid input: %s", self.name, problem)
            return self._no_solution(inputs, "invalid_input", problem, start, dropped)
        if self.shortcut:
            p0, q0 = self._project(data.p_mpp_kw, np.zeros(len(self.plants)), data.p_mpp_kw)
            ev0 = self._evaluate(data, p0, q0)
            if ev0.slack.max(initial=0.0) <= 0.0 and ev0.nominal_slack.max(initial=0.0) <= 0.0:
                self.shortcut_cycles += 1
                return self._setpoints(
                    data, p0, q0, ev0, start, dropped, conflicts, "no limit binds"
                )
        result: BackendResult = self._backend.solve(data)
        if not result.ok:
            logger.warning("controller %s: solver failed: %s", self.name, result.message)
            return self._no_solution(inputs, "solver_failed", result.message, start, dropped)
        p, q = self._project(result.p_kw, result.q_kvar, data.p_mpp_kw)
        p, q, ev = self._snap_to_mpp(data, p, q, self._evaluate(data, p, q))
        return self._setpoints(data, p, q, ev, start, dropped, conflicts, result.message)

    def _setpoints(
        self,
        data: CycleData,
        p: FloatArray,
        q: FloatArray,
        ev: _Evaluation,
        start: float,
        dropped: tuple[int, ...],
        conflicts: int,
        message: str,
    ) -> Setpoints:
        predicted = ev.predicted.copy()
        predicted[~data.active] = np.nan
        status: Status = "optimal_with_slack" if ev.slack.max() > self.slack_tol_pu else "optimal"
        return Setpoints(
            p_kw=p,
            q_kvar=q,
            status=status,
            slack_pu=ev.slack,
            predicted_vm_pu=predicted,
            protection_pu=ev.protection_upper,
            solve_ms=(time.perf_counter() - start) * 1e3,
            dropped_nodes=dropped,
            message=message,
            protection_lower_pu=ev.protection_lower,
            nominal_slack_pu=ev.nominal_slack,
            sign_conflicts=conflicts,
        )

    # ------------------------------------------------------------------ helpers
    def _clean(self, inputs: ControlInputs) -> tuple[CycleData | None, tuple[int, ...], str, int]:
        """NaN handling: drop bad nodes, refuse bad plant data; clip negative forecasts.

        Also builds the coefficient intervals (sign prior at the protected nodes) and
        returns the number of sign conflicts among the enforced coefficients.
        """
        q_meas = np.where(self._q_control, inputs.q_meas_kvar, 0.0)
        plant_arrays = {
            "p_meas_kw": inputs.p_meas_kw,
            "q_meas_kvar": q_meas,
            "p_mpp_kw": inputs.p_mpp_kw,
        }
        bad_plants = (
            []  # one test for the usual case, the names only when something is bad
            if np.isfinite(np.concatenate([inputs.p_meas_kw, q_meas, inputs.p_mpp_kw])).all()
            else [
                f"{key}[{self.plants[j].name}]"
                for key, arr in plant_arrays.items()
                for j in np.flatnonzero(~np.isfinite(arr))
            ]
        )
        # coefficients of P (all plants) and Q (four-quadrant plants) side by side
        n_pv = len(self.plants)
        columns = self._columns
        k_all = np.concatenate([inputs.kp_pu_per_kw, inputs.kq_pu_per_kvar], axis=1)
        dk_all = np.concatenate([inputs.dkp_pu_per_kw, inputs.dkq_pu_per_kvar], axis=1)
        k_finite, dk_finite = np.isfinite(k_all), np.isfinite(dk_all)
        v_max, v_min = inputs.v_max_eff_pu, inputs.v_min_eff_pu
        node_ok = (
            np.isfinite(inputs.vm_pu)
            & np.isfinite(v_max)
            & np.isfinite(v_min)
            & np.all((k_finite & dk_finite)[:, columns], axis=1)
        )
        all_ok = bool(node_ok.all())
        dropped = () if all_ok else tuple(int(i) for i in np.flatnonzero(~node_ok))
        if dropped:
            logger.warning(
                "controller %s: %d node(s) left out this cycle (NaN voltage, limit or "
                "coefficient): %s",
                self.name,
                len(dropped),
                list(dropped),
            )
        if bad_plants:
            return None, dropped, "non-finite plant data: " + ", ".join(bad_plants), 0

        keep = node_ok[:, None] & columns[None, :]
        k_all = np.where(keep & k_finite, k_all, 0.0)
        dk_all = np.where(keep & dk_finite, dk_all, 0.0)
        # the sign prior shapes the uncertainty sets, so only the protected nodes' rows
        protected = self._protected[:, None]
        iv = intervals(k_all, dk_all, sign_prior=self.sign_prior)
        if self._all_protected:  # np.where(True, a, b) would copy a
            nominal, up, down = iv.nominal, iv.up, iv.down
        else:
            nominal = np.where(protected, iv.nominal, k_all)
            up = np.where(protected, iv.up, dk_all)
            down = np.where(protected, iv.down, dk_all)
        conflicts = int(np.count_nonzero(iv.conflicts & protected & keep))
        if conflicts:
            self.sign_conflict_cycles += 1
            log = logger.warning if self.sign_conflict_cycles == 1 else logger.debug
            log(
                "controller %s: %d coefficient interval(s) entirely negative, against the "
                "physical sign (an injection raises the voltage): read as [0, |K| + dK], no "
                "lever (cycles with conflicts so far: %d; later ones are logged at DEBUG)",
                self.name,
                conflicts,
                self.sign_conflict_cycles,
            )
        p_mpp = np.maximum(inputs.p_mpp_kw, 0.0)
        data = CycleData(
            vm_pu=inputs.vm_pu.copy() if all_ok else np.where(node_ok, inputs.vm_pu, 1.0),
            kp=nominal[:, :n_pv],
            kq=nominal[:, n_pv:],
            kp_up=up[:, :n_pv],
            kp_down=down[:, :n_pv],
            kq_up=up[:, n_pv:],
            kq_down=down[:, n_pv:],
            p_meas_kw=np.asarray(inputs.p_meas_kw, dtype=np.float64),
            q_meas_kvar=np.asarray(q_meas, dtype=np.float64),
            p_mpp_kw=p_mpp,
            v_min_pu=v_min if all_ok else np.where(node_ok, v_min, 0.0),
            v_max_pu=v_max if all_ok else np.where(node_ok, v_max, 2.0),
            active=node_ok,
        )
        return data, dropped, "", conflicts

    def _evaluate(self, data: CycleData, p: FloatArray, q: FloatArray) -> _Evaluation:
        """Nominal prediction, Bertsimas–Sim protections (closed form) and violations [pu].

        The numbers of :func:`~voltsense.control.uncertainty.deviations` and
        :func:`~voltsense.control.budget.protection`, with fewer numpy calls (issue 13):
        the intervals' ``[up | down]`` tables are joined once per cycle, both directions'
        deviations are written into one array, and the budget's positions are kept.
        """
        dp = p - data.p_meas_kw
        dq = np.where(self._q_control, q - data.q_meas_kvar, 0.0)
        predicted = predict_voltage(data.vm_pu, data.kp, data.kq, dp, dq)
        k_up, k_down = self._joined(data)
        du = np.concatenate([dp, dq])
        pos = np.maximum(du, 0.0)
        neg = np.maximum(-du, 0.0)
        dev = np.empty((2, *k_up.shape))
        np.add(k_up * pos, k_down * neg, out=dev[0])  # deviations(): upper
        np.add(k_down * pos, k_up * neg, out=dev[1])  # and lower
        prot_up, prot_lo = self._budget_table(dev.shape).protection(dev)
        slack = np.maximum(
            0.0,
            np.maximum(predicted + prot_up - data.v_max_pu, data.v_min_pu - predicted + prot_lo),
        )
        nominal = np.maximum(0.0, np.maximum(predicted - data.v_max_pu, data.v_min_pu - predicted))
        if not data.active.all():
            slack[~data.active] = 0.0
            nominal[~data.active] = 0.0
        return _Evaluation(predicted, prot_up, prot_lo, slack, nominal)

    def _joined(self, data: CycleData) -> tuple[FloatArray, FloatArray]:
        """``[kp_up | kq_up]`` and ``[kp_down | kq_down]`` of this cycle's data."""
        if self._joined_for is None or self._joined_for[0] is not data:
            self._joined_for = (
                data,
                np.concatenate([data.kp_up, data.kq_up], axis=1),
                np.concatenate([data.kp_down, data.kq_down], axis=1),
            )
        return self._joined_for[1], self._joined_for[2]

    def _budget_table(self, shape: tuple[int, ...]) -> _BudgetTable:
        key = (shape, self.xi.tobytes())
        if self._budget is None or self._budget[0] != key:
            self._budget = (key, _BudgetTable(self.xi, shape))
        return self._budget[1]

    def _snap_to_mpp(
        self, data: CycleData, p: FloatArray, q: FloatArray, ev: _Evaluation
    ) -> tuple[FloatArray, FloatArray, _Evaluation]:
        """Put plants within ``SNAP_KW`` of their cap exactly on it, if that stays admissible.

        Where the voltage does not bind, the optimum is ``p = p̂`` with the bound
        ``p ≤ p̂`` active at a zero multiplier (no strict complementarity), which interior
        point methods approach only to ~1e-4..1e-3 kW. Moving those plants to the cap
        lowers the objective; it is kept only if neither the robust nor the nominal
        violation grows.
        """
        cap = np.minimum(data.p_mpp_kw, self._s_kva)
        near = (cap - p > 0) & (cap - p < SNAP_KW)
        if not near.any():
            return p, q, ev
        p_new = np.where(near, cap, p)
        p_new, q_new = self._project(p_new, q, data.p_mpp_kw)
        ev_new = self._evaluate(data, p_new, q_new)
        if np.all(ev_new.slack <= ev.slack + 1e-12) and np.all(
            ev_new.nominal_slack <= ev.nominal_slack + 1e-12
        ):
            return p_new, q_new, ev_new
        return p, q, ev

    def _project(
        self, p: FloatArray, q: FloatArray, p_mpp: FloatArray
    ) -> tuple[FloatArray, FloatArray]:
        """Remove solver round-off so the setpoints satisfy the plant constraints exactly."""
        p = np.clip(p, 0.0, np.minimum(p_mpp, self._s_kva))
        q = np.where(self._q_control, q, 0.0)
        q_lim = np.minimum(self._zeta * p, np.sqrt(np.maximum(self._s_kva**2 - p**2, 0.0)))
        q = np.clip(q, -q_lim, q_lim)
        return p, q

    def _no_solution(
        self,
        inputs: ControlInputs,
        status: Status,
        message: str,
        start: float,
        dropped: tuple[int, ...],
    ) -> Setpoints:
        n_pv, n_meas = len(self.plants), self.n_meas
        return Setpoints(
            p_kw=np.full(n_pv, np.nan),
            q_kvar=np.full(n_pv, np.nan),
            status=status,
            slack_pu=np.full(n_meas, np.nan),
            predicted_vm_pu=np.full(n_meas, np.nan),
            protection_pu=np.full(n_meas, np.nan),
            solve_ms=(time.perf_counter() - start) * 1e3,
            dropped_nodes=dropped,
            message=message,
        )
