"""The local safety net on a SunSpec inverter: volt-watt (model 132) and volt-var (model 126).

voltsense's curves (:class:`~voltsense.control.safety_net.SafetyNetCurves`, breakpoints
``V1 = v_max + offset`` and ``V2 = V1 + width``) become one SunSpec curve each, two points,
flat beyond its ends (SunSpec holds the last value outside the points):

* **volt-watt, model 132**, ``DeptRef = 2`` (``%WAval``): ``(V1, 100 %)``, ``(V2, 0 %)``.
  The inverter limits its output to ``f(V)·P_avail`` and, as IEEE 1547-2018 and every
  SunSpec inverter do with several active-power limits, delivers the most restrictive of
  that and model 123's ``WMaxLimPct`` (the central setpoint):
  ``p = min(p_set, f(V)·p_available)``. Why ``%WAval`` and not ``%WMax``: referred to the
  rating (``f(V)·WMax``) the curve would not bite until ``f(V)`` fell below the plant's
  share of its rating (a plant at half power would ride through the first half of the
  curve); referred to the available power it bites from ``V1`` on, whatever the output,
  as in simulation.
* **volt-var, model 126**, ``DeptRef = 1`` (``%WMax``, the unit of model 123's
  ``VArWMaxPct``): ``(V1, VArMaxQ1)``, ``(V2, −q_share·S)``. The inverter delivers
  ``q = min(q_set, q_vv(V))`` (generator sign).

**Where this differs from simulation.** voltsense's inverter model scales the central
setpoint, ``p = f(V)·min(p_set, p_available)`` and ``q = q_set − f'(V)·(q_set + q_share·S)``;
a SunSpec inverter takes the minimum of the central setpoint and the curve. The two agree
at and below ``V1`` (no change), at and above ``V2`` (``p = 0``, ``q = −q_share·S``) and
wherever the central setpoint does not curtail (``p_set >= p_available``). While the
central setpoint curtails to ``p_set = r·p_available`` (``r < 1``) the written curve starts
to act only at ``V1 + (1 − r)·(V2 − V1)``, so between ``V1`` and ``V2`` it lowers less
than simulation's; both never raise the output above the central setpoint. The same holds
for volt-var with ``r`` the central Q's position between ``−q_share·S`` and ``VArMaxQ1``.

SunSpec does not say how model 126 combines with model 123's ``VArPct``; IEEE 1547-2018
makes the reactive-power modes exclusive, and a real inverter may let an enabled volt-var
curve replace the central reactive setpoint. The emulator implements the minimum above;
check the inverter, and use ``[safety_net] volt_var = false`` if it replaces (volt-watt
combines with ``WMaxLimPct`` as a limit everywhere).

The voltages are ``% VRef`` (model 121), written as ``100·v_pu`` with ``V_SF = -2`` on
voltsense's server (steps of 0.1 mV pu): the inverter's ``VRef`` must be the voltage
voltsense's per unit refers to. The curve's revert timer (``RvrtTms``) is 0: the curve must
outlive a loss of communication, which is when it matters.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from voltsense.actuation.base import ActuationError
from voltsense.actuation.sunspec_map import (
    VOLT_VAR,
    VOLT_WATT,
    ModelLayout,
    decode_value,
    encode_value,
)
from voltsense.control.safety_net import SafetyNet, SafetyNetCurves
from voltsense.errors import ConfigError, InputDataError

__all__ = [
    "DEPT_REF",
    "CurvePoints",
    "CurveStatus",
    "CurveUnsupportedError",
    "CurveWrite",
    "CurveWriteError",
    "WrittenCurves",
    "curve_header_registers",
    "curve_points_registers",
    "curve_problems",
    "decode_curve",
    "volt_var_curve",
    "volt_watt_curve",
]

FloatArray = NDArray[np.float64]

#: ``DeptRef`` values voltsense writes and its server accepts, per model (132: 1 = %WMax,
#: 2 = %WAval; 126: 1 = %WMax, 2 = %VArMax; 126's 3 = %VArAval is not supported).
DEPT_REF: dict[int, dict[int, str]] = {
    VOLT_WATT.model_id: {1: "%WMax", 2: "%WAval"},
    VOLT_VAR.model_id: {1: "%WMax", 2: "%VArMax"},
}
_Y = {VOLT_WATT.model_id: "W", VOLT_VAR.model_id: "VAr"}
#: Ranges of the dependent values [%]: volt-watt 0..100 (a PV plant does not absorb).
_Y_RANGE = {VOLT_WATT.model_id: (0.0, 100.0), VOLT_VAR.model_id: (-100.0, 100.0)}


class CurveWriteError(ActuationError):
    """Writing or verifying a curve failed (refused, timed out, or read back different)."""


class CurveUnsupportedError(CurveWriteError):
    """The inverter does not expose the curve model (or not one voltsense can write)."""


@dataclass(frozen=True)
class CurvePoints:
    """One SunSpec curve: points ``(V_k [% VRef], Y_k [% of DeptRef])``, flat beyond its ends.

    Attributes
    ----------
    model_id : {132, 126}
        Volt-watt or volt-var.
    dept_ref : int
        SunSpec ``DeptRef`` (see :data:`DEPT_REF`).
    v_pct : tuple of float
        Voltages, strictly increasing [% VRef].
    y_pct : tuple of float
        Watts or vars at those voltages [% of the ``DeptRef`` quantity].
    """

    model_id: int
    dept_ref: int
    v_pct: tuple[float, ...]
    y_pct: tuple[float, ...]

    def __post_init__(self) -> None:
        problems = []
        if self.model_id not in DEPT_REF:
            problems.append(f"model_id={self.model_id!r}; allowed: 132, 126")
        elif self.dept_ref not in DEPT_REF[self.model_id]:
            allowed = ", ".join(f"{k} ({v})" for k, v in DEPT_REF[self.model_id].items())
            problems.append(f"dept_ref={self.dept_ref!r}; allowed: {allowed}")
        if not 1 <= len(self.v_pct) == len(self.y_pct) <= 20:
            problems.append("v_pct and y_pct need the same length, 1..20 points")
        values = (*self.v_pct, *self.y_pct)
        if not all(math.isfinite(v) for v in values):
            problems.append(f"points must be finite, got {self.v_pct}, {self.y_pct}")
        elif any(b <= a for a, b in zip(self.v_pct, self.v_pct[1:], strict=False)):
            problems.append(f"v_pct must increase strictly, got {self.v_pct}")
        if problems:
            raise ConfigError(problems, source="SunSpec curve")

    def at(self, v_pct: ArrayLike) -> FloatArray:
        """The curve's value at ``v_pct`` [% VRef] (flat beyond the first and last points)."""
        v = np.asarray(v_pct, dtype=float)
        return np.asarray(np.interp(v, self.v_pct, self.y_pct), dtype=float)


def volt_watt_curve(curves: SafetyNetCurves) -> CurvePoints:
    """Model 132's curve for ``curves``: ``(V1, 100 % WAval)``, ``(V2, 0 %)``."""
    return CurvePoints(132, 2, (100.0 * curves.v1_pu, 100.0 * curves.v2_pu), (100.0, 0.0))


def volt_var_curve(
    curves: SafetyNetCurves, *, s_kva: float, w_max_w: float, var_max_var: float | None
) -> CurvePoints:
    """Model 126's curve for ``curves``: ``(V1, VArMaxQ1)``, ``(V2, −q_share·S)`` in % WMax.

    Parameters
    ----------
    curves : SafetyNetCurves
    s_kva : float
        The plant's rating [kVA] (``q_share`` is a share of it).
    w_max_w : float
        The inverter's ``WMax`` [W] (the unit of the points).
    var_max_var : float or None
        The inverter's ``VArMaxQ1`` [var] (None: ``WMax``): the value at and below ``V1``,
        where the curve leaves the central setpoint alone.
    """
    top = 100.0 if var_max_var is None else 100.0 * abs(var_max_var) / w_max_w
    bottom = -100.0 * curves.q_share * s_kva * 1000.0 / w_max_w
    return CurvePoints(
        126,
        1,
        (100.0 * curves.v1_pu, 100.0 * curves.v2_pu),
        (min(top, 100.0), max(bottom, -100.0)),
    )


def _raw(value: float, sf: int) -> int:
    return round(value / 10.0**sf)


def curve_points_registers(
    model: ModelLayout, points: CurvePoints, *, v_sf: int, y_sf: int
) -> list[int]:
    """Registers from ``ActPt`` to the last written point (``ActPt``, ``DeptRef``, ``V1``,
    ``Y1``... ``Vn``, ``Yn``) of one curve group, with the device's scale factors."""
    y = _Y[model.model_id]
    regs = encode_value(model.point("ActPt", 1), len(points.v_pct))
    regs += encode_value(model.point("DeptRef", 1), points.dept_ref)
    for k, (v, w) in enumerate(zip(points.v_pct, points.y_pct, strict=True), start=1):
        regs += encode_value(model.point(f"V{k}", 1), _raw(v, v_sf))
        regs += encode_value(model.point(f"{y}{k}", 1), _raw(w, y_sf))
    return regs


def curve_header_registers(*, enabled: bool, active_curve: int) -> list[int]:
    """``ActCrv``, ``ModEna``, ``WinTms``, ``RvrtTms``, ``RmpTms`` (timers 0: at once, no
    revert, no ramp)."""
    return [active_curve, 1 if enabled else 0, 0, 0, 0]


def _get(
    model: ModelLayout, regs: Sequence[int], name: str, curve: int | None = None
) -> int | None:
    p = model.point(name, curve)
    off = model.offset(name, curve)
    value = decode_value(p, regs[off : off + p.size])
    return value if isinstance(value, int) or value is None else None


def decode_curve(
    model: ModelLayout, regs: Sequence[int], *, curve: int = 1, active_only: bool = True
) -> CurvePoints | None:
    """The curve in ``regs`` (the model's registers from its ``ID`` register).

    ``active_only``: ``None`` unless the mode is enabled (``ModEna`` bit 0) and ``curve`` is
    the active one. ``None`` also if the curve has no point or a point is not implemented.
    """
    if active_only:
        ena = _get(model, regs, "ModEna")
        if ena is None or not ena & 1 or _get(model, regs, "ActCrv") != curve:
            return None
    v_sf, y_sf = _get(model, regs, "V_SF"), _get(model, regs, "DeptRef_SF")
    n, dept = _get(model, regs, "ActPt", curve), _get(model, regs, "DeptRef", curve)
    if v_sf is None or y_sf is None or not n or dept is None or n > 20:
        return None
    y = _Y[model.model_id]
    v_raw = [_get(model, regs, f"V{k}", curve) for k in range(1, n + 1)]
    y_raw = [_get(model, regs, f"{y}{k}", curve) for k in range(1, n + 1)]
    if any(v is None for v in v_raw) or any(w is None for w in y_raw):
        return None
    try:
        return CurvePoints(
            model.model_id,
            dept,
            tuple(float(v) * 10.0**v_sf for v in v_raw if v is not None),
            tuple(float(w) * 10.0**y_sf for w in y_raw if w is not None),
        )
    except ConfigError:
        return None


def curve_problems(model: ModelLayout, regs: Sequence[int]) -> list[tuple[str, str]]:
    """What is wrong with the registers of a curve model, as ``(reason, detail)`` pairs
    (reason ``"out_of_range"`` or ``"unsupported"``); empty if the server can apply them."""
    out: list[tuple[str, str]] = []
    ena = _get(model, regs, "ModEna")
    if ena not in (0, 1):
        out.append(("out_of_range", f"ModEna={ena}; allowed: 0, 1 (bit 0: enabled)"))
    n_curves = _get(model, regs, "NCrv") or 0
    n_points = _get(model, regs, "NPt") or 0
    active = _get(model, regs, "ActCrv")
    if active is None or not 0 <= active <= n_curves:
        out.append(("out_of_range", f"ActCrv={active}; allowed: 0..{n_curves}"))
    v_sf, y_sf = _get(model, regs, "V_SF") or 0, _get(model, regs, "DeptRef_SF") or 0
    lo, hi = _Y_RANGE[model.model_id]
    y = _Y[model.model_id]
    for c in range(1, n_curves + 1):
        n = _get(model, regs, "ActPt", c)
        if n is None or not 0 <= n <= n_points:
            out.append(("out_of_range", f"curve {c} ActPt={n}; allowed: 0..{n_points}"))
            continue
        dept = _get(model, regs, "DeptRef", c)
        if n and dept not in DEPT_REF[model.model_id]:
            reason = "unsupported" if model.model_id == 126 and dept == 3 else "out_of_range"
            allowed = ", ".join(f"{k} ({v})" for k, v in DEPT_REF[model.model_id].items())
            out.append((reason, f"curve {c} DeptRef={dept}; allowed: {allowed}"))
        last = -math.inf
        for k in range(1, n + 1):
            v_raw, y_raw = _get(model, regs, f"V{k}", c), _get(model, regs, f"{y}{k}", c)
            if v_raw is None or y_raw is None:
                out.append(("out_of_range", f"curve {c} point {k} is not set"))
                break
            v, w = v_raw * 10.0**v_sf, y_raw * 10.0**y_sf
            if not v > last:
                out.append(("out_of_range", f"curve {c} V{k}={v:g} %: voltages must increase"))
            if not lo <= w <= hi:
                out.append(("out_of_range", f"curve {c} {y}{k}={w:g} %; allowed {lo:g}..{hi:g}"))
            last = v
    if ena == 1 and active and active <= n_curves and not _get(model, regs, "ActPt", active):
        out.append(("out_of_range", f"ModEna=1 but curve {active} has no points (ActPt=0)"))
    return out


CurveStatus = Literal["written", "unsupported", "failed"]


@dataclass(frozen=True)
class CurveWrite:
    """The outcome of writing the safety net to one inverter.

    Attributes
    ----------
    plant : str
    status : {"written", "unsupported", "failed"}
        ``written``: volt-watt (and volt-var, if asked for and exposed) written, enabled
        and read back equal; ``unsupported``: the inverter has no model 132 (no curve);
        ``failed``: refused, timed out or read back different after the retries.
    curves : dict
        Model id -> the curve read back from the inverter after writing.
    skipped : dict
        Model id -> why that model was not written (volt-var on a P-only plant, a model
        the inverter lacks).
    attempts : int
        Attempts of the last model written.
    error : str
        What failed (empty if written).
    """

    plant: str
    status: CurveStatus
    curves: dict[int, CurvePoints] = field(default_factory=dict)
    skipped: dict[int, str] = field(default_factory=dict)
    attempts: int = 0
    error: str = ""

    def raise_for_status(self) -> None:
        """Raise :class:`CurveUnsupportedError` or :class:`CurveWriteError` unless written."""
        if self.status == "unsupported":
            raise CurveUnsupportedError(f"SunSpec inverter {self.plant}: {self.error}")
        if self.status == "failed":
            raise CurveWriteError(f"SunSpec inverter {self.plant}: {self.error}")


class WrittenCurves(SafetyNet):
    """The response of SunSpec inverters to the curves written to them (the emulator's model).

    Per plant, ``p = min(p_set, p_available, S, vw(V)·ref)`` with ``ref = p_available``
    (``%WAval``) or ``WMax`` (``%WMax``), and ``q = min(q_set, vv(V)·ref)`` with
    ``ref = WMax`` or ``VArMaxQ1`` on four-quadrant plants: the curve can only lower the
    central setpoint (module docstring). Usable with
    :func:`voltsense.control.safety_net.settle`.

    Parameters
    ----------
    volt_watt, volt_var : sequence of CurvePoints or None
        Per plant, the active curve (None: none enabled).
    s_kva : (n_pv,)
        Ratings [kVA] (``WMax``).
    q_max_kvar : (n_pv,)
        ``VArMaxQ1`` [kvar].
    q_capable : (n_pv,) bool
    """

    def __init__(
        self,
        *,
        volt_watt: Sequence[CurvePoints | None],
        volt_var: Sequence[CurvePoints | None],
        s_kva: ArrayLike,
        q_max_kvar: ArrayLike,
        q_capable: ArrayLike,
    ) -> None:
        self.volt_watt = tuple(volt_watt)
        self.volt_var = tuple(volt_var)
        n = len(self.volt_watt)
        if len(self.volt_var) != n:
            raise InputDataError("volt_watt and volt_var need one entry per plant")
        written = [c for c in (*self.volt_watt, *self.volt_var) if c is not None]
        lo = min((c.v_pct[0] for c in written), default=100.0) / 100.0
        hi = max((c.v_pct[-1] for c in written), default=lo * 100.0 + 1.0) / 100.0
        super().__init__(
            SafetyNetCurves(v1_pu=lo, v2_pu=max(hi, lo + 1e-6)), s_kva=s_kva, q_capable=q_capable
        )
        self.q_max_kvar = np.asarray(q_max_kvar, dtype=float)
        #: Below this terminal voltage [pu] no written curve restricts anything.
        self.v_act_pu = np.array(
            [
                min([_first_bite(c) for c in (vw, vv) if c is not None], default=math.inf)
                for vw, vv in zip(self.volt_watt, self.volt_var, strict=True)
            ]
        )

    @property
    def any(self) -> bool:
        """Whether any plant has a curve enabled."""
        return bool(np.isfinite(self.v_act_pu).any())

    def acts(self, vm_pu: ArrayLike) -> NDArray[np.bool_]:
        """Per row, whether some plant's terminal voltage reaches its curve."""
        v = np.atleast_2d(np.asarray(vm_pu, dtype=float))
        with np.errstate(invalid="ignore"):
            return np.asarray((v >= self.v_act_pu).any(axis=1))

    def limits(
        self,
        vm_pu: ArrayLike,
        p_set_kw: ArrayLike,
        q_set_kvar: ArrayLike,
        p_available_kw: ArrayLike,
    ) -> tuple[FloatArray, FloatArray]:
        """The setpoints after the written curves (never above the central ones)."""
        v = np.asarray(vm_pu, dtype=float)
        p_set = np.asarray(p_set_kw, dtype=float)
        q_set = np.asarray(q_set_kvar, dtype=float)
        avail = np.maximum(np.nan_to_num(np.asarray(p_available_kw, dtype=float)), 0.0)
        shape = np.broadcast_shapes(v.shape, p_set.shape, q_set.shape, avail.shape)
        v, p_set, q_set, avail = (np.broadcast_to(a, shape) for a in (v, p_set, q_set, avail))
        p = np.maximum(np.minimum(np.minimum(p_set, avail), self.s_kva), 0.0)
        q = np.array(q_set, dtype=float)
        for j, (vw, vv) in enumerate(zip(self.volt_watt, self.volt_var, strict=True)):
            vj = v[..., j]
            known = np.isfinite(vj)
            v_pct = 100.0 * np.where(known, vj, 0.0)
            if vw is not None:
                ref = avail[..., j] if vw.dept_ref == 2 else self.s_kva[j]
                limit = np.maximum(vw.at(v_pct), 0.0) / 100.0 * ref
                p[..., j] = np.where(known, np.minimum(p[..., j], limit), p[..., j])
            if vv is not None and self.q_capable[j]:
                ref_q = self.s_kva[j] if vv.dept_ref == 1 else self.q_max_kvar[j]
                q_vv = vv.at(v_pct) / 100.0 * ref_q
                q[..., j] = np.where(known, np.minimum(q[..., j], q_vv), q[..., j])
        return p, q


def _first_bite(c: CurvePoints) -> float:
    """The lowest terminal voltage [pu] at which the curve may restrict: its first point,
    or everywhere (``-inf``) for a volt-watt curve that starts below 100 %."""
    if c.model_id == VOLT_WATT.model_id and c.y_pct[0] < 100.0:
        return -math.inf
    return c.v_pct[0] / 100.0
