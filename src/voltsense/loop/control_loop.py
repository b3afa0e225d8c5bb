"""The control loop: one piece of code for simulation and live operation.

Every second the measurement source hands the loop one row (:meth:`ControlLoop.ingest`);
every period (:meth:`ControlLoop.cycle`) the loop

1. feeds the recursive estimator the 1-s regressors that arrived since the last cycle
   (so RLS runs once per second of data; the window of ``window_s`` seconds keeps the
   recent rows and the estimator re-estimates the noise from its last ``window_s``
   a-priori residuals),
2. reads the coefficients and their intervals at the measured nodes w.r.t. the plants,
3. forecasts the plants' maximum power (persistence of ``ghi`` and ``temp_air``),
4. asks the disturbance margin for the limit tightening,
5. solves the controller, and
6. returns setpoints, or keeps the previous ones (a *fallback*) when the cycle fails, is
   late, or the data are stale.

What differs between simulation and live operation (the measurement source, the actuator and
the clock) stays outside this module.
"""

from __future__ import annotations

import gc
import logging
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from voltsense.actuation.simulated import reactive_capability
from voltsense.control import (
    ControlInputs,
    Controller,
    DisturbanceMargin,
    PlantSpec,
    Setpoints,
)
from voltsense.control.types import USABLE_STATUSES
from voltsense.errors import ConfigError, VoltsenseError
from voltsense.estimation import FeatureLayout
from voltsense.estimation.decoupling import Decoupling, decoupling_for
from voltsense.estimation.defaults import DEFAULTS
from voltsense.estimation.identifiability import (
    CollinearPair,
    collinear_injections,
    combination_estimates,
    sign_bounded,
)
from voltsense.estimation.online import OnlineEstimator, estimator_from_state
from voltsense.estimation.pipeline import measurement_regressors
from voltsense.estimation.prewhiten import Prewhitener
from voltsense.estimation.rls import RecursiveLeastSquares, load_kernel
from voltsense.loop.trigger import EventTrigger, TriggerReason, TriggerSettings
from voltsense.loop.window import MeasurementWindow, WindowView

log = logging.getLogger(__name__)

FloatArray = NDArray[np.float64]
MppForecaster = Callable[[FloatArray, FloatArray, int], FloatArray]
"""``(ghi, temp_air, second) -> p_mpp_kw (n_pv,)``: the plants' maximum power forecast for the
next period, from the measured ``ghi`` [W/m²] and ``temp_air`` [°C] of the last period (oldest
first, NaN where missing) at cycle time ``second``."""

FallbackReason = Literal["", "solver_failed", "invalid_input", "deadline", "stale", "error"]


@dataclass(frozen=True)
class LoopSettings:
    """Timing and limits of the loop.

    Parameters
    ----------
    period_s : int
        Control period [s] (30 in the paper).
    window_s : int
        Measurement window [s] (300 in the paper): rows kept, and the noise window of RLS.
    deadline_s : float
        Computation budget of a cycle [s]; a later result is discarded (fallback).
    v_min_pu, v_max_pu : float
        Voltage limits [pu].
    confidence : float
        Confidence of the coefficient intervals.
    stale_after_s : float
        Data older than this at cycle time make the cycle a fallback ("stale") [s].
    deadband_rel, deadband_kw : float
        Noise deadband of the regressors (:func:`voltsense.estimation.build_regressors`).
    bridge_control_samples : bool
        Leave each cycle's control sample (the last row before the cycle, whose voltage
        the decision used) out of the difference chain (docs/estimation.md).
    margin_every : int
        Recompute the disturbance margin every this many cycles (it is learned from an hour
        of history, so a refresh every few minutes loses nothing and saves most of its cost).
    trigger : TriggerSettings
        When an extra cycle is due between the regular ones (:mod:`voltsense.loop.trigger`).
    probe_share : float
        Share of the cycles in which each plant is probed (0: never): its P setpoint is
        lowered by ``probe_depth`` of its forecast MPP for one period (only lowered, so a
        probe cannot raise a voltage), so that a plant the controller holds still keeps
        exciting the estimator.
    probe_depth : float
        Depth of a probe, as a share of the plant's forecast MPP [1].
    probe_q_depth : float
        Reactive probes (0: none): in ``probe_share`` of the cycles, drawn per four-quadrant
        plant apart from the P probes, its reactive setpoint is moved towards absorption by
        this share of its reactive capability at its P setpoint for one period (absorbing:
        a probe cannot raise a voltage), so that a plant whose Q the controller holds still
        keeps its Kq identified (docs/control.md, "Reactive probes") [1].
    probe_seed : int or None
        Seed of the probes' random draws (None: fresh entropy).
    sensor_margin_pu : float
        Both limits tightened by this much more [pu]: an allowance for the voltage
        transducers' ratio error, which no measurement-based method can see (the loop
        holds the *measured* voltage at the limit; docs/control.md).
    """

    period_s: int = 30
    window_s: int = 300
    deadline_s: float = 30.0
    v_min_pu: float = 0.96
    v_max_pu: float = 1.04
    confidence: float = 0.99
    stale_after_s: float = 10.0
    margin_every: int = 10
    deadband_rel: float = DEFAULTS.deadband_rel
    deadband_kw: float = DEFAULTS.deadband_kw
    bridge_control_samples: bool = DEFAULTS.bridge_control_samples
    trigger: TriggerSettings = field(default_factory=TriggerSettings)
    sensor_margin_pu: float = 0.0
    probe_share: float = DEFAULTS.probe_share
    probe_depth: float = DEFAULTS.probe_depth
    probe_q_depth: float = DEFAULTS.probe_q_depth
    probe_seed: int | None = None

    def __post_init__(self) -> None:
        problems = []
        if not (math.isfinite(self.probe_q_depth) and 0 <= self.probe_q_depth <= 1):
            problems.append(f"probe_q_depth={self.probe_q_depth!r} must lie in [0, 1]")
        if not (math.isfinite(self.probe_share) and 0 <= self.probe_share <= 0.5):
            problems.append(f"probe_share={self.probe_share!r} must lie in [0, 0.5]")
        if not (math.isfinite(self.probe_depth) and 0 < self.probe_depth <= 0.5):
            problems.append(f"probe_depth={self.probe_depth!r} must lie in (0, 0.5]")
        if not (math.isfinite(self.sensor_margin_pu) and 0 <= self.sensor_margin_pu < 0.1):
            problems.append(f"sensor_margin_pu={self.sensor_margin_pu!r} must lie in [0, 0.1) [pu]")
        if not (isinstance(self.period_s, int) and self.period_s >= 1):
            problems.append(f"period_s={self.period_s!r} must be an integer >= 1 [s]")
        if not (isinstance(self.window_s, int) and self.window_s >= self.period_s):
            problems.append(f"window_s={self.window_s!r} must be an integer >= period_s [s]")
        if not (self.deadline_s > 0):
            problems.append(f"deadline_s={self.deadline_s!r} must be > 0 [s]")
        if not (0 < self.v_min_pu < self.v_max_pu):
            problems.append(
                f"limits must satisfy 0 < v_min_pu < v_max_pu, got {self.v_min_pu}, {self.v_max_pu}"
            )
        if not (0 < self.confidence < 1):
            problems.append(f"confidence={self.confidence!r} must lie in (0, 1)")
        if problems:
            raise ConfigError(problems, source="loop settings")


@dataclass(frozen=True)
class CycleRecord:
    """What one cycle did (one row of the cycle log).

    Attributes
    ----------
    second : int
        Cycle time [s on the loop's clock].
    p_kw, q_kvar : (n_pv,)
        Setpoints in force after the cycle [kW], [kvar] (the previous ones on fallback).
    status : str
        The controller's status, or ``"fallback"``.
    fallback : bool
        True when the previous setpoints were kept.
    reason : str
        Why the cycle fell back (empty otherwise).
    cycle_ms : float
        Wall time of the cycle [ms] (estimation, forecast, margin, solve).
    solve_ms : float
        Solver time alone [ms].
    kp_pu_per_kw, kq_pu_per_kvar : (n_out, n_p), (n_out, n_q)
        Coefficient estimates after this cycle's update (all outputs, all injections).
    dkp_pu_per_kw, dkq_pu_per_kvar : same shapes
        Their half-widths at the loop's confidence.
    p_mpp_kw : (n_pv,)
        MPP forecast used [kW].
    margin_upper_pu, margin_lower_pu : (n_meas,)
        Disturbance margins used [pu].
    slack_pu : (n_meas,)
        The controller's voltage slack (> 0: a violation it could not prevent) [pu].
    rls_updates : int
        1-s regressor rows fed to the estimator in this cycle.
    combination_coef, combination_half_width : (n_pairs, n_out)
        ``Kp + t·Kq`` of the buses whose Kp and Kq are not identifiable separately
        (:attr:`ControlLoop.collinear`), and its half-width.
    triggered : str
        Why this cycle ran between the regular ones (:data:`TriggerReason`); empty for a
        regular cycle.
    """

    second: int
    p_kw: FloatArray
    q_kvar: FloatArray
    status: str
    fallback: bool
    reason: str
    cycle_ms: float
    solve_ms: float
    kp_pu_per_kw: FloatArray
    kq_pu_per_kvar: FloatArray
    dkp_pu_per_kw: FloatArray
    dkq_pu_per_kvar: FloatArray
    p_mpp_kw: FloatArray
    margin_upper_pu: FloatArray
    margin_lower_pu: FloatArray
    slack_pu: FloatArray
    rls_updates: int
    combination_coef: FloatArray = field(default_factory=lambda: np.zeros((0, 0)))
    combination_half_width: FloatArray = field(default_factory=lambda: np.zeros((0, 0)))
    triggered: str = ""


@dataclass
class LoopCounters:
    """Running totals of the loop (reported by ``simulate`` and ``run``)."""

    cycles: int = 0
    fallbacks: int = 0
    fallback_reasons: dict[str, int] = field(default_factory=dict)
    rls_updates: int = 0
    rows_ingested: int = 0
    triggered_cycles: int = 0
    probes: int = 0
    q_probes: int = 0
    #: regression pairs left out for an upstream voltage step (a tap; docs/estimation.md)
    slack_step_pairs_dropped: int = 0
    #: readouts of a collinear pair left unbounded: its combination's interval lay below 0
    sign_bound_conflicts: int = 0


@dataclass(frozen=True)
class _Period:
    """The last period's rows and the latest finite value of each column, read once per
    cycle (the readout, the controller's inputs and the trigger's reference share them)."""

    rows: WindowView
    vm_pu: FloatArray
    p_kw: FloatArray
    q_kvar: FloatArray


class ControlLoop:
    """Estimator + forecaster + margin + controller + deadline and fallback.

    Parameters
    ----------
    plants : sequence of PlantSpec
        Controllable plants; each plant's bus must be an injection bus.
    pmu_buses : sequence of str
        Buses whose voltage magnitude is measured, the slack first.
    injection_buses : sequence of str
        Buses whose P and Q are measured.
    controller : Controller
        From :func:`voltsense.control.make_controller`.
    estimator : OnlineEstimator
        Seeded estimator whose features follow ``layout`` (RLS or bias-compensated LS,
        :mod:`voltsense.estimation.online`).
    layout : FeatureLayout
        Outputs = ``pmu_buses[1:]``, p features = ``injection_buses``, q features =
        ``q_buses``, and the slack regressor if the estimator has one.
    mpp_forecaster : callable
        ``(ghi, temp_air, second) -> p_mpp_kw`` (see :data:`MppForecaster`).
    settings : LoopSettings
    margin : DisturbanceMargin, optional
        Without one, the margins are zero (the paper's formulation).
    prewhitener : Prewhitener, optional
        The MA(1) filter of the seed (:func:`voltsense.estimation.pipeline.seed_estimator`);
        None: rows go to the estimator unfiltered.
    decoupling : Decoupling, optional
        Which features the estimator sees divided by their bus voltage; None: the
        decoupling of ``layout`` that the seed used by default (every p/q feature of an
        output bus). Pass ``decoupling_for(layout, enabled=False)`` for none.
    clock : callable
        Monotonic clock [s] used to time cycles (``time.perf_counter``).
    """

    def __init__(
        self,
        *,
        plants: Sequence[PlantSpec],
        pmu_buses: Sequence[str],
        injection_buses: Sequence[str],
        controller: Controller,
        estimator: OnlineEstimator,
        layout: FeatureLayout,
        mpp_forecaster: MppForecaster,
        settings: LoopSettings,
        margin: DisturbanceMargin | None = None,
        prewhitener: Prewhitener | None = None,
        decoupling: Decoupling | None = None,
        clock: Callable[[], float] = time.perf_counter,
    ) -> None:
        self.plants = tuple(plants)
        self.pmu_buses = tuple(pmu_buses)
        self.injection_buses = tuple(injection_buses)
        self.controller = controller
        self.estimator = estimator
        if isinstance(estimator, RecursiveLeastSquares):
            load_kernel()  # now, not in the first cycle (its deadline)
            _collect_once()
        self.layout = layout
        self.mpp_forecaster = mpp_forecaster
        self.settings = settings
        self.margin = margin
        self.prewhitener = prewhitener
        self.decoupling = decoupling if decoupling is not None else decoupling_for(layout)
        self.clock = clock
        problems = []
        out = self.pmu_buses[1:]
        if tuple(layout.output_buses) != out:
            problems.append(
                f"layout outputs {layout.output_buses} must be the PMU buses "
                f"without the slack {out}"
            )
        if tuple(layout.p_buses) != self.injection_buses:
            problems.append(
                f"layout p features {layout.p_buses} must be the injection buses "
                f"{self.injection_buses}"
            )
        self._plant_inj = []
        for plant in self.plants:
            if plant.bus not in self.injection_buses:
                problems.append(
                    f"plant {plant.name!r} at {plant.bus}: its bus must be an "
                    f"injection (power-measured) bus; have {self.injection_buses}"
                )
            else:
                self._plant_inj.append(self.injection_buses.index(plant.bus))
        if (estimator.n_features, estimator.n_outputs) != (layout.n_features, layout.n_outputs):
            problems.append("estimator and layout disagree on the numbers of features/outputs")
        if problems:
            raise ConfigError(problems, source="control loop")
        # Column of each plant's bus in the injection table (its measured P and Q).
        self._plant_col = np.array(self._plant_inj, dtype=np.int64)
        self._plant_q_col = np.array(
            [layout.q_buses.index(p.bus) if p.bus in layout.q_buses else -1 for p in self.plants],
            dtype=np.int64,
        )
        # Plants whose bus's measurement is not their own output (docs/control.md).
        self._shared = np.array([p.shared_bus for p in self.plants], dtype=bool)
        self._zeta = np.array([p.zeta if p.q_control else 0.0 for p in self.plants])
        self._s_kva = np.array([p.s_kva for p in self.plants], dtype=float)
        self._pf_min = np.array([p.pf_min for p in self.plants], dtype=float)
        self._q_capable = np.array([p.q_control for p in self.plants], dtype=bool)
        # Columns of the injection table: the q features (the plants' are _plant_col).
        self._q_feature_col = np.array(
            [self.injection_buses.index(b) for b in layout.q_buses], dtype=np.int64
        )
        self.window = MeasurementWindow(
            settings.window_s, len(self.pmu_buses), len(self.injection_buses)
        )
        self._processed = 0  # rows consumed as pair endpoints (the newest is held back)
        self._last_pair_end: int | None = None  # second the last pair fed to RLS ended at
        self._control_seconds: list[int] = []  # recent cycles' control samples
        self._event_seconds: list[int] = []  # triggered cycles' control samples (left out)
        self.counters = LoopCounters()
        self._probe_rng = np.random.default_rng(settings.probe_seed)
        # the reactive probes draw from their own stream: the P probes stay those of a loop
        # without them
        self._q_probe_rng = np.random.default_rng(
            None if settings.probe_seed is None else [settings.probe_seed, 1]
        )
        n_pv = len(self.plants)
        self.setpoint_p_kw = np.array([p.s_kva for p in self.plants], dtype=float)
        self.setpoint_q_kvar = np.zeros(n_pv)
        self._last_valid_second: int | None = None
        self._margin_cache: tuple[FloatArray, FloatArray] | None = None
        self._decoupled: tuple[Decoupling, NDArray[np.intp], NDArray[np.intp]] | None = None
        #: Buses whose Kp and Kq the seed could not tell apart (constant power factor).
        self.collinear: tuple[CollinearPair, ...] = collinear_injections(
            estimator.estimate_covariance, layout
        )
        self._sign_bound_cache: (
            tuple[tuple[CollinearPair, ...], list[int], tuple[CollinearPair, ...]] | None
        ) = None
        self._combos: tuple[FloatArray, FloatArray] = (
            np.zeros((0, layout.n_outputs)),
            np.zeros((0, layout.n_outputs)),
        )
        #: Watches the rows between cycles (:meth:`check_trigger`).
        self.trigger = EventTrigger(
            settings.trigger,
            v_min_pu=settings.v_min_pu,
            v_max_pu=settings.v_max_pu,
            n_meas=len(self.pmu_buses) - 1,
            rating_kw=[p.s_kva for p in self.plants],
            period_s=settings.period_s,
        )

    def check_trigger(
        self, second: ArrayLike, vm_pu: ArrayLike, p_kw: ArrayLike
    ) -> tuple[int, TriggerReason] | None:
        """Whether an extra cycle is due after one of these rows (not yet ingested).

        ``second``, ``vm_pu`` (at ``pmu_buses``) and ``p_kw`` (at ``injection_buses``) are
        rows as :meth:`ingest` takes them. Returns ``(k, reason)``: ingest the rows up to
        ``k`` and run ``cycle(second[k] + 1, triggered=reason)``; None if none is due
        (:mod:`voltsense.loop.trigger`).
        """
        sec = np.atleast_1d(np.asarray(second, dtype=np.int64))
        p = np.asarray(p_kw, dtype=float).reshape(sec.size, -1)
        return self.trigger.first(sec, vm_pu, p[:, self._plant_col])

    # -- data in ----------------------------------------------------------------------------

    def ingest(
        self,
        second: ArrayLike,
        vm_pu: ArrayLike,
        p_kw: ArrayLike,
        q_kvar: ArrayLike,
        ghi: ArrayLike,
        temp_air: ArrayLike,
    ) -> int:
        """Take one 1-s measurement row, or a block of rows (time first).

        ``vm_pu`` is at ``pmu_buses``, ``p_kw``/``q_kvar`` at ``injection_buses``; NaN marks
        a missing value (a dropout), which the estimator skips and never interpolates.
        Returns the number of rows accepted (duplicates and late rows are counted, not kept).
        """
        sec = np.atleast_1d(np.asarray(second, dtype=np.int64))
        vm = np.asarray(vm_pu, dtype=float).reshape(sec.size, -1)
        p = np.asarray(p_kw, dtype=float).reshape(sec.size, -1)
        q = np.asarray(q_kvar, dtype=float).reshape(sec.size, -1)
        accepted = self.window.append(sec, vm, p, q, ghi, temp_air)
        if accepted:
            self.counters.rows_ingested += accepted
            tail = slice(sec.size - accepted, None)
            complete = np.isfinite(vm[tail]).all(axis=1) & np.isfinite(p[tail]).all(axis=1)
            if complete.any():
                self._last_valid_second = int(sec[tail][complete][-1])
            if self.margin is not None:
                self.margin.update(
                    vm[tail][:, 1:],
                    p[tail][:, self._plant_col],
                    q[tail][:, self._plant_col],
                )
        return accepted

    # -- the cycle --------------------------------------------------------------------------

    def _update_estimator(self) -> int:
        # Difference across the boundary: start at the last row already consumed. The newest
        # row is held back: it is this cycle's control sample, bridged once the cycle used it.
        rows = self.window.since(max(self._processed - 1, 0))
        take = rows.second.size - 1
        if take < 2:
            return 0
        self._processed = self.window.rows_written - 1
        sec = rows.second[:take]
        bridge = None
        if self.settings.bridge_control_samples and self._control_seconds:
            bridge = _among(sec, self._control_seconds)
            bridge[0] = False  # the chain's first row is an endpoint already consumed
        vm = rows.vm_pu[:take]
        if self._event_seconds:
            # The row a trigger fired on holds what the last cycle's model did not expect
            # (a slack step, a cloud edge): no pair is learnt across it (docs/control.md).
            event = _among(sec, self._event_seconds)
            event[0] = False
            if event.any():
                vm = vm.copy()
                vm[event] = np.nan  # a gap: both pairs through the row are dropped
                if bridge is not None:
                    bridge = bridge & ~event
        reg, _, _ = measurement_regressors(
            vm[:, 1:],
            rows.p_kw[:take],
            rows.q_kvar[:take][:, self._q_feature_col],
            output_buses=self.layout.output_buses,
            injection_buses=self.layout.p_buses,
            q_buses=self.layout.q_buses,
            slack_bus=self.layout.slack_bus,
            vm_slack_pu=vm[:, 0] if self.layout.slack_bus is not None else None,
            timestamps=sec.astype(float),
            max_step_s=1.5,
            control_sample=bridge,
            decouple=self.decoupling.active,
            bridge_control_samples=True,
            deadband_rel=self.settings.deadband_rel,
            deadband_kw=self.settings.deadband_kw,
        )
        self.counters.slack_step_pairs_dropped += reg.n_dropped_slack_step
        if reg.n_samples:
            h, g = reg.H, reg.Gamma
            contiguous = reg.contiguous.copy()
            contiguous[0] = (
                self._last_pair_end is not None
                and int(sec[reg.start_index[0]]) == self._last_pair_end
            )
            if self.prewhitener is not None:
                h, g = self.prewhitener.apply(h, g, contiguous)
            self._last_pair_end = int(sec[reg.index[-1]])
            self.estimator.update(h, g, contiguous=contiguous)
        # keep only control samples that can still be inside a future chain
        horizon = int(sec[-1])
        self._control_seconds = [c for c in self._control_seconds if c >= horizon]
        self._event_seconds = [c for c in self._event_seconds if c >= horizon]
        return int(reg.n_samples)

    def _period(self) -> _Period:
        """The last period's rows and their latest finite values."""
        rows = self.window.since(self.window.rows_written - self.settings.period_s)
        return _Period(
            rows, self._latest(rows.vm_pu), self._latest(rows.p_kw), self._latest(rows.q_kvar)
        )

    def _decoupled_columns(self) -> tuple[NDArray[np.intp], NDArray[np.intp]]:
        """The decoupled features and the output whose voltage divides each (kept per
        :attr:`decoupling`, which may be replaced)."""
        cached = self._decoupled
        if cached is None or cached[0] is not self.decoupling:
            fo = np.asarray(self.decoupling.feature_output, dtype=np.intp)
            cols = np.flatnonzero(fo >= 0)
            cached = self._decoupled = (self.decoupling, cols, fo[cols])
        return cached[1], cached[2]

    @property
    def collinear_bounded(self) -> tuple[CollinearPair, ...]:
        """The collinear pairs whose separate Kp, Kq the readout bounds by their signs: all
        but a controllable plant's bus. The loop itself moves a plant (its setpoints, its
        probes), so the estimator learns that Kp during the day even where the seed could not
        tell it from the load beside it; the segment ``Kp ∈ [0, c⁺]`` would throw that away and
        leave the robust controller unable to count on the plant (docs/estimation.md, "The
        separate coefficients, bounded by their signs")."""
        return self._sign_bound_pairs()[1]

    def _sign_bound_pairs(self) -> tuple[list[int], tuple[CollinearPair, ...]]:
        """Rows of :attr:`collinear` to bound and those pairs, kept until ``collinear`` is
        replaced (the live runner sets it from its seed)."""
        cached = self._sign_bound_cache
        if cached is None or cached[0] is not self.collinear:
            plant_buses = {p.bus for p in self.plants}
            rows = [k for k, pair in enumerate(self.collinear) if pair.wrt_bus not in plant_buses]
            pairs = tuple(self.collinear[k] for k in rows)
            cached = self._sign_bound_cache = (self.collinear, rows, pairs)
        return cached[1], cached[2]

    def _readout(self, period: _Period) -> tuple[Any, Any]:
        """Coefficients and half-widths in the power basis at the latest operating point."""
        est = self.estimator
        conf = self.settings.confidence
        if not self.decoupling.active:
            coef, cov = est.coef, est.estimate_covariance
            hw = est.half_width(conf)
        else:
            vm = period.vm_pu[1:]
            p = period.p_kw
            q = period.q_kvar[self._q_feature_col]
            level = np.concatenate([p, q, np.zeros(1 if self.layout.slack_bus else 0)])
            cols, outs = self._decoupled_columns()
            level[cols] = level[cols] / vm[outs]
            coef, hw, cov = self.decoupling.to_power(
                est.coef,
                est.estimate_covariance,
                est.noise_variance,
                level_iota=level,
                vm_level_pu=vm,
                confidence=conf,
                model_error=float(getattr(est, "model_error", 0.0)),
            )
        if self.collinear:
            self._combos = combination_estimates(
                coef,
                cov,
                est.noise_variance,
                self.collinear,
                confidence=conf,
                model_error=float(getattr(est, "model_error", 0.0)),
            )
            # what the data and the signs allow for the separate Kp, Kq of those buses
            keep, pairs = self._sign_bound_pairs()
            coef, hw, conflicts = sign_bounded(
                coef, hw, self._combos[0][keep], self._combos[1][keep], pairs
            )
            if conflicts:
                self.counters.sign_bound_conflicts += conflicts
                log.debug(
                    "readout: %d combination interval(s) below zero, left unbounded", conflicts
                )
        return self.layout.split(coef), self.layout.split(hw)

    def cycle(
        self,
        second: int,
        *,
        true_coefficients: tuple[ArrayLike, ArrayLike] | None = None,
        triggered: TriggerReason = "",
    ) -> CycleRecord:
        """Run one control cycle at ``second`` and return what it did.

        Parameters
        ----------
        second : int
            Cycle time on the loop's clock [s].
        true_coefficients : (kp, kq), optional
            For the ``oracle`` baseline only: the true coefficients of the measured nodes
            w.r.t. the plants, shaped ``(n_meas, n_pv)``; used instead of the estimates, with
            zero half-widths.
        triggered : str
            Why this cycle runs between the regular ones (from :meth:`check_trigger`);
            empty for a regular cycle. A triggered cycle is the same cycle (estimator,
            forecast refresh, deadline); it is counted and logged.
        """
        start = self.clock()
        n_updates = 0
        setpoints: Setpoints | None = None
        reason: FallbackReason = ""
        blocks = hw = None
        p_mpp = np.full(len(self.plants), np.nan)
        m_up = m_lo = np.zeros(len(self.pmu_buses) - 1)
        period: _Period | None = None
        try:
            n_updates = self._update_estimator()
            period = self._period()
            blocks, hw = self._readout(period)
            stale = (
                self._last_valid_second is None
                or second - self._last_valid_second > self.settings.stale_after_s
            )
            if stale:
                reason = "stale"
            else:
                newest = int(period.rows.second[-1])  # the sample this cycle decides on
                self._control_seconds.append(newest)
                if triggered:
                    self._event_seconds.append(newest)
                inputs, p_mpp, m_up, m_lo = self._inputs(
                    second, period, blocks, hw, true_coefficients
                )
                setpoints = (
                    _nothing_to_control(inputs)
                    if np.all(inputs.p_mpp_kw <= 0.0)
                    else self.controller.solve(inputs)
                )
                if setpoints.status not in USABLE_STATUSES:
                    reason = (
                        "invalid_input" if setpoints.status == "invalid_input" else "solver_failed"
                    )
        except VoltsenseError as exc:
            log.error("cycle at %s s failed: %s", second, exc)
            reason = "error"
        except (ValueError, np.linalg.LinAlgError, FloatingPointError) as exc:
            log.exception("cycle at %s s failed unexpectedly: %s", second, exc)
            reason = "error"
        elapsed_s = self.clock() - start
        if not reason and elapsed_s > self.settings.deadline_s:
            reason = "deadline"
        if triggered:
            self.trigger.record_triggered(triggered, int(second))
            self.counters.triggered_cycles += 1
            log.info("cycle at %s s triggered (%s)", second, triggered)
        self.counters.cycles += 1
        self.counters.rls_updates += n_updates
        if reason or setpoints is None:
            reason = reason or "error"
            self.counters.fallbacks += 1
            self.counters.fallback_reasons[reason] = (
                self.counters.fallback_reasons.get(reason, 0) + 1
            )
            log.warning("cycle at %s s: fallback (%s), previous setpoints kept", second, reason)
        else:
            self.setpoint_p_kw = self._probed(np.asarray(setpoints.p_kw, dtype=float), p_mpp)
            q_set = self._within_capability(
                np.asarray(setpoints.q_kvar, dtype=float), self.setpoint_p_kw, p_mpp
            )
            self.setpoint_q_kvar = self._probed_q(q_set, self.setpoint_p_kw, p_mpp)
        self._reset_trigger(
            second, setpoints if not reason else None, period, regular=not triggered
        )
        n_out = self.layout.n_outputs
        if blocks is not None and hw is not None:
            kp, kq = blocks.kp_pu_per_kw, blocks.kq_pu_per_kvar
            dkp, dkq = hw.kp_pu_per_kw, hw.kq_pu_per_kvar
        else:  # the cycle failed before the readout
            kp = dkp = np.full((n_out, len(self.layout.p_buses)), np.nan)
            kq = dkq = np.full((n_out, len(self.layout.q_buses)), np.nan)
        return CycleRecord(
            second=int(second),
            p_kw=self.setpoint_p_kw.copy(),
            q_kvar=self.setpoint_q_kvar.copy(),
            status="fallback" if reason else str(setpoints.status if setpoints else "fallback"),
            fallback=bool(reason),
            reason=reason,
            cycle_ms=elapsed_s * 1000.0,
            solve_ms=float(setpoints.solve_ms) if setpoints is not None else math.nan,
            kp_pu_per_kw=kp,
            kq_pu_per_kvar=kq,
            dkp_pu_per_kw=dkp,
            dkq_pu_per_kvar=dkq,
            p_mpp_kw=p_mpp,
            margin_upper_pu=np.asarray(m_up, dtype=float),
            margin_lower_pu=np.asarray(m_lo, dtype=float),
            slack_pu=(
                np.asarray(setpoints.slack_pu, dtype=float)
                if setpoints is not None
                else np.zeros(n_out)
            ),
            rls_updates=n_updates,
            combination_coef=self._combos[0].copy(),
            combination_half_width=self._combos[1].copy(),
            triggered=str(triggered),
        )

    def _probed(self, p_kw: FloatArray, p_mpp_kw: FloatArray) -> FloatArray:
        """``p_kw`` with the plants drawn for a probe lowered by ``probe_depth`` of their
        forecast MPP (never below 0; a plant without a forecast is not probed)."""
        out = p_kw.copy()
        share = self.settings.probe_share
        if share <= 0:
            return out
        drawn = self._probe_rng.random(out.size) < share
        mpp = np.nan_to_num(np.asarray(p_mpp_kw, dtype=float), nan=0.0)
        drawn &= mpp > 0
        if drawn.any():
            cap = np.minimum(out, mpp) - self.settings.probe_depth * mpp
            out[drawn] = np.maximum(cap[drawn], 0.0)
            self.counters.probes += int(drawn.sum())
        return out

    @staticmethod
    def _capped(p_kw: FloatArray, p_mpp_kw: FloatArray) -> FloatArray:
        """What the plants deliver at P setpoints ``p_kw``: ``min(p, MPP)``, ``p`` where the
        forecast is missing (NaN) [kW]."""
        return np.fmin(p_kw, np.maximum(np.asarray(p_mpp_kw, dtype=float), 0.0))

    def _q_capability(self, p_kw: FloatArray, p_mpp_kw: FloatArray) -> FloatArray:
        """Each plant's reactive capability at :meth:`_capped` P [kvar]: its power factor
        and rating (0 for a P-only plant)."""
        return reactive_capability(
            self._capped(p_kw, p_mpp_kw),
            s_kva=self._s_kva,
            pf_min=self._pf_min,
            q_capable=self._q_capable,
        )

    def _within_capability(
        self, q_kvar: FloatArray, p_kw: FloatArray, p_mpp_kw: FloatArray
    ) -> FloatArray:
        """``q_kvar`` clipped to what the plants can deliver at their P setpoints: a P probe
        lowers a P the controller's Q was feasible for, and the converter would clip that Q
        (the setpoint in force is then what the plant does)."""
        cap = self._q_capability(p_kw, p_mpp_kw)
        return np.where(self._zeta > 0, np.clip(q_kvar, -cap, cap), q_kvar)

    def _probed_q(self, q_kvar: FloatArray, p_kw: FloatArray, p_mpp_kw: FloatArray) -> FloatArray:
        """``q_kvar`` with the four-quadrant plants drawn for a reactive probe moved towards
        absorption by ``probe_q_depth`` of their reactive capability at ``min(p, MPP)``
        (power factor and rating), never beyond it; drawn apart from the P probes."""
        out = q_kvar.copy()
        depth = self.settings.probe_q_depth
        share = self.settings.probe_share
        if depth <= 0 or share <= 0:
            return out
        drawn = self._q_probe_rng.random(out.size) < share
        mpp = np.nan_to_num(np.asarray(p_mpp_kw, dtype=float), nan=0.0)
        drawn &= (mpp > 0) & (self._zeta > 0)
        if drawn.any():
            cap = self._q_capability(p_kw, mpp)
            moved = np.maximum(out - depth * cap, -cap)
            out[drawn] = np.minimum(out[drawn], moved[drawn])
            self.counters.q_probes += int(drawn.sum())
        return out

    def _reset_trigger(
        self,
        second: int,
        setpoints: Setpoints | None,
        period: _Period | None,
        *,
        regular: bool,
    ) -> None:
        """What this cycle expects becomes the trigger's reference: the predicted voltages
        (the measured ones where there is no prediction, and on fallback).

        ``period``: the rows the cycle read (None if it failed before reading them).
        """
        if self.window.rows_written == 0:
            return
        if period is None:
            period = self._period()
        measured = period.vm_pu[1:]
        expected = measured
        if setpoints is not None:
            predicted = np.asarray(setpoints.predicted_vm_pu, dtype=float)
            if predicted.shape == measured.shape:
                expected = np.where(np.isfinite(predicted), predicted, measured)
        # After a curtailment step the plant goes down to its new setpoint: that is expected.
        # On a shared bus the measured P is not the plant's: no jump rule for that plant.
        plant_p = np.fmin(period.p_kw[self._plant_col], self.setpoint_p_kw)
        if self._shared.any():
            plant_p = np.where(self._shared, np.nan, plant_p)
        self.trigger.reset_reference(
            second, expected_vm_pu=expected, plant_p_kw=plant_p, regular=regular
        )

    def _plant_output(
        self, p_bus_kw: FloatArray, q_bus_kvar: FloatArray, p_mpp_kw: FloatArray
    ) -> tuple[FloatArray, FloatArray]:
        """The plants' output the decision starts from (``Δp = p − p_meas``).

        Where a plant is alone on its bus, the bus's measured P and Q. Where other
        injections share the bus (``PlantSpec.shared_bus``), the bus's measurement is their
        sum, and taking it as the plant's would count the load or the other generator as
        curtailment already made (or still to make): the plant's output is then its
        setpoint in force capped by the MPP forecast, and the reactive setpoint in force
        within the converter's capability at that P (``q = 0`` for a P-only plant).
        """
        p_model = self._capped(self.setpoint_p_kw, p_mpp_kw)
        q_cap = self._q_capability(self.setpoint_p_kw, p_mpp_kw)
        q_model = np.clip(self.setpoint_q_kvar, -q_cap, q_cap)
        return (
            np.where(self._shared, p_model, p_bus_kw),
            np.where(self._shared, q_model, q_bus_kvar),
        )

    def _latest(self, values: FloatArray) -> FloatArray:
        """Latest finite value of each column of the window (NaN if none)."""
        if values.shape[0] == 0:
            return np.full(values.shape[1], np.nan)
        newest = values[-1]
        if np.isfinite(newest).all():  # the common case: the newest row is complete
            return newest.copy()
        rev = np.isfinite(values)[::-1]
        last = values.shape[0] - 1 - rev.argmax(axis=0)
        picked = values[last, np.arange(values.shape[1])]
        return np.where(rev.any(axis=0), picked, np.nan)

    def _inputs(
        self,
        second: int,
        period: _Period,
        blocks: Any,
        hw: Any,
        true_coefficients: tuple[ArrayLike, ArrayLike] | None,
    ) -> tuple[ControlInputs, FloatArray, FloatArray, FloatArray]:
        rows = period.rows
        vm = period.vm_pu[1:]
        p_inj = period.p_kw
        q_inj = period.q_kvar
        p_meas = p_inj[self._plant_col]
        q_meas = q_inj[self._plant_col]
        p_mpp = np.asarray(self.mpp_forecaster(rows.ghi, rows.temp_air, second), dtype=float)
        if self._shared.any():
            p_meas, q_meas = self._plant_output(p_meas, q_meas, p_mpp)
        if true_coefficients is not None:
            kp = np.asarray(true_coefficients[0], dtype=float)
            kq = np.asarray(true_coefficients[1], dtype=float)
            dkp = np.zeros_like(kp)
            dkq = np.zeros_like(kq)
        else:
            kp = blocks.kp_pu_per_kw[:, self._plant_col]
            dkp = hw.kp_pu_per_kw[:, self._plant_col]
            kq = np.zeros_like(kp)
            dkq = np.zeros_like(kp)
            for j, col in enumerate(self._plant_q_col):
                if col >= 0:
                    kq[:, j] = blocks.kq_pu_per_kvar[:, col]
                    dkq[:, j] = hw.kq_pu_per_kvar[:, col]
        if self.margin is not None:
            refresh = self.counters.cycles % max(self.settings.margin_every, 1) == 0
            if refresh or self._margin_cache is None:
                margin = self.margin.margin(kp, kq)
                self._margin_cache = (margin.upper_pu, margin.lower_pu)
            m_up, m_lo = self._margin_cache
        else:
            m_up = m_lo = np.zeros(vm.size)
        if self.settings.sensor_margin_pu:
            m_up = np.asarray(m_up, dtype=float) + self.settings.sensor_margin_pu
            m_lo = np.asarray(m_lo, dtype=float) + self.settings.sensor_margin_pu
        inputs = ControlInputs(
            vm_pu=vm,
            kp_pu_per_kw=kp,
            kq_pu_per_kvar=kq,
            dkp_pu_per_kw=dkp,
            dkq_pu_per_kvar=dkq,
            p_meas_kw=p_meas,
            q_meas_kvar=q_meas,
            p_mpp_kw=p_mpp,
            v_min_pu=self.settings.v_min_pu,
            v_max_pu=self.settings.v_max_pu,
            margin_upper_pu=m_up,
            margin_lower_pu=m_lo,
        )
        return inputs, p_mpp, np.asarray(m_up, dtype=float), np.asarray(m_lo, dtype=float)

    # -- checkpoint -------------------------------------------------------------------------

    def state(self) -> dict[str, Any]:
        """JSON-able state to resume after a restart (estimator, margin history, setpoints)."""
        return {
            "estimator": self.estimator.state(),
            "margin": self.margin.state() if self.margin is not None else None,
            "setpoint_p_kw": self.setpoint_p_kw.tolist(),
            "setpoint_q_kvar": self.setpoint_q_kvar.tolist(),
            "cycles": self.counters.cycles,
            "fallbacks": self.counters.fallbacks,
        }

    def restore(self, state: dict[str, Any]) -> None:
        """Resume from :meth:`state`: the estimator and the setpoints in force."""
        self.estimator = estimator_from_state(state["estimator"])
        if self.margin is not None and state.get("margin"):
            self.margin.restore(state["margin"])
            self._margin_cache = None
        self.setpoint_p_kw = np.asarray(state["setpoint_p_kw"], dtype=float)
        self.setpoint_q_kvar = np.asarray(state["setpoint_q_kvar"], dtype=float)
        self.counters.cycles = int(state.get("cycles", 0))
        self.counters.fallbacks = int(state.get("fallbacks", 0))


_collected = False


def _collect_once() -> None:
    """One full garbage collection per process, when the first loop is built: the one that
    loading numba's objects makes due came in a cycle otherwise (the first daytime one:
    ~90 ms, issue 13). Once is enough: later loops find those objects in the oldest
    generation, and a collection per loop would cost each later day ~80 ms."""
    global _collected
    if not _collected:
        _collected = True
        gc.collect()


def _among(seconds: NDArray[np.int64], wanted: Sequence[int]) -> NDArray[np.bool_]:
    """``np.isin(seconds, wanted)`` for the few seconds a cycle remembers (one comparison
    per wanted second: np.isin's sorting costs ~30 µs a call on arrays this small)."""
    found = np.zeros(seconds.shape, dtype=bool)
    for value in wanted:
        found |= seconds == value
    return found


def _nothing_to_control(inputs: ControlInputs) -> Setpoints:
    """No PV available (night): the only admissible setpoint is p = q = 0, no solve needed.

    The slack reports the violation no plant can remove, as the QP's slack would.
    """
    n_pv = inputs.p_mpp_kw.size
    v = inputs.vm_pu
    with np.errstate(invalid="ignore"):
        over = np.clip(v - (inputs.v_max_pu - inputs.margin_upper_pu), 0.0, None)
        under = np.clip((inputs.v_min_pu + inputs.margin_lower_pu) - v, 0.0, None)
    slack = np.maximum(over, under)
    if not np.isfinite(slack).all():  # np.nan_to_num costs ~10 µs even with nothing to do
        slack = np.nan_to_num(slack)
    return Setpoints(
        p_kw=np.zeros(n_pv),
        q_kvar=np.zeros(n_pv),
        status="optimal_with_slack" if np.any(slack > 0) else "optimal",
        slack_pu=slack,
        predicted_vm_pu=np.asarray(v, dtype=float).copy(),
        protection_pu=np.zeros_like(v),
        solve_ms=0.0,
        message="no PV available: p = q = 0",
    )
