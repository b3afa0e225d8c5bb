"""A local safety net under the central setpoints: IEEE 1547-2018 curves just above the limits.

Each inverter keeps a volt-watt curve (and, if it is four-quadrant, a volt-var curve) on the
voltage at its own terminals, with its first breakpoint ``V1 = v_max + offset`` just above
the central controller's upper limit:

* volt-watt: the active power limit is what the central setpoint allows (``min(p_set,
  p_available)``) below ``V1`` and falls linearly to 0 at ``V2 = V1 + width`` (flat beyond,
  the standard's Table 10 shape, referred to the available power as the standard permits,
  so that the curve bites at once whatever the plant's output);
* volt-var: the central reactive setpoint below ``V1``, moving linearly to an absorption
  of ``q_share`` of the rating at ``V2`` (the standard's V3..V4 branch), never above the
  central setpoint.

**The central setpoint is the cap, and the curve can only lower it**: the inverter delivers
``p = f_vw(V) · min(p_set, p_available)`` with ``0 <= f_vw <= 1`` and
``q = min(q_set, q_vv(V))`` (generator sign:
lower is less injection, more absorption), then its capability (rating, power factor). So
while the central controller holds the voltage below ``v_max`` the curves never act; they
act between cycles, on a fallback and on a loss of communication, when the central
setpoints fail to hold the voltage.

IEEE 1547-2018 allows volt-watt ``V1`` in 1.05–1.09 pu; a curve starting at 1.041 pu needs an
inverter that accepts settings outside the standard's ranges (most SunSpec DER models do:
curves are written point by point). Its shape and response (open-loop response time 0.5 s,
the standard's minimum, so that it settles within a second) are the standard's. In
simulation the curve is part of the inverter model and settles within each 1-s step
(:func:`settle`); live, it is written to the inverters (docs/control.md, "Between the
cycles").
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from voltsense.errors import ConfigError

__all__ = ["SafetyNet", "SafetyNetCurves", "SettleResult", "settle"]

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class SafetyNetCurves:
    """The curves' breakpoints.

    Parameters
    ----------
    v1_pu, v2_pu : float
        Where the curves start and where volt-watt reaches 0 / volt-var its limit [pu].
    q_share : float
        Volt-var absorption at ``v2_pu`` as a share of the rating [-].
    volt_var : bool
        Whether four-quadrant inverters use the volt-var curve.
    """

    v1_pu: float
    v2_pu: float
    q_share: float = 0.44
    volt_var: bool = True

    def __post_init__(self) -> None:
        problems = []
        if not (math.isfinite(self.v1_pu) and math.isfinite(self.v2_pu)):
            problems.append(f"v1_pu={self.v1_pu!r}, v2_pu={self.v2_pu!r} must be finite [pu]")
        elif not 0 < self.v1_pu < self.v2_pu:
            problems.append(f"need 0 < v1_pu < v2_pu, got {self.v1_pu}, {self.v2_pu} [pu]")
        if not 0 <= self.q_share <= 1:
            problems.append(f"q_share={self.q_share!r} must lie in [0, 1]")
        if problems:
            raise ConfigError(problems, source="safety net")

    @classmethod
    def above(
        cls, v_max_pu: float, *, offset_pu: float, width_pu: float, **kwargs: object
    ) -> SafetyNetCurves:
        """Curves starting ``offset_pu`` above ``v_max_pu`` and ``width_pu`` wide."""
        v1 = float(v_max_pu) + float(offset_pu)
        return cls(v1_pu=v1, v2_pu=v1 + float(width_pu), **kwargs)  # type: ignore[arg-type]


class SafetyNet:
    """The curves of every plant (vectorised over time and plants).

    Parameters
    ----------
    curves : SafetyNetCurves
    s_kva : (n_pv,)
        Ratings [kVA] (rated active power = ``s_kva``).
    q_capable : (n_pv,) bool
        Four-quadrant plants (volt-var applies to these).
    """

    def __init__(self, curves: SafetyNetCurves, *, s_kva: ArrayLike, q_capable: ArrayLike):
        self.curves = curves
        self.s_kva = np.asarray(s_kva, dtype=float)
        self.q_capable = np.asarray(q_capable, dtype=bool)

    def acts(self, vm_pu: ArrayLike) -> NDArray[np.bool_]:
        """Per row, whether any plant's terminal voltage is above ``V1`` (the curves act)."""
        v = np.atleast_2d(np.asarray(vm_pu, dtype=float))
        with np.errstate(invalid="ignore"):
            return np.asarray((v > self.curves.v1_pu).any(axis=1))

    def limits(
        self,
        vm_pu: ArrayLike,
        p_set_kw: ArrayLike,
        q_set_kvar: ArrayLike,
        p_available_kw: ArrayLike,
    ) -> tuple[FloatArray, FloatArray]:
        """The setpoints after the curves: ``f_vw(V)·min(p_set, p_avail)``, ``min(q_set, q_vv(V))``.

        Parameters
        ----------
        vm_pu : (..., n_pv)
            Voltage at each plant's terminals [pu]; NaN: the curve does not act.
        p_set_kw, q_set_kvar : (..., n_pv)
            Central setpoints [kW], [kvar] (generator sign).
        p_available_kw : (..., n_pv)
            Available (MPP) power [kW].

        Returns
        -------
        p_kw, q_kvar : (..., n_pv)
            Never above the central setpoints.
        """
        c = self.curves
        v = np.asarray(vm_pu, dtype=float)
        v = np.where(np.isfinite(v), v, 0.0)
        frac = np.clip((v - c.v1_pu) / (c.v2_pu - c.v1_pu), 0.0, 1.0)
        p_set = np.asarray(p_set_kw, dtype=float)
        q_set = np.asarray(q_set_kvar, dtype=float)
        allowed = np.minimum(np.minimum(p_set, np.asarray(p_available_kw, dtype=float)), self.s_kva)
        p = (1.0 - frac) * np.maximum(allowed, 0.0)
        q = q_set
        if c.volt_var:
            # From the central setpoint at V1 to full absorption at V2, never above q_set.
            full = -c.q_share * self.s_kva
            q_vv = q_set - frac * (q_set - full)
            q = np.where(self.q_capable, np.minimum(q_set, q_vv), q_set)
        return p, q


@dataclass(frozen=True)
class SettleResult:
    """The inverters' steady state within one step under the curves."""

    p_kw: FloatArray
    q_kvar: FloatArray
    vm_pu: FloatArray
    iterations: int
    converged: bool


def settle(
    net: SafetyNet,
    solve: Callable[[FloatArray, FloatArray], FloatArray],
    deliver: Callable[[FloatArray, FloatArray], tuple[FloatArray, FloatArray]],
    p_set_kw: ArrayLike,
    q_set_kvar: ArrayLike,
    p_available_kw: ArrayLike,
    *,
    tol_kw: float = 1e-3,
    max_iter: int = 60,
) -> SettleResult:
    """The steady state of the curves against the grid, row by row (a fixed point).

    Parameters
    ----------
    net : SafetyNet
    solve : callable
        ``(p_kw, q_kvar) (T, n_pv) -> vm_pu (T, n_pv)``: the plants' terminal voltages with
        these deliveries (a power flow).
    deliver : callable
        ``(p_cap_kw, q_kvar) -> (p_kw, q_kvar)``: what the inverters deliver for these caps
        (available power, rating, power factor).
    p_set_kw, q_set_kvar : (T, n_pv)
        Central setpoints.
    p_available_kw : (T, n_pv)
        Available power.

    The map from delivery to the curves' limits is antitone (more power, higher voltage,
    lower limit), so plain iteration oscillates when the curve is steep; a damped
    iteration whose step halves whenever the residual grows converges for any slope.
    """
    p_set = np.atleast_2d(np.asarray(p_set_kw, dtype=float))
    q_set = np.atleast_2d(np.asarray(q_set_kvar, dtype=float))
    p_avail = np.atleast_2d(np.asarray(p_available_kw, dtype=float))
    p, q = deliver(p_set, q_set)
    vm = solve(p, q)
    step = 0.5
    last = math.inf
    for it in range(1, max_iter + 1):
        p_lim, q_lim = net.limits(vm, p_set, q_set, p_avail)
        p_target, q_target = deliver(p_lim, q_lim)
        residual = float(np.max(np.abs(p_target - p), initial=0.0)) + float(
            np.max(np.abs(q_target - q), initial=0.0)
        )
        if residual <= tol_kw:
            return SettleResult(p_target, q_target, solve(p_target, q_target), it, True)
        if residual > last:
            step = max(step / 2.0, 1.0 / 64.0)
        last = residual
        p = p + step * (p_target - p)
        q = q + step * (q_target - q)
        vm = solve(p, q)
    return SettleResult(p, q, vm, max_iter, False)
