"""Typed inputs and outputs of the controllers: plant specs, one cycle's inputs, setpoints.

Conventions: generator sign (positive = power into the grid), units in names, arrays are
numpy ``float64``. ``n_meas`` is the number of measured (PMU, non-slack) nodes that carry
voltage constraints, ``n_pv`` the number of controllable plants, in the order of the
controller's ``plants``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Literal, Protocol, cast

import numpy as np
from numpy.typing import ArrayLike, NDArray

from voltsense.errors import ConfigError, InputDataError

if TYPE_CHECKING:
    from voltsense.control.local import LocalSettings

__all__ = [
    "ControlInputs",
    "Controller",
    "PlantSpec",
    "Setpoints",
    "Status",
]

FloatArray = NDArray[np.float64]

Status = Literal[
    "optimal",
    "optimal_with_slack",
    "solver_failed",
    "invalid_input",
    "passthrough",
]
"""Outcome of one cycle.

``optimal``: the voltage constraints (robust ones where ``xi > 0``) hold at the solution.
``optimal_with_slack``: no admissible setpoint satisfies them; the solution minimises the
violation (reported in ``Setpoints.slack_pu``) and curtails what helps. With the nominal
floor (the robust controller's default) it first meets the nominal prediction where any
setpoint can (``Setpoints.nominal_slack_pu``), then the robust constraints as well as it can.
``solver_failed`` / ``invalid_input``: no usable setpoints (``p_kw``/``q_kvar`` are NaN); the
caller keeps the previous setpoints (fallback).
``passthrough``: the ``none`` and ``local`` controllers, which do not optimise.
"""

USABLE_STATUSES: frozenset[str] = frozenset({"optimal", "optimal_with_slack", "passthrough"})


@dataclass(frozen=True)
class PlantSpec:
    """A controllable PV plant and its converter.

    Parameters
    ----------
    name : str
        Plant name (``"PV1"``).
    bus : str
        Bus the plant is connected to (``"B11"``).
    s_kva : float
        Converter rating [kVA]; also taken as the rated active power for volt-watt.
    pf_min : float
        Minimum power factor in (0, 1]; ``|q| <= zeta * p`` with
        ``zeta = sqrt(1 - pf_min**2) / pf_min``.
    q_control : bool
        True for a four-quadrant converter that takes reactive power setpoints; False for a
        P-only converter (q = 0).
    shared_bus : bool
        True if other injections (a load, another generator) share the plant's bus: the
        bus's measured P and Q are then not the plant's output, and the control loop takes
        the plant's output as its setpoint in force capped by the MPP forecast
        (docs/control.md, "The plant's own output"). False: the bus's measurement is the
        plant's output.
    """

    name: str
    bus: str
    s_kva: float
    pf_min: float = 0.9
    q_control: bool = False
    shared_bus: bool = False

    def __post_init__(self) -> None:
        problems = []
        if not self.name:
            problems.append("plant name must not be empty")
        if not (math.isfinite(self.s_kva) and self.s_kva > 0):
            problems.append(f"plant {self.name!r}: s_kva={self.s_kva!r} must be finite and > 0")
        if not (math.isfinite(self.pf_min) and 0 < self.pf_min <= 1):
            problems.append(f"plant {self.name!r}: pf_min={self.pf_min!r} must be in (0, 1]")
        if problems:
            raise ConfigError(problems)

    @property
    def zeta(self) -> float:
        """``sqrt(1 - pf_min**2) / pf_min``: the largest ``|q|/p`` allowed [-]."""
        return math.sqrt(max(0.0, 1.0 - self.pf_min**2)) / self.pf_min


def _as_vector(name: str, value: ArrayLike, n: int, problems: list[str]) -> FloatArray:
    arr = np.asarray(value, dtype=np.float64)
    if arr.ndim == 0:
        return np.full(n, float(arr))
    if arr.shape != (n,):
        problems.append(f"{name}: shape {arr.shape}, expected ({n},) or a scalar")
        return np.full(n, np.nan)
    return arr.copy()


def _as_array(
    name: str, value: ArrayLike, shape: tuple[int, ...], problems: list[str]
) -> FloatArray:
    arr = np.asarray(value, dtype=np.float64)
    if arr.shape != shape:
        problems.append(f"{name}: shape {arr.shape}, expected {shape}")
        return np.full(shape, np.nan)
    return arr.copy()


@dataclass(frozen=True, init=False, eq=False)
class ControlInputs:
    """What a controller needs for one cycle.

    Shapes are checked at construction (a wrong shape is a programming error and raises
    :class:`~voltsense.errors.InputDataError` listing every problem); NaN values are data
    problems and are handled by the controller (a node with a NaN voltage or coefficient is
    left out of this cycle's constraints; a NaN plant quantity makes the cycle
    ``invalid_input``).

    Parameters
    ----------
    vm_pu : (n_meas,)
        Latest measured voltage magnitudes at the measured nodes [pu].
    kp_pu_per_kw, kq_pu_per_kvar : (n_meas, n_pv)
        Estimated sensitivity of each measured node's voltage to each plant's active and
        reactive injection [pu/kW], [pu/kvar].
    dkp_pu_per_kw, dkq_pu_per_kvar : (n_meas, n_pv)
        Half-widths of their intervals (>= 0; zeros for the oracle).
    p_meas_kw, q_meas_kvar : (n_pv,)
        Measured present plant injections [kW], [kvar].
    p_mpp_kw : (n_pv,)
        Maximum power point forecast for the next period [kW] (negative values are read as 0).
    v_min_pu, v_max_pu : scalar or (n_meas,)
        Voltage limits [pu] (the raw limits, e.g. 0.96 and 1.04).
    margin_upper_pu, margin_lower_pu : scalar or (n_meas,)
        Disturbance margins [pu] (>= 0) by which the controller tightens the limits:
        it enforces ``v <= v_max_pu - margin_upper_pu`` and ``v >= v_min_pu + margin_lower_pu``.
        0 (the default) is the paper's formulation. See :mod:`voltsense.control.margin`.
    """

    vm_pu: FloatArray
    kp_pu_per_kw: FloatArray
    kq_pu_per_kvar: FloatArray
    dkp_pu_per_kw: FloatArray
    dkq_pu_per_kvar: FloatArray
    p_meas_kw: FloatArray
    q_meas_kvar: FloatArray
    p_mpp_kw: FloatArray
    v_min_pu: FloatArray
    v_max_pu: FloatArray
    margin_upper_pu: FloatArray
    margin_lower_pu: FloatArray

    def __init__(
        self,
        *,
        vm_pu: ArrayLike,
        kp_pu_per_kw: ArrayLike,
        kq_pu_per_kvar: ArrayLike,
        p_meas_kw: ArrayLike,
        q_meas_kvar: ArrayLike,
        p_mpp_kw: ArrayLike,
        v_min_pu: ArrayLike,
        v_max_pu: ArrayLike,
        dkp_pu_per_kw: ArrayLike | None = None,
        dkq_pu_per_kvar: ArrayLike | None = None,
        margin_upper_pu: ArrayLike = 0.0,
        margin_lower_pu: ArrayLike = 0.0,
    ) -> None:
        values = _checked_quickly(
            vm_pu,
            kp_pu_per_kw,
            kq_pu_per_kvar,
            dkp_pu_per_kw,
            dkq_pu_per_kvar,
            p_meas_kw,
            q_meas_kvar,
            p_mpp_kw,
            v_min_pu,
            v_max_pu,
            margin_upper_pu,
            margin_lower_pu,
        )
        if values is None:
            values = _checked(
                vm_pu=vm_pu,
                kp_pu_per_kw=kp_pu_per_kw,
                kq_pu_per_kvar=kq_pu_per_kvar,
                dkp_pu_per_kw=dkp_pu_per_kw,
                dkq_pu_per_kvar=dkq_pu_per_kvar,
                p_meas_kw=p_meas_kw,
                q_meas_kvar=q_meas_kvar,
                p_mpp_kw=p_mpp_kw,
                v_min_pu=v_min_pu,
                v_max_pu=v_max_pu,
                margin_upper_pu=margin_upper_pu,
                margin_lower_pu=margin_lower_pu,
            )
        for name, value in zip(_FIELDS, values, strict=True):
            value.setflags(write=False)
            object.__setattr__(self, name, value)

    @property
    def n_meas(self) -> int:
        """Number of measured nodes."""
        return int(self.vm_pu.shape[0])

    @property
    def n_pv(self) -> int:
        """Number of controllable plants."""
        return int(self.p_meas_kw.shape[0])

    @property
    def v_max_eff_pu(self) -> FloatArray:
        """The upper limit the controller enforces, ``v_max_pu - margin_upper_pu`` [pu]."""
        return self.v_max_pu - self.margin_upper_pu

    @property
    def v_min_eff_pu(self) -> FloatArray:
        """The lower limit the controller enforces, ``v_min_pu + margin_lower_pu`` [pu]."""
        return self.v_min_pu + self.margin_lower_pu


_FIELDS = (
    "vm_pu",
    "kp_pu_per_kw",
    "kq_pu_per_kvar",
    "dkp_pu_per_kw",
    "dkq_pu_per_kvar",
    "p_meas_kw",
    "q_meas_kvar",
    "p_mpp_kw",
    "v_min_pu",
    "v_max_pu",
    "margin_upper_pu",
    "margin_lower_pu",
)


def _checked_quickly(*args: ArrayLike | None) -> list[FloatArray] | None:
    """The fields of :class:`ControlInputs` (copies, in ``_FIELDS`` order) when every
    argument is already what the constructor would make of it: ``float64`` arrays of the
    right shapes (the limits and margins also floats) and no negative half-width or margin.
    None otherwise, and :func:`_checked` does the work and names the problems.

    The control loop's inputs take this path every cycle: the same outcome as the checks
    one field at a time, without their ~12 calls' overhead (issue 13).
    """
    f64 = np.dtype(np.float64)
    for a in args[:8]:
        if type(a) is not np.ndarray or a.dtype != f64:
            return None
    arrays = cast("tuple[FloatArray, ...]", args[:8])
    vm, kp, kq, dkp, dkq, p_meas, q_meas, p_mpp = arrays
    if vm.ndim != 1 or kp.ndim != 2:
        return None
    n_meas, n_pv = vm.shape[0], kp.shape[1]
    shape = (n_meas, n_pv)
    if (
        kp.shape != shape
        or kq.shape != shape
        or dkp.shape != shape
        or dkq.shape != shape
        or p_meas.shape != (n_pv,)
        or q_meas.shape != (n_pv,)
        or p_mpp.shape != (n_pv,)
    ):
        return None
    out = [np.array(a, dtype=f64) for a in arrays]
    for x in args[8:]:
        if type(x) is float:
            out.append(np.full(n_meas, x))
        elif type(x) is np.ndarray and x.dtype == f64 and x.shape == (n_meas,):
            out.append(x.copy())
        else:
            return None
    # one test of the signs: NaN compares False, as in the constructor's np.any(x < 0)
    if (np.concatenate([out[3].ravel(), out[4].ravel(), out[10], out[11]]) < 0).any():
        return None
    return out


def _checked(
    *,
    vm_pu: ArrayLike,
    kp_pu_per_kw: ArrayLike,
    kq_pu_per_kvar: ArrayLike,
    dkp_pu_per_kw: ArrayLike | None,
    dkq_pu_per_kvar: ArrayLike | None,
    p_meas_kw: ArrayLike,
    q_meas_kvar: ArrayLike,
    p_mpp_kw: ArrayLike,
    v_min_pu: ArrayLike,
    v_max_pu: ArrayLike,
    margin_upper_pu: ArrayLike,
    margin_lower_pu: ArrayLike,
) -> list[FloatArray]:
    """The fields of :class:`ControlInputs` checked one by one; raises
    :class:`~voltsense.errors.InputDataError` listing every problem."""
    problems: list[str] = []
    vm = np.asarray(vm_pu, dtype=np.float64)
    kp = np.asarray(kp_pu_per_kw, dtype=np.float64)
    if vm.ndim != 1:
        raise InputDataError(f"ControlInputs: vm_pu must be 1-D (n_meas,), got {vm.shape}")
    if kp.ndim != 2:
        raise InputDataError(
            f"ControlInputs: kp_pu_per_kw must be 2-D (n_meas, n_pv), got {kp.shape}"
        )
    n_meas, n_pv = vm.shape[0], kp.shape[1]
    shape = (n_meas, n_pv)
    values = {
        "vm_pu": vm.copy(),
        "kp_pu_per_kw": _as_array("kp_pu_per_kw", kp, shape, problems),
        "kq_pu_per_kvar": _as_array("kq_pu_per_kvar", kq_pu_per_kvar, shape, problems),
        "dkp_pu_per_kw": (
            np.zeros(shape)
            if dkp_pu_per_kw is None
            else _as_array("dkp_pu_per_kw", dkp_pu_per_kw, shape, problems)
        ),
        "dkq_pu_per_kvar": (
            np.zeros(shape)
            if dkq_pu_per_kvar is None
            else _as_array("dkq_pu_per_kvar", dkq_pu_per_kvar, shape, problems)
        ),
        "p_meas_kw": _as_array("p_meas_kw", p_meas_kw, (n_pv,), problems),
        "q_meas_kvar": _as_array("q_meas_kvar", q_meas_kvar, (n_pv,), problems),
        "p_mpp_kw": _as_array("p_mpp_kw", p_mpp_kw, (n_pv,), problems),
        "v_min_pu": _as_vector("v_min_pu", v_min_pu, n_meas, problems),
        "v_max_pu": _as_vector("v_max_pu", v_max_pu, n_meas, problems),
        "margin_upper_pu": _as_vector("margin_upper_pu", margin_upper_pu, n_meas, problems),
        "margin_lower_pu": _as_vector("margin_lower_pu", margin_lower_pu, n_meas, problems),
    }
    for name in ("dkp_pu_per_kw", "dkq_pu_per_kvar", "margin_upper_pu", "margin_lower_pu"):
        if np.any(values[name] < 0):
            problems.append(f"{name}: must be >= 0 (got min {np.nanmin(values[name])!r})")
    if problems:
        raise InputDataError(
            "ControlInputs: " + "; ".join(problems)
            if len(problems) == 1
            else "ControlInputs: " + str(len(problems)) + " problems: " + "; ".join(problems)
        )
    return [values[name] for name in _FIELDS]


@dataclass(frozen=True, eq=False)
class Setpoints:
    """The result of one control cycle.

    Attributes
    ----------
    p_kw, q_kvar : (n_pv,)
        Active / reactive power setpoints [kW], [kvar] (generator sign); NaN when
        ``status`` is ``solver_failed`` or ``invalid_input``. P-only plants get q = 0.
    status : Status
        See :data:`Status`.
    slack_pu : (n_meas,)
        Violation of the enforced (robust, margin-tightened) voltage limits by these
        setpoints [pu]: 0 where the limits hold.
    predicted_vm_pu : (n_meas,)
        Nominal prediction ``v + K̂p Δp + K̂q Δq`` [pu] (NaN at nodes left out).
    protection_pu : (n_meas,)
        Bertsimas–Sim protection of each node's prediction at these setpoints [pu]: the
        worst-case *upward* deviation of the uncertain terms within the budget ``xi``
        (the one the upper limit is checked with).
    solve_ms : float
        Wall time of the whole ``solve`` call [ms].
    dropped_nodes : tuple of int
        Nodes left out of this cycle's constraints because of NaN inputs.
    message : str
        Human-readable detail (solver status on failure).
    protection_lower_pu : (n_meas,) or None
        The worst-case *downward* deviation (checked against the lower limit) [pu]; equal to
        ``protection_pu`` for symmetric intervals. None: not computed (pass-through).
    nominal_slack_pu : (n_meas,) or None
        Violation of the enforced limits by the nominal prediction ``predicted_vm_pu``
        [pu]; 0 where it is inside them. None: not computed (pass-through).
    sign_conflicts : int
        Coefficients whose whole interval was negative this cycle, against the physical
        sign prior (read as ``[0, |K̂| + ΔK]``, no lever); see
        :mod:`voltsense.control.uncertainty`.
    """

    p_kw: FloatArray
    q_kvar: FloatArray
    status: Status
    slack_pu: FloatArray
    predicted_vm_pu: FloatArray
    protection_pu: FloatArray
    solve_ms: float
    dropped_nodes: tuple[int, ...] = ()
    message: str = ""
    protection_lower_pu: FloatArray | None = None
    nominal_slack_pu: FloatArray | None = None
    sign_conflicts: int = 0

    @property
    def ok(self) -> bool:
        """True when the setpoints are usable (the caller applies them)."""
        return self.status in USABLE_STATUSES


class Controller(Protocol):
    """What the control loop needs from a controller.

    ``solve`` never raises on numerical trouble: it returns a :class:`Setpoints` whose
    ``status`` says what happened. ``local_settings`` is not None for the ``local``
    controller: the simulator/inverter then runs
    :class:`~voltsense.control.local.LocalInverterControl` every second on top of the
    (pass-through) setpoints.
    """

    name: str
    plants: tuple[PlantSpec, ...]
    n_meas: int

    @property
    def local_settings(self) -> LocalSettings | None: ...

    def solve(self, inputs: ControlInputs) -> Setpoints: ...
