"""Plausibility screens between the PMU streams and the control loop's window.

A PMU (or anything on the PMU network) can send values no grid produces. Three screens
keep them from steering the controller, each counted and logged by the runner:

* :class:`ReportScreen`, per PMU report, before the aligner: every voltage magnitude
  within ``[vm_min_pu, vm_max_pu]`` of its bus's base voltage, every current magnitude at
  most ``current_max_a``, FREQ within ``freq_dev_max_hz`` of nominal, nothing infinite.
  A report that fails is dropped whole (``implausible``).
* :class:`StepGate`, per 1-s row, before the window: a bus voltage that moved more than
  ``max_step_pu`` in one second *relative to the slack* (an upstream tap step moves every
  bus together and passes) is held out (NaN, a dropout for the estimator). If every output
  bus jumps together while the slack jumps, the slack is the outlier. A new level that
  persists ``step_reanchor_s`` seconds is accepted: a real, lasting change.
* :func:`estimate_problem`, after every cycle: an estimate or half-width that is not
  finite or beyond ``max_coefficient`` makes the runner roll the estimator back to its
  state before the cycle and fall back; :func:`estimator_state_problem` checks a
  checkpoint's estimator the same way before it is written or restored.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

from voltsense.live.c37118 import PhasorSample
from voltsense.live.site import Limits

__all__ = ["ReportScreen", "StepGate", "estimate_problem", "estimator_state_problem"]

FloatArray = NDArray[np.float64]


class ReportScreen:
    """Physical bounds of one PMU's reports.

    Parameters
    ----------
    voltage_base_v : sequence of float
        Phase base voltage [V] of each voltage phasor, in the order of the configuration.
    voltage_index, current_index : sequence of int
        Positions of the voltage and current phasors in a report.
    nominal_hz : float
        FNOM of the PMU.
    limits : Limits
        The site's bounds.
    """

    def __init__(
        self,
        *,
        voltage_base_v: Sequence[float],
        voltage_index: Sequence[int],
        current_index: Sequence[int],
        nominal_hz: float,
        limits: Limits,
    ) -> None:
        base = list(voltage_base_v)
        self._v = [
            (k, limits.vm_min_pu * b, limits.vm_max_pu * b)
            for k, b in zip(voltage_index, base, strict=True)
        ]
        self._i = list(current_index)
        self._i_max = limits.current_max_a
        self._f_lo = nominal_hz - limits.freq_dev_max_hz
        self._f_hi = nominal_hz + limits.freq_dev_max_hz
        self._vm_lo_pu = limits.vm_min_pu
        self._vm_hi_pu = limits.vm_max_pu
        self._base = base

    def problem(self, sample: PhasorSample) -> str | None:
        """Why ``sample`` is implausible, or None. NaN (absent data) is not a problem."""
        ph = sample.phasors
        for n, (k, lo, hi) in enumerate(self._v):
            z = ph[k]
            if z != z:  # NaN: absent
                continue
            m = abs(z)
            if not lo <= m <= hi:
                return (
                    f"voltage phasor {k}: |V| = {m:.6g} V = {m / self._base[n]:.6g} pu; "
                    f"allowed {self._vm_lo_pu:g}..{self._vm_hi_pu:g} pu"
                )
            if not math.isfinite(z.real + z.imag):
                return f"voltage phasor {k}: {z!r} is not finite"
        for k in self._i:
            z = ph[k]
            if z != z:
                continue
            m = abs(z)
            if not m <= self._i_max or not math.isfinite(z.real + z.imag):
                return f"current phasor {k}: |I| = {m:.6g} A; allowed at most {self._i_max:g} A"
        f = sample.freq_hz
        if f == f and not self._f_lo <= f <= self._f_hi:
            return f"FREQ = {f:.6g} Hz; allowed {self._f_lo:g}..{self._f_hi:g} Hz"
        return None


class StepGate:
    """Hold implausible one-second voltage jumps out of the estimation window.

    Parameters
    ----------
    n_buses : int
        Voltage magnitudes per row, the slack first.
    max_step_pu : float
        Largest plausible one-second change relative to the slack [pu].
    reanchor_s : int
        A held-out level that persists this many seconds is accepted [s].
    """

    def __init__(self, n_buses: int, *, max_step_pu: float, reanchor_s: int) -> None:
        self.max_step_pu = float(max_step_pu)
        self.reanchor_s = int(reanchor_s)
        self._last = np.full(n_buses, np.nan)  # last accepted value per bus
        self._last_soc = np.full(n_buses, -(10**12), dtype=np.int64)
        self._held = np.zeros(n_buses, dtype=np.int64)  # consecutive seconds held out
        #: Values held out so far, per bus.
        self.held_out = np.zeros(n_buses, dtype=np.int64)
        #: Times a new level was accepted after ``reanchor_s``.
        self.reanchored = 0

    def screen(self, soc: int, vm_pu: FloatArray) -> NDArray[np.bool_]:
        """A mask of the values of ``vm_pu`` (second ``soc``) to hold out."""
        vm = np.asarray(vm_pu, dtype=float)
        ok = np.isfinite(vm)
        fresh = ok & np.isfinite(self._last) & (soc - self._last_soc <= self.reanchor_s)
        step = np.where(fresh, vm - self._last, 0.0)
        slack_ok = bool(fresh[0])
        rel = step - (step[0] if slack_ok else 0.0)
        rel[0] = 0.0
        bad = fresh & (np.abs(rel) > self.max_step_pu)
        bad[0] = False
        outputs = fresh[1:]
        if (
            slack_ok
            and abs(step[0]) > self.max_step_pu
            and outputs.any()
            and bad[1:][outputs].all()
        ):
            # every output "jumped" relative to the slack: the slack is the outlier
            bad[:] = False
            bad[0] = True
            bad[1:] = fresh[1:] & (np.abs(step[1:]) > self.max_step_pu)
        reanchor = bad & (self._held + 1 >= self.reanchor_s)
        if reanchor.any():
            self.reanchored += int(reanchor.sum())
            bad &= ~reanchor
        self._held = np.where(bad, self._held + 1, 0)
        self.held_out += bad
        take = ok & ~bad
        self._last = np.where(take, vm, self._last)
        self._last_soc = np.where(take, soc, self._last_soc)
        return bad


def _worst(values: Any) -> float:
    a = np.asarray(values, dtype=float)
    if a.size == 0:
        return 0.0
    if not np.isfinite(a).all():
        return math.inf
    return float(np.max(np.abs(a)))


def estimate_problem(coefficients: Mapping[str, Any], *, max_coefficient: float) -> str | None:
    """Why a cycle's estimates are implausible, or None.

    Parameters
    ----------
    coefficients : mapping of str to array
        Named coefficient and half-width arrays, e.g. ``{"Kp": ..., "dKp": ...}``; NaN
        (no estimate yet) is not a problem, infinities are.
    max_coefficient : float
        Largest plausible magnitude [pu/kW, pu/kvar].
    """
    for name, values in coefficients.items():
        a = np.asarray(values, dtype=float)
        a = a[~np.isnan(a)]
        worst = _worst(a)
        if not worst <= max_coefficient:
            return f"{name} reaches {worst:.3g}; allowed at most {max_coefficient:g}"
    return None


def estimator_state_problem(state: Mapping[str, Any]) -> str | None:
    """Why a checkpointed estimator state (``RecursiveLeastSquares.state()``) must not be
    written or restored (a non-finite number in one of its arrays), or None."""

    def walk(obj: Any, path: str) -> str | None:
        if isinstance(obj, bool | str) or obj is None:
            return None
        if isinstance(obj, int | float | np.number):
            return None  # settings (a limit may be infinite); the numbers are in arrays
        if isinstance(obj, np.ndarray):
            if obj.dtype.kind in "fc" and not np.isfinite(obj).all():
                return f"{path} holds non-finite values"
            return None
        if isinstance(obj, Mapping):
            for k, v in obj.items():
                found = walk(v, f"{path}.{k}" if path else str(k))
                if found:
                    return found
            return None
        if isinstance(obj, list | tuple):
            try:
                a = np.asarray(obj, dtype=float)
            except (TypeError, ValueError):
                for i, v in enumerate(obj):
                    found = walk(v, f"{path}[{i}]")
                    if found:
                        return found
                return None
            return None if np.isfinite(a).all() else f"{path} holds non-finite values"
        return None

    return walk(state, "estimator")
