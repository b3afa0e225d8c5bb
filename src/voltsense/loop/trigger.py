"""Event-triggered cycles: an extra cycle when the grid leaves what the last cycle expected.

Between two regular cycles the loop watches every 1-s row it ingests. An extra cycle is due
when, at some PMU bus,

* the measured voltage is outside ``[v_min + band, v_max − band]`` **and** beyond the voltage
  the last cycle expected there (the controller's prediction; the measurement at the cycle
  when there was none) by more than ``rise`` in the same direction, or
* a plant's measured active power moved by more than ``output_jump`` × its rating since the
  last cycle.

The second condition of the voltage rule is what keeps the trigger quiet while a controller
deliberately holds a bus just under the limit: only what the decision did not anticipate
(a slack step, a cloud edge, a load switching) counts. A minimum interval between triggered
cycles and a cap per period bound the chattering; every suppressed trigger is counted.
The same object serves simulation and live operation (docs/control.md, "Between the
cycles").
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from voltsense.errors import ConfigError

__all__ = ["EventTrigger", "TriggerCounters", "TriggerReason", "TriggerSettings"]

log = logging.getLogger(__name__)

FloatArray = NDArray[np.float64]
TriggerReason = Literal["", "overvoltage", "undervoltage", "output_jump"]


@dataclass(frozen=True)
class TriggerSettings:
    """When an extra cycle is due between the regular ones.

    Parameters
    ----------
    enabled : bool
        Watch the rows between cycles at all.
    band_pu : float
        δ: the voltage band is ``[v_min + δ, v_max − δ]`` [pu].
    rise_pu : float
        How far beyond the last cycle's expectation a voltage must be [pu] (about 10 σ of
        a class-0.2 PMU's magnitude noise by default).
    output_jump : float
        A plant's measured P moving by more than this share of its rating since the last
        cycle triggers [-]; 0 disables the rule.
    min_interval_s : int
        Least time between two triggered cycles [s] (a triggered cycle may run one second
        after a regular one).
    max_per_period : int
        Most triggered cycles between two regular cycles.
    """

    enabled: bool = True
    band_pu: float = 0.002
    rise_pu: float = 0.002
    output_jump: float = 0.25
    min_interval_s: int = 5
    max_per_period: int = 2

    def __post_init__(self) -> None:
        problems = []
        if not isinstance(self.enabled, bool):
            problems.append(f"enabled={self.enabled!r} must be true or false")
        for name in ("band_pu", "rise_pu", "output_jump"):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and math.isfinite(value) and value >= 0):
                problems.append(f"{name}={value!r} must be a finite number >= 0")
        for name in ("min_interval_s", "max_per_period"):
            value = getattr(self, name)
            if not (isinstance(value, int) and not isinstance(value, bool) and value >= 0):
                problems.append(f"{name}={value!r} must be an integer >= 0")
        if problems:
            raise ConfigError(problems, source="trigger settings")


@dataclass
class TriggerCounters:
    """Totals of the trigger (reported as ``timing.triggered_cycles`` and in ``details``)."""

    triggered: int = 0
    by_reason: dict[str, int] = field(default_factory=dict)
    suppressed_interval: int = 0
    suppressed_cap: int = 0


class EventTrigger:
    """Watches 1-s rows between cycles and says when an extra cycle is due.

    Parameters
    ----------
    settings : TriggerSettings
    v_min_pu, v_max_pu : float
        The loop's voltage limits [pu].
    n_meas : int
        Measured buses without the slack (the rows' ``vm`` columns after the first).
    rating_kw : (n_pv,)
        The plants' ratings [kW] (the scale of ``output_jump``).
    period_s : int
        The regular period [s] (the cap counts per period).
    """

    def __init__(
        self,
        settings: TriggerSettings,
        *,
        v_min_pu: float,
        v_max_pu: float,
        n_meas: int,
        rating_kw: ArrayLike,
        period_s: int,
    ) -> None:
        self.settings = settings
        self.v_min_pu = float(v_min_pu)
        self.v_max_pu = float(v_max_pu)
        self.period_s = int(period_s)
        self.rating_kw = np.asarray(rating_kw, dtype=float)
        self.counters = TriggerCounters()
        self._expected = np.full(n_meas, np.nan)
        self._p_ref = np.full(self.rating_kw.size, np.nan)
        self._set_bounds()
        self._last_cycle: int | None = None
        self._last_triggered: int | None = None
        self._in_period = 0
        self._suppressed_at: set[int] = set()

    def reset_reference(
        self,
        second: int,
        *,
        expected_vm_pu: ArrayLike,
        plant_p_kw: ArrayLike,
        regular: bool,
    ) -> None:
        """A cycle ran at ``second``: what it expected becomes the reference.

        ``expected_vm_pu`` (n_meas,) is the voltage the decision expects (NaN entries: no
        expectation, that bus triggers on the band alone); ``plant_p_kw`` the plants'
        measured P it decided on (NaN: unknown, no jump rule for that plant).
        """
        self._expected = np.asarray(expected_vm_pu, dtype=float).copy()
        self._p_ref = np.asarray(plant_p_kw, dtype=float).copy()
        self._set_bounds()
        self._last_cycle = int(second)
        if regular:
            self._in_period = 0

    def _set_bounds(self) -> None:
        """The rows' thresholds that follow from the reference, once per reference (a row
        triggers above ``max(v_max − band, expected + rise)``, below likewise; NaN expected:
        the band alone), and the plants' jump limits."""
        s = self.settings
        exp = self._expected
        finite = np.isfinite(exp)
        band_hi, band_lo = self.v_max_pu - s.band_pu, self.v_min_pu + s.band_pu
        # both rules of a side in one threshold per bus: ``vm > max(a, b)`` is
        # ``vm > a and vm > b`` (NaN fails both), two comparisons a row instead of four;
        # a bus without an expectation has the band alone
        with np.errstate(invalid="ignore"):
            self._hi = np.where(finite, np.maximum(band_hi, exp + s.rise_pu), band_hi)
            self._lo = np.where(finite, np.minimum(band_lo, exp - s.rise_pu), band_lo)
        self._jump_kw = s.output_jump * self.rating_kw
        self._bounds_key = (self.v_max_pu, self.v_min_pu, s.band_pu)

    def record_triggered(self, reason: TriggerReason, second: int | None = None) -> None:
        """Count a triggered cycle that ran at ``second`` (the cap and the interval count it)."""
        self._in_period += 1
        if second is not None:
            self._last_triggered = int(second)
        self.counters.triggered += 1
        self.counters.by_reason[reason] = self.counters.by_reason.get(reason, 0) + 1

    def first(
        self, seconds: ArrayLike, vm_pu: ArrayLike, plant_p_kw: ArrayLike
    ) -> tuple[int, TriggerReason] | None:
        """The first row of a block after which an extra cycle is due, and why.

        Parameters
        ----------
        seconds : (T,)
            The rows' seconds; the triggered cycle would run at ``seconds[k] + 1``.
        vm_pu : (T, n_meas + 1)
            Measured voltages, the slack first (as the loop ingests them).
        plant_p_kw : (T, n_pv)
            The plants' measured active power [kW].

        Returns
        -------
        (k, reason) or None
            ``k`` indexes the rows. Rows whose cycle would fall too early after the last
            cycle, or beyond the cap, are counted as suppressed (once per row) and skipped.
        """
        s = self.settings
        if not s.enabled or self._last_cycle is None:
            return None
        sec = np.atleast_1d(np.asarray(seconds, dtype=np.int64))
        vm = np.asarray(vm_pu, dtype=float).reshape(sec.size, -1)[:, 1:]
        p = np.asarray(plant_p_kw, dtype=float).reshape(sec.size, -1)
        if self._bounds_key != (self.v_max_pu, self.v_min_pu, s.band_pu):
            self._set_bounds()  # the limits were changed since the last reference
        with np.errstate(invalid="ignore"):
            over = vm > self._hi
            under = vm < self._lo
            hit = over.any(axis=1) | under.any(axis=1)
            if s.output_jump > 0 and self.rating_kw.size:
                hit |= (np.abs(p - self._p_ref) > self._jump_kw).any(axis=1)
        if not hit.any():
            return None
        for k in np.flatnonzero(hit):
            at = int(sec[k]) + 1
            if at <= self._last_cycle or (
                self._last_triggered is not None and at - self._last_triggered < s.min_interval_s
            ):
                self._suppress(at, "interval")
                continue
            if self._in_period >= s.max_per_period:
                self._suppress(at, "cap")
                continue
            reason: TriggerReason = "output_jump"
            if over[k].any():
                reason = "overvoltage"
            elif under[k].any():
                reason = "undervoltage"
            return int(k), reason
        return None

    def _suppress(self, at: int, why: Literal["interval", "cap"]) -> None:
        if at in self._suppressed_at:
            return
        self._suppressed_at.add(at)
        if len(self._suppressed_at) > 4 * self.period_s:
            horizon = at - 2 * self.period_s
            self._suppressed_at = {a for a in self._suppressed_at if a >= horizon}
        if why == "interval":
            self.counters.suppressed_interval += 1
        else:
            self.counters.suppressed_cap += 1
        log.debug("trigger at %s s suppressed (%s)", at, why)
