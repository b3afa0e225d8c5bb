"""The live controller: PMU streams in, the shared control loop, setpoints out, all logged.

:class:`Runner` wires the live pieces around the *same* :class:`~voltsense.loop.ControlLoop`
that ``simulate`` uses (built by :func:`voltsense.loop.build_loop` from the site file's
:class:`~voltsense.live.setup.LiveSetup`: no grid model, no twin):

* one :class:`~voltsense.live.pdc_client.PdcClient` per ``[[pmu]]`` of the site (reconnect
  with backoff, stale detection); every data frame goes to an
  :class:`~voltsense.live.aligner.Aligner` that turns the reports of all PMUs into 1-s rows
  by their time stamps;
* each row becomes the loop's measurement: ``|V|`` [pu] at the PMU buses from the voltage
  phasors, ``P + jQ = 3 V conj(I)`` [kW, kvar] at the injection buses from the voltage and
  current phasors (the site file's channels, :func:`~voltsense.live.channels.site_layouts`),
  the weather from the ``GHI``/``TEMP_AIR`` analog channels (NaN when none arrives: the
  MPP forecast then takes the clear sky, :mod:`voltsense.forecast.site`);
* the loop cycles at every UTC multiple of ``control.period_s``, as soon as the row of the
  second before is complete (or, if data are missing, once its waiting time has passed);
  the setpoints go out at once through a :class:`~voltsense.actuation.base.RoutingActuator`
  (authenticated UDP, SunSpec Modbus); a fallback cycle re-sends the setpoints in force;
* everything goes to the :class:`~voltsense.live.log.RunLog`: measurements (committed
  every second), estimates, setpoints and their delivery status, cycles, events, and the
  loop's state as a checkpoint after every cycle. A restart on the same log resumes from
  that checkpoint (:meth:`~voltsense.loop.ControlLoop.restore`) and appends.

The estimator starts from ``--seed`` (a recording), else from the log's checkpoint, else in
safe mode (empty, learning online, no setpoint until its intervals are usable). Nothing
here imports :mod:`voltsense.simulation`, :mod:`voltsense.grid` or pandapower.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import logging
import math
import os
import time
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import asdict
from functools import partial
from typing import Any, Literal

import numpy as np
import pandas as pd
from numpy.typing import NDArray

from voltsense._options import check_choice
from voltsense.actuation.base import (
    Actuator,
    Delivery,
    RateLimitedLog,
    RoutingActuator,
    Setpoint,
    is_loopback_host,
)
from voltsense.actuation.sunspec import SunSpecInverterClient
from voltsense.actuation.udp import SequenceCounter, UdpSetpointSender
from voltsense.control.safety_net import SafetyNetCurves
from voltsense.errors import ConfigError, VoltsenseError
from voltsense.estimation.identifiability import collinear_injections
from voltsense.estimation.online import estimator_from_state
from voltsense.estimation.prewhiten import Prewhitener
from voltsense.forecast.site import FALLBACK_TEMP_AIR_C
from voltsense.live.aligner import Aligner, MeasurementRow, PmuLayout
from voltsense.live.c37118 import ConfigFrame, DataFrame
from voltsense.live.channels import (
    ANALOG_GHI,
    ANALOG_TEMP_AIR,
    StreamLayout,
    check_stream_config,
    current_channel,
    voltage_channel,
)
from voltsense.live.log import RunLog, Severity
from voltsense.live.pdc_client import PdcClient, PdcEvent
from voltsense.live.plausibility import (
    ReportScreen,
    StepGate,
    estimate_problem,
    estimator_state_problem,
)
from voltsense.live.seed import SeedState, seed_from_recording
from voltsense.live.setup import LiveSetup, empty_estimator_state, site_forecaster
from voltsense.live.site import SiteConfig
from voltsense.loop import (
    CENTRAL_CONTROLLERS,
    ControlLoop,
    CycleRecord,
    MppForecaster,
    TriggerReason,
    build_loop,
)

__all__ = ["LIVE_CONTROLLERS", "Runner"]

log = logging.getLogger(__name__)

FloatArray = NDArray[np.float64]
LiveController = Literal["robust", "nonrobust", "none"]
#: Controllers that make sense live (``oracle`` needs the true model, ``local`` runs in
#: the inverters themselves).
LIVE_CONTROLLERS: tuple[str, ...] = ("robust", "nonrobust", "none")
CHECKPOINT = "loop"
_NS = 1_000_000_000


def _percentile(values: Sequence[float], q: float) -> float | None:
    finite = [v for v in values if math.isfinite(v)]
    return round(float(np.percentile(finite, q)), 3) if finite else None


class Runner:
    """Run the control loop against the site's PMUs and inverters.

    Parameters
    ----------
    setup : LiveSetup
        The loop's setup from the site file (:func:`voltsense.live.setup.live_setup`).
    site : SiteConfig, optional
        The PMUs, inverters, log and keys (default: the setup's).
    controller : {"robust", "nonrobust", "none"}
        Which controller the loop runs.
    stale_after_s : float
        Data older than this at cycle time make the cycle a ``stale`` fallback [s].
    wait_s : float
        How long after the end of a second the aligner waits for late reports [s].
    pmu_stale_after_s : float
        Silence after which a PMU stream is flagged stale (an event) [s].
    backoff_max_s : float
        Longest wait between reconnection attempts to a PMU [s].
    clock : callable
        Wall clock, integer ns since the Unix epoch.
    reset_estimator : bool
        On resume, take everything from the log's checkpoint except the estimator, which
        starts again from its seed (the way out of an implausible checkpoint).
    safe_start : bool
        With neither ``seed_file`` nor a checkpoint, start in safe mode even if the setup
        carries a seed (``setup.seeded_from``): an empty estimator that learns online and
        no setpoints until every plant's Kp half-widths are below ``safe_half_width``
        [pu/kW]. A setup without a seed always starts so.
    safe_half_width : float
        See ``safe_start``.
    seed_file : path-like, optional
        A recording (``voltsense record``, the ``estimate`` input format) to seed the
        estimator from, through the same code as ``simulate``'s seed (``voltsense estimate
        --method sf``); it replaces the
        setup's seed, also on resume (the rest of a checkpoint is kept).
    forecaster : MppForecaster, optional
        The loop's MPP forecaster (default: the site's PV model,
        :func:`voltsense.live.setup.site_forecaster`).
    sun_clock : callable, optional
        Loop second -> UTC seconds whose sun the default forecaster uses (default: the
        loop second itself). A test against ``voltsense emulate --speed`` passes the twin's
        time here; ``run`` itself never reads the emulator's ``TWIN_S`` channel.
    """

    def __init__(
        self,
        setup: LiveSetup,
        site: SiteConfig | None = None,
        *,
        controller: LiveController = "robust",
        stale_after_s: float = 10.0,
        wait_s: float = 0.5,
        pmu_stale_after_s: float = 3.0,
        backoff_max_s: float = 5.0,
        clock: Callable[[], int] = time.time_ns,
        reset_estimator: bool = False,
        seed_file: str | os.PathLike[str] | None = None,
        safe_start: bool = False,
        safe_half_width: float = 5e-4,
        forecaster: MppForecaster | None = None,
        sun_clock: Callable[[int], float] | None = None,
    ) -> None:
        check_choice("run", "controller", controller, LIVE_CONTROLLERS)
        problems = []
        for name, value in (
            ("stale_after_s", stale_after_s),
            ("wait_s", wait_s),
            ("pmu_stale_after_s", pmu_stale_after_s),
            ("backoff_max_s", backoff_max_s),
        ):
            if not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
                problems.append(f"{name}={value!r}; allowed: a number > 0 [s]")
        if problems:
            raise ConfigError(problems, source="run")
        site = setup.site if site is None else site
        self.setup = setup
        self.site = site
        self.controller = controller
        self.clock = clock
        self.wait_s = float(wait_s)
        self.pmu_stale_after_s = float(pmu_stale_after_s)
        self.backoff_max_s = float(max(backoff_max_s, 0.5))
        ls = setup.loop
        self.layouts: tuple[StreamLayout, ...] = setup.layouts
        self.period_s = int(ls.period_s)
        self._forecast_fallbacks: Counter[str] = Counter()
        if forecaster is None:
            self.forecaster: MppForecaster = site_forecaster(
                setup, sun_clock=sun_clock, on_fallback=self._on_forecast_fallback
            )
        else:
            self.forecaster = forecaster
        self.loop: ControlLoop = build_loop(
            ls, controller, forecaster=self.forecaster, stale_after_s=float(stale_after_s)
        )
        self.aligner = Aligner(
            [
                PmuLayout(lay.idcode, lay.name, lay.voltage_channels, lay.current_channels)
                for lay in self.layouts
            ],
            reduction=site.reporting,
            wait_s=wait_s,
            clock=clock,
        )
        self._bases = dict(setup.bases_v)
        self._columns()
        self.reset_estimator = bool(reset_estimator)
        self.limits = site.limits
        self._screens: dict[int, ReportScreen] = {}
        self._gate = StepGate(
            len(ls.pmu_buses),
            max_step_pu=site.limits.max_step_pu,
            reanchor_s=site.limits.step_reanchor_s,
        )
        # PMU bus -> column of its P, Q (if it is an injection bus): held out with its |V|
        self._vm_inj = np.array(
            [ls.injection_buses.index(b) if b in ls.injection_buses else -1 for b in ls.pmu_buses],
            dtype=np.int64,
        )
        self.seed: SeedState | None = None
        if seed_file is not None:
            self.seed = seed_from_recording(
                seed_file,
                layout=self.loop.layout,
                pmu_buses=tuple(ls.pmu_buses),
                injection_buses=tuple(ls.injection_buses),
                estimation=setup.estimation,
                window_s=int(setup.control.window_s),
            )
            self._use_seed(self.seed)
        self._seed_estimator = self.loop.estimator.state()
        self.safe_start = bool(safe_start)
        self.safe_half_width = float(safe_half_width)
        self._safe = False
        self._safe_cycles = 0
        layout = self.loop.layout
        self._plant_p_cols = [list(layout.p_buses).index(p.bus) for p in ls.plants]
        self._no_setpoint_p = self.loop.setpoint_p_kw.copy()  # the loop's "no cap"
        #: ``on_cycle(runner, record)`` after every cycle (``run`` prints a line from it).
        self.on_cycle: Callable[[Runner, CycleRecord], None] | None = None
        #: Highest |V| [pu] of the newest row (NaN before the first).
        self.last_vm_max_pu = math.nan
        self._estimates_rejected = 0
        self._checkpoints_refused = 0
        self._last_half_widths: FloatArray | None = None
        self._plant_names = [p.name for p in ls.plants]
        self._log: RunLog | None = None
        self._clients: list[PdcClient] = []
        self._udp: UdpSetpointSender | None = None
        self._sunspec: list[SunSpecInverterClient] = []
        self._actuator: RoutingActuator | None = None
        self._analogs: dict[int, list[dict[str, float]]] = {}
        # per PMU: the last CFG-2 checked and the reason its frames are refused (or None)
        self._checked_configs: dict[int, tuple[ConfigFrame, str | None]] = {}
        self._frame_rejects: Counter[str] = Counter()
        self._next_cycle: int | None = None
        self._last_row_soc: int | None = None
        self._sent_at: dict[int, pd.Timestamp] = {}
        # per plant: the newest setpoint sent, and the last one the inverter took (acked, or
        # sent where no ack is asked for): a failed newest one leaves that one in force
        self._newest_sent: dict[str, int] = {}
        self._taken: dict[str, Setpoint] = {}
        self._latency_ms: list[float] = []
        self._cycle_ms: list[float] = []
        self._rows = 0
        self._rows_complete = 0
        self._cycles_at_start = 0
        self._fallbacks_at_start = 0
        self._resumed_from: pd.Timestamp | None = None
        self._log_errors = 0
        self._log_failing = 0  # commits failed since the last good one
        self._warn = RateLimitedLog(log)
        self._started = 0.0

    def _now(self) -> float:
        """The injected wall clock [s since the Unix epoch]."""
        return self.clock() / 1e9

    # -- measurement mapping -----------------------------------------------------------

    def _columns(self) -> None:
        ls = self.setup.loop
        vcols = {c: k for k, c in enumerate(self.aligner.voltage_columns)}
        icols = {c: k for k, c in enumerate(self.aligner.current_columns)}
        own = {lay.bus: lay for lay in self.layouts}
        self._vm_col = np.array(
            [vcols[f"{own[b].name}.{voltage_channel(b)}"] for b in ls.pmu_buses], dtype=np.int64
        )
        self._vm_base = np.array([self._bases[b] for b in ls.pmu_buses])
        carrier = {b: lay for lay in self.layouts for b in lay.current_buses}
        missing = [b for b in ls.injection_buses if b not in carrier]
        if missing:  # live_setup takes the injection buses from the streams: an invariant
            raise ConfigError(f"no PMU stream carries the injection at {missing}", source="run")
        self._sv_col = np.array(
            [vcols[f"{carrier[b].name}.{voltage_channel(b)}"] for b in ls.injection_buses],
            dtype=np.int64,
        )
        self._si_col = np.array(
            [icols[f"{carrier[b].name}.{current_channel(b)}"] for b in ls.injection_buses],
            dtype=np.int64,
        )

    def measurement(self, row: MeasurementRow) -> tuple[FloatArray, FloatArray, FloatArray]:
        """``(vm_pu at pmu_buses, p_kw, q_kvar at injection_buses)`` of an aligned row."""
        vm_pu = row.vm_v[self._vm_col] / self._vm_base
        v = row.vm_v[self._sv_col] * np.exp(1j * row.va_rad[self._sv_col])
        i = row.im_a[self._si_col] * np.exp(1j * row.ia_rad[self._si_col])
        s_kva = 3.0 * v * np.conj(i) / 1000.0
        return vm_pu, np.ascontiguousarray(s_kva.real), np.ascontiguousarray(s_kva.imag)

    def _on_forecast_fallback(self, second: int, what: str) -> None:
        """The MPP forecast had no ``what`` (``ghi``, ``temp_air``) for the cycle at
        ``second``: counted; an event the first time and every 100th."""
        self._forecast_fallbacks[what] += 1
        n = self._forecast_fallbacks[what]
        if n == 1 or n % 100 == 0:
            self._event(
                self._now(),
                "warning",
                f"cycle at {second}: no {what.upper()} from the site's weather channels; the "
                + (
                    "MPP forecast uses the clear sky of the site (clear-sky index 1)"
                    if what == "ghi"
                    else f"MPP forecast uses the air temperature {FALLBACK_TEMP_AIR_C:g} °C"
                )
                + f" ({n} forecasts so far)",
                source="forecast",
                data={"missing": what, "forecasts": n},
            )

    def _weather(self, soc: int) -> tuple[float, float]:
        """``(ghi, temp_air)`` of UTC second ``soc`` from the analog channels (NaN: none)."""
        reports = self._analogs.pop(soc, [])
        for old in [s for s in self._analogs if s < soc]:
            del self._analogs[old]

        def mean(name: str) -> float:
            values = [r[name] for r in reports if name in r and math.isfinite(r[name])]
            return float(np.mean(values)) if values else math.nan

        return mean(ANALOG_GHI), mean(ANALOG_TEMP_AIR)

    # -- callbacks -----------------------------------------------------------------------

    def _event(
        self,
        t: float | pd.Timestamp,
        severity: Severity,
        message: str,
        *,
        source: str,
        data: dict[str, Any] | None = None,
    ) -> None:
        if self._log is not None:
            self._log.add_event(t, severity, message, source=source, data=data)

    def _on_pdc_event(self, name: str, event: PdcEvent) -> None:
        severity: Severity = (
            "error"
            if event.kind == "crashed"
            else "warning"
            if event.kind in ("stale", "disconnected", "connect_failed", "refused")
            else "info"
        )
        self._event(
            event.time_ns / 1e9,
            severity,
            f"PMU {name} (IDCODE {event.idcode}): {event.kind} {event.detail}".strip(),
            source=f"pdc.{name}",
            data={"kind": event.kind, "idcode": event.idcode},
        )

    def _config_ok(self, index: int, config: ConfigFrame) -> bool:
        """Check a PMU's configuration once per CFG-2 received (a change mid-stream is a
        new object, checked again); count the frames of a refused one."""
        cached = self._checked_configs.get(index)
        if cached is not None and cached[0] is config:
            reason = cached[1]
        else:
            lay = self.layouts[index]
            problem = check_stream_config(lay, config)
            reason = None if problem is None else problem[0]
            self._checked_configs[index] = (config, reason)
            if problem is None:
                block = config.pmus[0]
                self._screens[index] = ReportScreen(
                    voltage_base_v=[self._bases[b] for b in lay.voltage_buses],
                    voltage_index=block.voltage_indices,
                    current_index=block.current_indices,
                    nominal_hz=float(block.nominal_frequency_hz),
                    limits=self.limits,
                )
            else:
                log.error("%s", problem[1])
                self._event(
                    self._now(),
                    "error",
                    problem[1],
                    source=f"pdc.{lay.name}",
                    data={
                        "reason": problem[0],
                        "idcodes": [b.idcode for b in config.pmus],
                        "stream_idcode": config.idcode,
                    },
                )
        if reason is None:
            return True
        self._frame_rejects[reason] += 1
        return False

    def _on_frame(self, index: int, frame: DataFrame, config: ConfigFrame) -> None:
        t_frame = time.perf_counter()
        if not self._config_ok(index, config):
            return
        soc = frame.timestamp.soc
        lay = self.layouts[index]
        block, sample = config.pmus[0], frame.pmus[0]
        implausible = self._screens[index].problem(sample)
        if implausible is not None:
            self._frame_rejects["implausible"] += 1
            at = soc + frame.timestamp.fracsec / config.time_base
            message = f"PMU {lay.name}: report of {at:.3f} rejected as "
            message += f"implausible: {implausible}"
            if self._warn.log(logging.ERROR, f"implausible-{index}", "%s", message):
                self._event(
                    self._now(),
                    "error",
                    message,
                    source=f"pdc.{lay.name}",
                    data={"reason": "implausible", "soc": soc},
                )
            return
        if lay.analogs and block.analogs and sample.stat.usable:
            values = {
                a.name: float(x)
                for a, x in zip(block.analogs, sample.analogs, strict=False)
                if a.name in lay.analogs
            }
            if values:
                self._analogs.setdefault(soc, []).append(values)
                if len(self._analogs) > 120:  # seconds no row took (bounded memory)
                    del self._analogs[min(self._analogs)]
        out_before = self.aligner.counters.out_of_window
        for row in self.aligner.add(frame, config):
            self._process_row(row, t_frame)
        if self.aligner.counters.out_of_window != out_before:
            message = (
                f"PMU {lay.name}: a report stamped {soc} lies outside the time window of the "
                "aligner (clock far off, or forged); dropped"
            )
            if self._warn.log(logging.WARNING, f"window-{index}", "%s", message):
                self._event(self._now(), "warning", message, source=f"pdc.{lay.name}")

    # -- rows and cycles -----------------------------------------------------------------

    def _process_row(
        self, row: MeasurementRow, t_frame: float | None, *, cycles: bool = True
    ) -> None:
        """Ingest, log and commit one row; run the cycle it completes (if ``cycles``)."""
        vm_pu, p_kw, q_kvar = self.measurement(row)
        held = self._gate.screen(row.soc, vm_pu)
        if held.any():
            vm_pu[held] = math.nan
            inj = self._vm_inj[held]
            p_kw[inj[inj >= 0]] = math.nan
            q_kvar[inj[inj >= 0]] = math.nan
            buses = [b for b, h in zip(self.setup.loop.pmu_buses, held, strict=True) if h]
            message = (
                f"second {row.soc}: the voltage at {', '.join(buses)} jumped more than "
                f"{self.limits.max_step_pu:g} pu relative to the slack; held out of the window"
            )
            if self._warn.log(logging.WARNING, "step", "%s", message):
                self._event(self._now(), "warning", message, source="run", data={"buses": buses})
        finite = vm_pu[np.isfinite(vm_pu)]
        self.last_vm_max_pu = float(finite.max()) if finite.size else math.nan
        ghi, temp_air = self._weather(row.soc)
        self.loop.ingest(row.soc, vm_pu, p_kw, q_kvar, ghi, temp_air)
        self._rows += 1
        if np.isfinite(vm_pu).all() and np.isfinite(p_kw).all():
            self._rows_complete += 1
        ls = self.setup.loop
        values = {f"vm_pu.{b}": float(v) for b, v in zip(ls.pmu_buses, vm_pu, strict=True)}
        for b, p, q in zip(ls.injection_buses, p_kw, q_kvar, strict=True):
            values[f"p_kw.{b}"] = float(p)
            values[f"q_kvar.{b}"] = float(q)
        values["ghi"] = ghi
        values["temp_air"] = temp_air
        assert self._log is not None
        self._log.add_measurement_row(float(row.soc), values)
        self._last_row_soc = row.soc
        if not cycles:
            return
        if self._next_cycle is None or self._next_cycle <= row.soc:
            self._next_cycle = (row.soc // self.period_s + 1) * self.period_s
        if row.soc + 1 == self._next_cycle:
            self._cycle(row.soc + 1, t_frame)
            return
        # Between the regular cycles: an extra one when the grid left what the last cycle
        # expected (docs/control.md, "Between the cycles"); the schedule stays as it is.
        found = self.loop.check_trigger(row.soc, vm_pu, p_kw)
        if found is not None:
            self._cycle(row.soc + 1, t_frame, triggered=found[1])
        else:
            self._commit()

    def _commit(self) -> None:
        """Commit what is buffered; a failure is counted, logged (rate-limited) and retried
        at the next commit (every second), while control goes on without the log."""
        lg = self._log
        if lg is None:
            return
        try:
            lg.commit()
        except Exception as exc:
            self._log_errors += 1
            self._log_failing += 1
            self._warn.log(
                logging.ERROR,
                "log-commit",
                "the run log %s cannot be written (%s): control goes on without it; "
                "%d commits failed so far, retried every second, %d buffered rows dropped",
                lg.path,
                exc,
                self._log_errors,
                lg.rows_dropped,
            )
            return
        if self._log_failing:
            failed, self._log_failing = self._log_failing, 0
            if not self._warn.log(
                logging.WARNING,
                "log-recovered",
                "the run log is written again after %d failed commits",
                failed,
            ):
                return  # a flapping disk: counted in log_errors, not one event each time
            self._event(
                self._now(),
                "warning",
                f"the run log is written again after {failed} failed commits; "
                f"{lg.rows_dropped} buffered rows were dropped meanwhile",
                source="log",
                data={"failed_commits": failed, "rows_dropped": lg.rows_dropped},
            )
            with contextlib.suppress(Exception):
                lg.commit()

    def _cycle(self, second: int, t_frame: float | None, *, triggered: TriggerReason = "") -> None:
        """Run the loop's cycle at ``second``, send, log, checkpoint, commit.

        ``triggered``: why an extra cycle runs between the regular ones (the regular
        schedule is not moved by it); logged as an event.
        """
        if not triggered:
            self._next_cycle = second + self.period_s
        rec = self._guarded_cycle(second, triggered=triggered)
        if self._safe:
            rec = self._safe_cycle(rec)
        now = self._now()
        if triggered:
            self._event(
                now,
                "info",
                f"cycle at {second} triggered between the regular cycles ({triggered})",
                source="loop",
                data={"reason": triggered, "second": int(second)},
            )
        valid_until = now + self.site.actuation.validity_s
        setpoints = [] if rec.status == "safe" else self._setpoints(rec, valid_until)
        ts = pd.Timestamp(second, unit="s", tz="UTC")
        assert self._actuator is not None and self._log is not None
        try:
            self._actuator.send(setpoints)
        except Exception as exc:  # an actuator must never take the loop down
            log.exception("sending setpoints failed")
            self._event(now, "error", f"sending setpoints failed: {exc}", source="actuation")
        latency = (time.perf_counter() - t_frame) * 1000.0 if t_frame is not None else math.nan
        self._latency_ms.append(latency)
        self._cycle_ms.append(rec.cycle_ms)
        for sp in setpoints:
            self._sent_at[id(sp)] = ts
            self._newest_sent[sp.plant] = id(sp)
        try:
            self._log_cycle(rec, ts, setpoints, latency)
        except Exception:  # a logging failure must not stop control; counted, retried
            self._log_errors += 1
            log.exception("logging cycle %s failed", second)
        if self.on_cycle is not None:
            try:
                self.on_cycle(self, rec)
            except Exception:  # an observer must not stop control
                log.exception("the on_cycle callback failed")

    def _start_safe(self) -> None:
        """Safe mode: no seed, no checkpoint, no twin. The estimator starts empty and
        learns online; no setpoint is sent (the inverters keep their own behaviour) until
        every plant's Kp intervals are narrower than ``safe_half_width``."""
        self.loop.estimator = estimator_from_state(
            empty_estimator_state(
                self.loop.layout, self.setup.estimation, window_s=self.setup.loop.window_s
            )
        )
        self.loop.prewhitener = None
        self._seed_estimator = self.loop.estimator.state()
        self._safe = True
        self._event(
            self._now(),
            "warning",
            "safe mode: no seed and no checkpoint; the estimator learns online and no "
            f"setpoint is sent until every plant's Kp half-widths are below "
            f"{self.safe_half_width:g} pu/kW",
            source="run",
        )

    def _safe_cycle(self, rec: CycleRecord) -> CycleRecord:
        """A cycle in safe mode: leave it if the plants' intervals are usable, else record
        it as ``safe`` and keep "no setpoint" in force."""
        # the plants' Kp: curtailment is the lever that must be known; a wide Kq interval
        # only makes the robust controller use less reactive power
        hw = rec.dkp_pu_per_kw[:, self._plant_p_cols].ravel()
        usable = not rec.fallback and hw.size > 0 and bool(np.isfinite(hw).all())
        if usable and float(hw.max()) < self.safe_half_width:
            self._safe = False
            self._event(
                self._now(),
                "info",
                f"safe mode ends: the plants' Kp half-widths are at most {float(hw.max()):.3g} "
                "pu/kW; the controller's setpoints go out from this cycle",
                source="run",
            )
            return rec
        self._safe_cycles += 1
        self.loop.setpoint_p_kw = self._no_setpoint_p.copy()
        self.loop.setpoint_q_kvar = np.zeros_like(self._no_setpoint_p)
        return dataclasses.replace(
            rec,
            status="safe",
            p_kw=self._no_setpoint_p.copy(),
            q_kvar=np.zeros_like(self._no_setpoint_p),
        )

    def _guarded_cycle(self, second: int, *, triggered: TriggerReason = "") -> CycleRecord:
        """The loop's cycle, rolled back if it left implausible estimates behind.

        The estimator and the setpoints in force are restored to their state before the
        cycle, which becomes an ``implausible_estimate`` fallback: whatever slipped past
        the input screens cannot move the estimator far, nor reach a setpoint or a
        checkpoint.
        """
        loop = self.loop
        before = loop.estimator.state()
        p_before, q_before = loop.setpoint_p_kw.copy(), loop.setpoint_q_kvar.copy()
        rec = loop.cycle(second, triggered=triggered)
        limit = self.limits.max_coefficient
        problem = estimator_state_problem(loop.estimator.state())
        if problem is None and not self._safe:
            # (in safe mode nothing is sent: an empty estimator may wander while it learns)
            problem = estimate_problem(
                {"Kp": rec.kp_pu_per_kw, "Kq": rec.kq_pu_per_kvar}, max_coefficient=limit
            )
        hw = np.concatenate([rec.dkp_pu_per_kw.ravel(), rec.dkq_pu_per_kvar.ravel()])
        known = hw[~np.isnan(hw)]
        if problem is None and not self._safe:
            # a half-width beyond the limit is implausible when one cycle made it so (the
            # seed of a short recording may start wide: that is honest, not damage)
            previous = self._last_half_widths
            if not np.isfinite(known).all():
                problem = "a half-width is infinite"
            elif previous is not None and previous.shape == hw.shape:
                jumped = (hw > limit) & (hw > 10.0 * np.nan_to_num(previous, nan=np.inf))
                if jumped.any():
                    problem = (
                        f"a half-width jumped to {float(np.max(hw[jumped])):.3g} in one cycle "
                        f"(from {float(np.max(previous[jumped])):.3g}); allowed: at most "
                        f"{limit:g} pu/kW, or less than a tenfold growth"
                    )
        if problem is None:
            if known.size:
                self._last_half_widths = hw
            return rec
        self._estimates_rejected += 1
        loop.estimator = estimator_from_state(before)
        loop.setpoint_p_kw, loop.setpoint_q_kvar = p_before, q_before
        reason = "implausible_estimate"
        if not rec.fallback:
            loop.counters.fallbacks += 1
            loop.counters.fallback_reasons[reason] = (
                loop.counters.fallback_reasons.get(reason, 0) + 1
            )
        message = (
            f"cycle at {second}: implausible estimates ({problem}); the estimator is rolled "
            "back to its state before the cycle and the setpoints in force are kept"
        )
        log.error("%s", message)
        self._event(self._now(), "error", message, source="loop", data={"reason": reason})
        return dataclasses.replace(
            rec,
            p_kw=p_before.copy(),
            q_kvar=q_before.copy(),
            status="fallback",
            fallback=True,
            reason=reason if not rec.fallback else rec.reason,
        )

    def _setpoints(self, rec: CycleRecord, valid_until: float) -> list[Setpoint]:
        out = []
        for name, p, q in zip(self._plant_names, rec.p_kw, rec.q_kvar, strict=True):
            p_f, q_f = float(p), float(q)
            if math.isnan(p_f) or not math.isfinite(q_f):
                log.warning("cycle %s: no usable setpoint for %s (%s, %s)", rec.second, name, p, q)
                continue
            out.append(Setpoint(name, max(p_f, 0.0), q_f, valid_until=valid_until))
        return out

    def _log_cycle(
        self, rec: CycleRecord, ts: pd.Timestamp, setpoints: Sequence[Setpoint], latency: float
    ) -> None:
        lg = self._log
        assert lg is not None
        layout = self.loop.layout
        detail = {
            "fallback": rec.fallback,
            "reason": rec.reason,
            "triggered": rec.triggered,
            "solve_ms": rec.solve_ms,
            "rls_updates": rec.rls_updates,
            "frame_to_wire_ms": latency,
            "p_kw": rec.p_kw,
            "q_kvar": rec.q_kvar,
            "p_mpp_kw": rec.p_mpp_kw,
            "margin_upper_pu": rec.margin_upper_pu,
            "slack_pu": rec.slack_pu,
        }
        lg.add_cycle(
            ts,
            cycle=self.loop.counters.cycles,
            duration_ms=rec.cycle_ms,
            status=rec.status,
            detail=detail,
        )
        outs = layout.output_buses
        bus, wrt, kind, coef, hw = [], [], [], [], []
        for k, est, half, wrt_buses in (
            ("p", rec.kp_pu_per_kw, rec.dkp_pu_per_kw, layout.p_buses),
            ("q", rec.kq_pu_per_kvar, rec.dkq_pu_per_kvar, layout.q_buses),
        ):
            for i, b in enumerate(outs):
                for j, w in enumerate(wrt_buses):
                    bus.append(b)
                    wrt.append(w)
                    kind.append(k)
                    coef.append(est[i, j])
                    hw.append(half[i, j])
        lg.add_estimates(ts, bus=bus, wrt_bus=wrt, kind=kind, coef=coef, half_width=hw)
        lg.add_setpoints(ts, setpoints, source="fallback" if rec.fallback else "controller")
        if rec.fallback:
            self._event(
                ts,
                "warning",
                f"cycle {self.loop.counters.cycles} fell back ({rec.reason}): the setpoints in "
                "force are kept and sent again",
                source="loop",
                data={"reason": rec.reason},
            )
        state = self.loop.state()
        bad = estimator_state_problem(state["estimator"])
        if bad is not None:  # never persist damage (the guard above should prevent it)
            self._checkpoints_refused += 1
            self._event(
                ts,
                "error",
                f"checkpoint not written: its estimator is implausible ({bad}); the last "
                "good one stays",
                source="run",
            )
            self._commit()
            return
        lg.set_checkpoint(
            CHECKPOINT,
            {
                "loop": state,
                "second": rec.second,
                "features": layout.feature_names,
                "outputs": layout.output_names,
                "plants": self._plant_names,
                # where each plant is (log report draws its coefficients from these)
                "plant_buses": [p.bus for p in self.setup.loop.plants],
                "plant_q_control": [bool(p.q_control) for p in self.setup.loop.plants],
                "scenario": self.setup.name,
                "controller": self.controller,
            },
            timestamp=ts,
        )
        # The session's counters, so a dashboard started on the log alone shows them live.
        lg.set_checkpoint("counters", self.counters, timestamp=ts)
        self._commit()

    def _on_delivery(self, delivery: Delivery) -> None:
        sp = delivery.setpoint
        if delivery.status in ("acked", "sent"):
            self._taken[sp.plant] = sp
        elif delivery.status == "failed" and self._newest_sent.get(sp.plant) == id(sp):
            self._keep_in_force(sp.plant)
        ts = self._sent_at.pop(id(sp), None)
        if ts is None or self._log is None:
            return
        self._log.set_setpoint_status(ts, delivery.setpoint.plant, delivery.status)
        if delivery.status == "failed":
            self._event(
                self._now(),
                "warning",
                f"setpoint for {delivery.setpoint.plant} not delivered after "
                f"{delivery.attempts} attempts: {delivery.error}",
                source="actuation",
            )

    def _keep_in_force(self, plant: str) -> None:
        """The plant's newest setpoint failed: the loop's setpoint in force for it becomes
        the last one the inverter took (or no cap and ``q = 0`` once that one expired, or if
        there was none), so that the next decision starts from what the plant does: the
        plant's output where it shares its bus (docs/control.md, "The plant's own output"),
        the trigger's reference and the checkpoint."""
        if plant not in self._plant_names:
            return
        j = self._plant_names.index(plant)
        prev = self._taken.get(plant)
        if prev is None or (prev.valid_until is not None and prev.valid_until <= self._now()):
            p, q = float(self._no_setpoint_p[j]), 0.0
        else:
            p, q = min(float(prev.p_kw), float(self._no_setpoint_p[j])), float(prev.q_kvar)
        self.loop.setpoint_p_kw[j] = p
        self.loop.setpoint_q_kvar[j] = q
        log.warning(
            "setpoint for %s failed: the loop takes %.3g kW, %.3g kvar as in force", plant, p, q
        )

    # -- lifecycle -----------------------------------------------------------------------

    def _resume(self, lg: RunLog) -> None:
        cp = lg.checkpoint(CHECKPOINT)
        unseeded = self.setup.seeded_from is None or self.safe_start
        if cp is None and self.seed is None and unseeded:
            self._start_safe()
            return
        if cp is None:
            where = self.setup.seeded_from if self.seed is None else self.seed.source
            self._event(
                self._now(), "info", f"new run: estimator seeded by LS on {where}", source="run"
            )
            return
        layout = self.loop.layout
        want = {
            "features": layout.feature_names,
            "outputs": layout.output_names,
            "plants": self._plant_names,
        }
        problems = [
            f"checkpoint {key} {cp.state.get(key)} differ from this run's {value}"
            for key, value in want.items()
            if list(cp.state.get(key, [])) != list(value)
        ]
        if problems:
            raise ConfigError(
                [
                    *problems,
                    f"resume on a log of the same site, or set another [log] path than {lg.path}",
                ],
                source=str(lg.path),
            )
        bad = self._checkpoint_problem(cp.state["loop"])
        if bad is not None and not self.reset_estimator:
            raise ConfigError(
                [
                    f"the checkpoint of {cp.timestamp.isoformat()} holds an implausible "
                    f"estimator ({bad})",
                    "start with --reset-estimator to keep the rest of the checkpoint and "
                    "seed the estimator again",
                ],
                source=str(lg.path),
            )
        self.loop.restore(cp.state["loop"])
        if self.seed is not None:
            self._use_seed(self.seed)
            self._event(
                self._now(),
                "info",
                f"estimator seeded from {self.seed.source} ({self.seed.samples} samples); "
                "the rest of the checkpoint is kept",
                source="run",
            )
        elif self.reset_estimator and self.setup.seeded_from is None:
            # no seed to reset to: the estimator starts empty, and nothing is sent until
            # its intervals are usable (never setpoints from an empty estimator)
            self._event(
                self._now(),
                "warning",
                "estimator reset (--reset-estimator) without a seed: safe mode"
                + (f"; the checkpoint's was implausible: {bad}" if bad else ""),
                source="run",
            )
            self._start_safe()
        elif self.reset_estimator:
            self.loop.estimator = estimator_from_state(self._seed_estimator)
            self._event(
                self._now(),
                "warning",
                "estimator reset to its seed (--reset-estimator)"
                + (f"; the checkpoint's was implausible: {bad}" if bad else ""),
                source="run",
            )
        self._resumed_from = cp.timestamp
        self._event(
            self._now(),
            "info",
            f"resumed from the checkpoint of {cp.timestamp.isoformat()} "
            f"(cycle {self.loop.counters.cycles})",
            source="run",
            data={"checkpoint": cp.timestamp, "cycles": self.loop.counters.cycles},
        )

    def _use_seed(self, seed: SeedState) -> None:
        """Put a seeded estimator (and its prewhitener) into the loop."""
        loop = self.loop
        loop.estimator = estimator_from_state(seed.estimator)
        layout = loop.layout
        loop.prewhitener = (
            None
            if seed.prewhitener is None
            else Prewhitener.from_state(seed.prewhitener, layout.n_features, layout.n_outputs)
        )
        loop.collinear = collinear_injections(loop.estimator.estimate_covariance, layout)

    def _checkpoint_problem(self, state: dict[str, Any]) -> str | None:
        """Why a checkpoint's loop state must not be resumed from, or None."""
        est = state.get("estimator")
        if not isinstance(est, dict):
            return "no estimator state"
        bad = estimator_state_problem(est)
        if bad is not None:
            return bad
        try:
            coef = estimator_from_state(est).coef
        except VoltsenseError as exc:
            return str(exc)
        layout = self.loop.layout
        n_pq = len(layout.p_buses) + len(layout.q_buses)  # features: p, q, then the slack
        return estimate_problem(
            {"Kp and Kq": coef[:n_pq]}, max_coefficient=self.limits.max_coefficient
        )

    async def _start_actuation(self) -> None:
        site = self.site
        act = site.actuation
        routes: dict[str, Actuator] = {}
        udp = [inv for inv in site.inverters if inv.protocol == "udp"]
        if udp:
            assert site.key is not None  # load_site requires one for UDP
            self._udp = UdpSetpointSender(
                {inv.plant: (inv.host, inv.port) for inv in udp},
                key=site.key,
                sender_id=act.sender_id,
                ack=act.ack,
                timeout_s=act.timeout_s,
                retries=act.retries,
                validity_s=act.validity_s,
                sequence=SequenceCounter(site.sequence_path),
                on_delivery=self._on_delivery,
                clock=self.clock,
            )
            local = "127.0.0.1" if all(is_loopback_host(i.host) for i in udp) else "0.0.0.0"
            await self._udp.start(local)
            for inv in udp:
                routes[inv.plant] = self._udp
        plants = {p.name: p for p in self.setup.loop.plants}
        for inv in site.inverters:
            if inv.protocol != "sunspec":
                continue
            client = SunSpecInverterClient(
                inv.host,
                inv.port,
                plant=inv.plant,
                unit_id=inv.unit_id or 1,
                timeout_s=act.timeout_s,
                retries=act.retries,
                reactive=plants[inv.plant].q_control,
                on_delivery=self._on_delivery,
                clock=lambda: self.clock() / 1e9,
            )
            self._sunspec.append(client)
            routes[inv.plant] = client
        self._actuator = RoutingActuator(routes)

    async def _connect_sunspec(self) -> None:
        """Discover each SunSpec inverter once at start (a failure is retried at the first
        write)."""
        for client in self._sunspec:
            try:
                info = await client.connect()
            except VoltsenseError as exc:
                self._event(self._now(), "warning", str(exc), source=f"sunspec.{client.plant}")
            else:
                self._event(
                    self._now(),
                    "info",
                    f"SunSpec inverter {client.plant}: {info.manufacturer} {info.model} "
                    f"SN {info.serial}, WMax {info.w_max_w:.0f} W",
                    source=f"sunspec.{client.plant}",
                )
        await self._write_safety_net()

    async def _write_safety_net(self, *, retry_s: float = 2.0, retry_max_s: float = 60.0) -> None:
        """Write the local curves (``[safety_net]`` over ``[control.safety_net]``) to every SunSpec
        inverter; say which inverters get none. A failure is an event: control goes on, and
        the write is tried again after ``retry_s``, doubling up to ``retry_max_s`` [s], until
        it succeeds or the run stops (an inverter without the models is not retried)."""
        control = self.setup.control
        settings = self.site.safety_net_settings(control.safety_net)
        # as in simulate: the curves belong to the central controllers ("none" has none)
        wanted = settings.enabled and self.controller in CENTRAL_CONTROLLERS
        curves = (
            SafetyNetCurves.above(
                control.v_max_pu,
                offset_pu=settings.offset_pu,
                width_pu=settings.width_pu,
                q_share=settings.q_share,
                volt_var=settings.volt_var,
            )
            if wanted
            else None
        )
        plants = {p.name: p for p in self.setup.loop.plants}
        for inv in self.site.inverters:
            if inv.protocol != "sunspec" and wanted:
                self._event(
                    self._now(),
                    "warning",
                    f"inverter {inv.name} ({inv.protocol}): no safety-net curve (only SunSpec "
                    "inverters get one)",
                    source=f"{inv.protocol}.{inv.plant}",
                )
        pending = list(self._sunspec)
        while pending:
            pending = [c for c in pending if not await self._write_curves(c, curves, plants)]
            if pending:
                await asyncio.sleep(retry_s)
                retry_s = min(2.0 * retry_s, retry_max_s)

    async def _write_curves(
        self,
        client: SunSpecInverterClient,
        curves: SafetyNetCurves | None,
        plants: dict[str, Any],
    ) -> bool:
        """One inverter's curves, logged as an event; False if it is worth trying again."""
        result = await client.write_curves(curves, s_kva=plants[client.plant].s_kva)
        data: dict[str, Any] = {
            "status": result.status,
            "curves": {
                str(m): {"v_pct": list(c.v_pct), "y_pct": list(c.y_pct), "dept_ref": c.dept_ref}
                for m, c in result.curves.items()
            },
            "skipped": {str(m): why for m, why in result.skipped.items()},
        }
        if result.status == "written":
            what = (
                ", ".join(
                    f"model {m} {c.v_pct[0]:.2f}-{c.v_pct[-1]:.2f} % VRef"
                    for m, c in sorted(result.curves.items())
                )
                or "disabled"
            )
            message = f"SunSpec inverter {client.plant}: safety net written, read back: {what}"
            severity: Severity = "info"
        else:
            message = (
                f"SunSpec inverter {client.plant}: no safety-net curve ({result.status}): "
                f"{result.error}"
            )
            severity = "warning"
        self._event(self._now(), severity, message, source=f"sunspec.{client.plant}", data=data)
        return result.status != "failed"

    async def _housekeeping(self) -> None:
        """Emit rows whose waiting time passed, run cycles data never triggered, commit."""
        last_commit = time.monotonic()
        while True:
            await asyncio.sleep(0.1)
            try:
                for row in self.aligner.poll():
                    self._process_row(row, None)
                now_s = self.clock() / 1e9
                if self._next_cycle is None:
                    self._next_cycle = (int(now_s) // self.period_s + 1) * self.period_s
                late = self._next_cycle + self.wait_s + 1.0
                behind = self._last_row_soc is None or self._last_row_soc < self._next_cycle - 1
                if now_s >= late and behind:
                    self._cycle(self._next_cycle, None)  # no data for it: the loop says stale
                if time.monotonic() - last_commit >= 1.0:
                    self._commit()
                    last_commit = time.monotonic()
            except Exception:  # keep the loop alive; the error is in the log file
                log.exception("housekeeping failed")

    async def run(
        self,
        *,
        duration_s: float | None = None,
        stop: asyncio.Event | None = None,
        on_ready: Callable[[Runner], None] | None = None,
    ) -> dict[str, Any]:
        """Run until ``duration_s`` has passed or ``stop`` is set; return the counters.

        Raises
        ------
        voltsense.live.log.LogBusyError
            If another process writes the same log.
        ConfigError
            If the log's checkpoint belongs to another layout of buses and plants.
        """
        stop = stop if stop is not None else asyncio.Event()
        site = self.site
        lg = RunLog(site.log_path, synchronous=site.log_synchronous, clock=self.clock)
        self._log = lg
        tasks: list[asyncio.Task[None]] = []
        try:
            self._resume(lg)
            self._cycles_at_start = self.loop.counters.cycles
            self._fallbacks_at_start = self.loop.counters.fallbacks
            self._event(
                self._now(),
                "info",
                f"run started: controller {self.controller}, period {self.period_s} s, "
                f"{len(site.pmus)} PMUs, {len(site.inverters)} inverters",
                source="run",
                data={"session": lg.session_id, "site": self.setup.name},
            )
            self._commit()
            warm = getattr(self.forecaster, "warm", None)
            if warm is not None:  # the site's solar geometry before the first cycle
                warm(int(self._now()))
            await self._start_actuation()
            for k, (entry, lay) in enumerate(zip(site.pmus, self.layouts, strict=True)):
                client = PdcClient(
                    host=entry.host,
                    port=entry.port,
                    idcode=entry.idcode,
                    on_frame=partial(self._on_frame, k),
                    on_event=partial(self._on_pdc_event, lay.name),
                    stale_after_s=self.pmu_stale_after_s,
                    backoff_max_s=self.backoff_max_s,
                    clock=self.clock,
                )
                await client.start()
                self._clients.append(client)
            self._started = time.monotonic()
            tasks.append(asyncio.create_task(self._housekeeping(), name="run-housekeeping"))
            tasks.append(asyncio.create_task(self._connect_sunspec(), name="run-sunspec"))
            if on_ready is not None:
                on_ready(self)
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(stop.wait(), duration_s)
        finally:
            await self._shutdown(tasks)
        return self.counters

    async def _shutdown(self, tasks: Sequence[asyncio.Task[None]]) -> None:
        for task in tasks:
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await task
        for client in self._clients:
            with contextlib.suppress(Exception):
                await client.stop()
        lg = self._log
        try:
            if lg is not None:
                for row in self.aligner.flush():  # the last seconds: logged, no cycle
                    self._process_row(row, None, cycles=False)
            waits = [a.drain() for a in (self._udp, *self._sunspec) if a is not None]
            if waits:
                with contextlib.suppress(TimeoutError):
                    await asyncio.wait_for(asyncio.gather(*waits), 2.0)
            if self._udp is not None:
                await self._udp.close()
            for ss in self._sunspec:
                with contextlib.suppress(Exception):
                    await ss.close()
        finally:
            if lg is not None:
                self._event(self._now(), "info", "run stopped", source="run", data=self.counters)
                try:
                    lg.close()
                except Exception as exc:  # a full disk at the end: say so, still report
                    self._log_errors += 1
                    log.error("the run log %s could not be closed cleanly: %s", lg.path, exc)

    # -- counters ------------------------------------------------------------------------

    @property
    def counters(self) -> dict[str, Any]:
        """JSON-ready counters of this session (``cycles_total`` spans restarts)."""
        pdc = [c.counters for c in self._clients]
        rejected: dict[str, int] = {}
        for c in pdc:
            for reason, n in c.rejected.items():
                rejected[reason] = rejected.get(reason, 0) + n
        for reason, n in self._frame_rejects.items():
            rejected[reason] = rejected.get(reason, 0) + n
        act = self._actuator.counters if self._actuator is not None else {}
        al = asdict(self.aligner.counters)
        lc = self.loop.counters
        return {
            "frames_received": sum(c.frames_received for c in pdc),
            "frames_rejected": sum(c.frames_rejected for c in pdc)
            + sum(self._frame_rejects.values()),
            "rejected": rejected,
            "reconnects": sum(c.reconnects for c in pdc),
            "connect_failures": sum(c.connect_failures for c in pdc),
            "connections_refused": sum(c.connections_refused for c in pdc),
            "pdc_task_restarts": sum(c.task_restarts for c in pdc),
            "stale_events": sum(c.stale_events for c in pdc),
            "callback_errors": sum(c.callback_errors for c in pdc),
            "rows": self._rows,
            "rows_complete": self._rows_complete,
            "reports_late": al["late_dropped"],
            "reports_duplicate": al["duplicates"],
            "reports_pending": al["pending"],
            "reports_out_of_window": al["out_of_window"],
            "reports_unknown_pmu": al["unknown_pmu"],
            "reports_layout_mismatch": al["layout_mismatch"],
            "cycles": lc.cycles - self._cycles_at_start,
            "fallbacks": lc.fallbacks - self._fallbacks_at_start,
            "fallback_reasons": dict(lc.fallback_reasons),
            "triggered_cycles": lc.triggered_cycles,
            "cycles_total": lc.cycles,
            "rls_updates": lc.rls_updates,
            "probes": lc.probes,
            "q_probes": lc.q_probes,
            "slack_step_pairs_dropped": lc.slack_step_pairs_dropped,
            "setpoints_sent": int(act.get("setpoints_sent", 0)),
            "setpoints_acked": int(act.get("setpoints_acked", 0)),
            "setpoints_failed": int(act.get("setpoints_failed", 0)),
            "setpoints_superseded": int(act.get("setpoints_superseded", 0)),
            "retries": int(act.get("retries", 0)),
            "timeouts": int(act.get("timeouts", 0)),
            "setpoints_nacked": int(act.get("nacks_received", 0)),
            "nacked": {
                k.removeprefix("nacked_"): int(v)
                for k, v in act.items()
                if k.startswith("nacked_") and v
            },
            "sequence_resyncs": int(act.get("resyncs", 0)),
            "sequence_persist_errors": int(act.get("sequence_persist_errors", 0)),
            "ack_socket_rejected": int(act.get("acks_rejected", 0)),
            "send_failures": int(act.get("send_failures", 0)),
            "curves_written": int(act.get("curves_written", 0)),
            "curves_unsupported": int(act.get("curves_unsupported", 0)),
            "curves_failed": int(act.get("curves_failed", 0)),
            "cycle_ms_p50": _percentile(self._cycle_ms, 50),
            "frame_to_wire_ms_p50": _percentile(self._latency_ms, 50),
            "frame_to_wire_ms_p99": _percentile(self._latency_ms, 99),
            "safe_cycles": self._safe_cycles,
            "forecasts_without_ghi": self._forecast_fallbacks["ghi"],
            "forecasts_without_temp_air": self._forecast_fallbacks["temp_air"],
            "safe_mode": self._safe,
            "estimates_rejected": self._estimates_rejected,
            "checkpoints_refused": self._checkpoints_refused,
            "values_held_out": int(self._gate.held_out.sum()),
            "log_errors": self._log_errors,
            "log_rows_dropped": 0 if self._log is None else self._log.rows_dropped,
            "resumed_from": None if self._resumed_from is None else self._resumed_from.isoformat(),
            "log": str(self.site.log_path),
        }
