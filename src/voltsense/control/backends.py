"""Solver back-ends of the robust QP: Clarabel and OSQP through their own APIs (updated in
place each cycle), and cvxpy with DPP parameters (formulated once, re-solved).

Each back-end takes a :class:`~voltsense.control.standard_form.CycleData` and returns a
:class:`BackendResult`; none raises on numerical trouble (the controller turns a failed
result into ``status="solver_failed"``).
"""

from __future__ import annotations

import logging
import warnings
from dataclasses import dataclass
from typing import Any, Literal, Protocol

import numpy as np
from numpy.typing import NDArray

from voltsense.control.standard_form import (
    AUX_COST,
    VOLT_SCALE,
    CycleData,
    StandardForm,
    polygon_facets,
)
from voltsense.control.types import PlantSpec

__all__ = [
    "BackendResult",
    "ClarabelBackend",
    "CvxpyBackend",
    "OsqpBackend",
    "QPBackend",
]

logger = logging.getLogger(__name__)

FloatArray = NDArray[np.float64]
OSQP_SETTINGS: dict[str, Any] = {
    "eps_abs": 1e-5,
    "eps_rel": 1e-5,
    "polishing": True,
    "max_iter": 10000,
    # OSQP's default adapts rho on a timer (a share of the setup time), so the iterates and
    # the answer depend on the machine's load; a fixed interval makes a solve reproducible
    "adaptive_rho_interval": 50,
}
Formulation = Literal["direct", "cvxpy"]
SolverName = Literal["clarabel", "osqp"]


@dataclass(frozen=True, eq=False)
class BackendResult:
    """Raw outcome of one solve: ``p_kw``, ``q_kvar`` (n_pv,) or ``ok=False``."""

    ok: bool
    p_kw: FloatArray
    q_kvar: FloatArray
    message: str = ""


def _failed(n_pv: int, message: str) -> BackendResult:
    nan = np.full(n_pv, np.nan)
    return BackendResult(False, nan, nan.copy(), message)


class QPBackend(Protocol):
    """One formulation + solver, set up once for given plants and nodes."""

    def solve(self, data: CycleData) -> BackendResult: ...


class ClarabelBackend:
    """The standard form solved by Clarabel's own API; data updated in place each cycle."""

    def __init__(self, form: StandardForm) -> None:
        import clarabel

        self._clarabel = clarabel
        self.form = form
        settings = clarabel.DefaultSettings()
        settings.verbose = False
        settings.presolve_enable = False  # required for in-place data updates
        settings.max_iter = 100
        # the objective carries the constant −Σp̂² that the standard form drops, so a relative
        # gap would stop early; an absolute gap of 1e-9 kW² puts p within ~1e-4 kW
        settings.tol_gap_abs = 1e-9
        settings.tol_gap_rel = 1e-10
        # iterative refinement of each KKT solve halves the speed (~25 interior-point
        # iterations, each refined up to 10 times) for answers that move by ~5e-6 kW on the
        # default day, well inside the solver's ~1e-4 kW accuracy (issue 13, docs/performance.md)
        settings.iterative_refinement_enable = False
        self._settings = settings
        self._cones: list[Any] = [clarabel.NonnegativeConeT(form.n_linear)]
        self._cones += [clarabel.SecondOrderConeT(k) for k in form.cone_sizes]
        self._solver: Any = None
        self._ok_status = {clarabel.SolverStatus.Solved, clarabel.SolverStatus.AlmostSolved}

    def solve(self, data: CycleData) -> BackendResult:
        """Update the data and solve; rebuild the solver after a failure."""
        f = self.form
        a_data, b, c = f.a_data(data), f.b_vector(data), f.c_vector(data)
        try:
            if self._solver is None:
                a = f.A.copy()
                a.data = a_data
                self._solver = self._clarabel.DefaultSolver(
                    f.P, c, a, b, self._cones, self._settings
                )
            else:
                self._solver.update(A=a_data, b=b, q=c)
            sol = self._solver.solve()
        except Exception as exc:  # numerical trouble inside the solver: report, never raise
            self._solver = None
            logger.warning("Clarabel raised %s: %s", type(exc).__name__, exc)
            return _failed(f.n_pv, f"clarabel raised {type(exc).__name__}: {exc}")
        if sol.status not in self._ok_status:
            self._solver = None
            logger.warning("Clarabel status %s", sol.status)
            return _failed(f.n_pv, f"clarabel status {sol.status}")
        x = np.asarray(sol.x, dtype=np.float64)
        if not np.all(np.isfinite(x)):
            self._solver = None
            return _failed(f.n_pv, "clarabel returned non-finite values")
        p, q = f.split(x)
        return BackendResult(True, p, q, str(sol.status))


class OsqpBackend:
    """The polygon standard form as an OSQP QP (``l ≤ Ax ≤ u``), warm-started, polished."""

    def __init__(self, form: StandardForm) -> None:
        import osqp

        if form.cone_sizes:
            raise ValueError("OSQP needs capability='polygon' (no second-order cones)")
        self._osqp = osqp
        self.form = form
        self._prob: Any = None
        self._lower = np.full(form.n_rows, -np.inf)
        # ADMM on this degenerate QP (the bound p ≤ p̂ is often weakly active) does not reach
        # 1e-6 reliably; 1e-5 plus polishing (an active-set refinement) is exact when the
        # polish succeeds and within ~1e-2 kW otherwise
        self._settings = OSQP_SETTINGS | {"verbose": False, "warm_starting": True}
        self._ok = {osqp.SolverStatus.OSQP_SOLVED, osqp.SolverStatus.OSQP_SOLVED_INACCURATE}

    def solve(self, data: CycleData) -> BackendResult:
        """Update the data and solve; rebuild after a failure."""
        f = self.form
        a_data, b, c = f.a_data(data), f.b_vector(data), f.c_vector(data)
        try:
            if self._prob is None:
                a = f.A.copy()
                a.data = a_data
                self._prob = self._osqp.OSQP()
                self._prob.setup(f.P, c, a, self._lower, b, **self._settings)
            else:
                self._prob.update(q=c, u=b, Ax=a_data)
            res = self._prob.solve(raise_error=False)
        except Exception as exc:  # numerical trouble: report, never raise
            self._prob = None
            logger.warning("OSQP raised %s: %s", type(exc).__name__, exc)
            return _failed(f.n_pv, f"osqp raised {type(exc).__name__}: {exc}")
        if res.info.status_val not in {int(s) for s in self._ok}:
            self._prob = None
            logger.warning("OSQP status %s", res.info.status)
            return _failed(f.n_pv, f"osqp status {res.info.status}")
        x = np.asarray(res.x, dtype=np.float64)
        if x.shape != (f.n_x,) or not np.all(np.isfinite(x)):
            self._prob = None
            return _failed(f.n_pv, "osqp returned no finite solution")
        p, q = f.split(x)
        return BackendResult(True, p, q, str(res.info.status))


class CvxpyBackend:
    """The same QP written in cvxpy with DPP parameters; compiled once, re-solved each cycle.

    Independent of :class:`StandardForm`'s hand-built matrices (only the scaling constants
    are shared), so it doubles as the cross-check of the direct formulations.
    """

    def __init__(
        self,
        plants: tuple[PlantSpec, ...],
        n_meas: int,
        *,
        xi: FloatArray,
        penalty: float,
        nominal_penalty: float | None = None,
        capability: Literal["soc", "polygon"],
        n_sides: int,
        solver: SolverName,
    ) -> None:
        import cvxpy as cp

        self._cp = cp
        m, n = n_meas, len(plants)
        self.n_pv = n
        self.q_plants = np.array([j for j, pl in enumerate(plants) if pl.q_control], dtype=np.intp)
        nq = len(self.q_plants)
        s_kva = np.array([pl.s_kva for pl in plants])
        self.s_kva = s_kva
        zeta = np.array([pl.zeta for pl in plants])
        c = VOLT_SCALE

        self.vm = cp.Parameter(m, name="vm_pu")
        self.v_max = cp.Parameter(m, name="v_max_pu")
        self.v_min = cp.Parameter(m, name="v_min_pu")
        self.kp = cp.Parameter((m, n), name="kp")
        self.p_meas = cp.Parameter(n, name="p_meas_kw")
        self.p_mpp = cp.Parameter(n, name="p_mpp_kw")
        self.p_cap = cp.Parameter(n, name="p_cap_kw")

        # node kinds as in StandardForm: none (ξ = 0), budget (0 < ξ < J), box (ξ >= J)
        xi = np.asarray(xi, dtype=np.float64)
        n_uncertain = n + nq
        prot_nodes = np.flatnonzero((xi > 0) & (xi < n_uncertain))
        box_nodes = np.flatnonzero(xi >= n_uncertain)
        mr, mb = len(prot_nodes), len(box_nodes)
        select = np.zeros((m, mr))  # maps budget nodes' protection into all nodes
        select[prot_nodes, np.arange(mr)] = 1.0
        select_box = np.zeros((m, mb))
        select_box[box_nodes, np.arange(mb)] = 1.0
        xi_r = xi[prot_nodes]
        self.prot_nodes = prot_nodes
        self.box_nodes = box_nodes
        has_y = bool(mr or mb)
        nom_nodes = np.flatnonzero(xi > 0) if nominal_penalty is not None else np.zeros(0, int)

        # half-widths above / below the nominal, per node kind: {"box"|"budget": (up, down)}
        def halfwidths(kind: str, rows: int, cols: int) -> tuple[Any, Any]:
            return (
                cp.Parameter((rows, cols), nonneg=True, name=f"{kind}_up"),
                cp.Parameter((rows, cols), nonneg=True, name=f"{kind}_down"),
            )

        self._hw: dict[str, tuple[Any, Any]] = {}
        p = cp.Variable(n, name="p_kw")
        dp = cp.Variable(n, name="dp_kw")
        s = cp.Variable(m, name="s_mpu")
        self._p = p
        cons = [dp == p - self.p_meas, p >= 0, p <= self.p_cap, s >= 0]
        change = self.kp @ dp  # [pu]
        objective = cp.sum_squares(p - self.p_mpp) + (penalty / c) * cp.sum(s)
        aux: Any = 0.0
        # worst-case push of each term, upwards and downwards: [(node kind, expression)]
        prot_up: Any = 0.0
        prot_lo: Any = 0.0
        terms: list[tuple[Any, Any, str, int]] = []  # (y⁺, y⁻, name, count) per variable kind
        if has_y:
            ypp = cp.Variable(n, nonneg=True, name="yp_plus_kw")
            ypm = cp.Variable(n, nonneg=True, name="yp_minus_kw")
            cons += [dp <= ypp, -dp <= ypm]
            aux = cp.sum(ypp) + cp.sum(ypm)
            terms.append((ypp, ypm, "p", n))
        self._q: Any = None
        if nq:
            self.kq = cp.Parameter((m, nq), name="kq")
            self.q_meas = cp.Parameter(nq, name="q_meas_kvar")
            q = cp.Variable(nq, name="q_kvar")
            dq = cp.Variable(nq, name="dq_kvar")
            self._q = q
            pq = p[self.q_plants]
            change = change + self.kq @ dq
            cons += [
                dq == q - self.q_meas,
                q <= cp.multiply(zeta[self.q_plants], pq),
                -q <= cp.multiply(zeta[self.q_plants], pq),
            ]
            if capability == "soc":
                cons.append(cp.norm(cp.vstack([pq, q]), 2, axis=0) <= s_kva[self.q_plants])
            else:
                angles, factor = polygon_facets(n_sides)
                for k, j in enumerate(self.q_plants):
                    cons.append(np.cos(angles) * pq[k] + np.sin(angles) * q[k] <= s_kva[j] * factor)
            objective = objective + cp.sum_squares(q)
            if has_y:
                yqp = cp.Variable(nq, nonneg=True, name="yq_plus_kvar")
                yqm = cp.Variable(nq, nonneg=True, name="yq_minus_kvar")
                cons += [dq <= yqp, -dq <= yqm]
                aux = aux + cp.sum(yqp) + cp.sum(yqm)
                terms.append((yqp, yqm, "q", nq))
        if mb:
            box_up: Any = 0.0
            box_lo: Any = 0.0
            for y_plus, y_minus, kind, cols in terms:
                up, down = self._hw[f"box_{kind}"] = halfwidths(f"box_{kind}", mb, cols)
                box_up = box_up + c * (up @ y_plus + down @ y_minus)
                box_lo = box_lo + c * (down @ y_plus + up @ y_minus)
            prot_up = prot_up + select_box @ box_up
            prot_lo = prot_lo + select_box @ box_lo
        if mr:
            for side in ("up", "lo"):
                z = cp.Variable(mr, nonneg=True, name=f"z_{side}_mpu")
                total: Any = cp.multiply(xi_r, z)
                aux = aux + cp.sum(z)
                for y_plus, y_minus, kind, cols in terms:
                    if side == "up":
                        up, down = self._hw[f"budget_{kind}"] = halfwidths(
                            f"budget_{kind}", mr, cols
                        )
                    else:
                        up, down = self._hw[f"budget_{kind}"]
                    first, second = (up, down) if side == "up" else (down, up)
                    g = cp.Variable((mr, cols), nonneg=True, name=f"g{kind}_{side}_mpu")
                    row_plus = cp.reshape(y_plus, (1, cols), order="C")
                    row_minus = cp.reshape(y_minus, (1, cols), order="C")
                    cons.append(
                        z[:, None] + g
                        >= c * (cp.multiply(first, row_plus) + cp.multiply(second, row_minus))
                    )
                    total = total + cp.sum(g, axis=1)
                    aux = aux + cp.sum(g)
                if side == "up":
                    prot_up = prot_up + select @ total
                else:
                    prot_lo = prot_lo + select @ total
        upper = c * (self.vm + change - self.v_max) - s
        lower = c * (self.v_min - self.vm - change) - s
        cons += [upper + prot_up <= 0, lower + prot_lo <= 0]
        if len(nom_nodes):
            assert nominal_penalty is not None
            # in units of 1/weight mpu (cost per unit = the robust slack's), as in the
            # standard form: OSQP stalls on the huge multiplier of s_nom >= 0 otherwise
            weight = nominal_penalty / penalty
            s_nom = cp.Variable(len(nom_nodes), nonneg=True, name="s_nominal_scaled")
            nominal = c * (self.vm + change)
            cons += [
                nominal[nom_nodes] - c * self.v_max[nom_nodes] <= s_nom / weight,
                c * self.v_min[nom_nodes] - nominal[nom_nodes] <= s_nom / weight,
            ]
            objective = objective + (penalty / c) * cp.sum(s_nom)
        if has_y:
            objective = objective + AUX_COST * aux
        self.problem = cp.Problem(cp.Minimize(objective), cons)
        if not self.problem.is_dpp():  # pragma: no cover - formulation bug guard
            raise AssertionError("the cvxpy formulation is not DPP")
        if solver == "osqp" and capability == "soc":
            raise ValueError("OSQP needs capability='polygon'")
        self._solver = {"clarabel": cp.CLARABEL, "osqp": cp.OSQP}[solver]
        self._solver_kwargs: dict[str, Any] = dict(OSQP_SETTINGS) if solver == "osqp" else {}

    def solve(self, data: CycleData) -> BackendResult:
        """Set the parameters and re-solve (cvxpy reuses its compiled DPP program)."""
        cp = self._cp
        vm = data.vm_pu.copy()
        v_max = data.v_max_pu.copy()
        v_min = data.v_min_pu.copy()
        vm[~data.active] = 1.0
        v_max[~data.active] = 2.0
        v_min[~data.active] = 0.0
        self.vm.value = vm
        self.v_max.value = v_max
        self.v_min.value = v_min
        self.kp.value = data.kp
        self.p_meas.value = data.p_meas_kw
        self.p_mpp.value = data.p_mpp_kw
        self.p_cap.value = np.minimum(data.p_mpp_kw, self.s_kva)
        widths = {
            "p": (data.kp_up, data.kp_down),
            "q": (data.kq_up[:, self.q_plants], data.kq_down[:, self.q_plants]),
        }
        for key, (up, down) in self._hw.items():
            kind, var = key.split("_")
            nodes = self.box_nodes if kind == "box" else self.prot_nodes
            up.value = widths[var][0][nodes]
            down.value = widths[var][1][nodes]
        if self._q is not None:
            self.kq.value = data.kq[:, self.q_plants]
            self.q_meas.value = data.q_meas_kvar[self.q_plants]
        try:
            with warnings.catch_warnings(record=True) as caught:
                warnings.simplefilter("always")
                self.problem.solve(solver=self._solver, warm_start=True, **self._solver_kwargs)
            for w in caught:
                logger.debug("cvxpy: %s", w.message)
        except (cp.error.SolverError, ArithmeticError, ValueError) as exc:
            logger.warning("cvxpy solve raised %s: %s", type(exc).__name__, exc)
            return _failed(self.n_pv, f"cvxpy raised {type(exc).__name__}: {exc}")
        status = self.problem.status
        if status not in (cp.OPTIMAL, cp.OPTIMAL_INACCURATE) or self._p.value is None:
            logger.warning("cvxpy status %s", status)
            return _failed(self.n_pv, f"cvxpy status {status}")
        p = np.asarray(self._p.value, dtype=np.float64).copy()
        q = np.zeros(self.n_pv)
        if self._q is not None:
            q[self.q_plants] = self._q.value
        return BackendResult(True, p, q, str(status))
