"""Record a site's PMUs into a measurement file, with no grid model (``voltsense record``).

:class:`Recorder` reads every ``[[pmu]]`` of a model-less site file (each entry says which
phasors it streams and its base voltage, :func:`~voltsense.live.channels.site_layouts`)
with the same pieces as ``run``: one :class:`~voltsense.live.pdc_client.PdcClient` per
PMU, the checks of each CFG-2 (one IDCODE per connection, the channel convention), the
physical bounds of ``[limits]`` per report, one :class:`~voltsense.live.aligner.Aligner`.
Each 1-s row (``vm_pu.<bus>`` at the PMU buses, ``p_kw.<bus>``, ``q_kvar.<bus>`` at the
buses with a current phasor, ``ghi``, ``temp_air`` from the first PMU's analogs) is
committed to a crash-safe :class:`~voltsense.live.log.RunLog` every second; at the end the
whole log is written to the output Parquet file in the ``voltsense estimate`` input format
(a ``timestamp`` column, then the channels). ``kill -9`` loses at most the uncommitted
second; recording again with the same output appends to its log and rewrites the file.

**Identification probing** (:class:`ProbeSettings`): a real site's PV plants only excite
their buses when their output changes, so a recording of a steady day cannot tell their
coefficients. With probing, every ``period_s`` each plant is, with probability one half,
curtailed to a random share of its power (at most ``share`` below the last power measured
while it had no cap, so that steps never compound),
else released (no cap), through the site's own inverters (UDP, SunSpec) exactly as ``run``
sends setpoints; each setpoint has the site's validity and all are released at the end.
The cap in force is in the recording as ``p_cap_kw.<plant>`` (NaN: no cap). With
``q_depth`` (the default, :data:`~voltsense.estimation.defaults.DEFAULTS`
``.seed_probe_q_depth``), each four-quadrant plant (``q_control = true`` in its
``[[inverter]]``) also absorbs, with probability one half and drawn apart from the caps,
``q_depth`` of its reactive capability at that power (power factor and rating), else
q = 0: without it the seed sees the plant's Q move only through the sensor noise and learns
an attenuated Kq with too narrow an interval (docs/estimation.md, "Probing the seed's Q").
The reactive setpoint in force is ``q_set_kvar.<plant>``.

Nothing here imports :mod:`voltsense.simulation` or pandapower.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import os
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import asdict, dataclass
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np

from voltsense.actuation.base import (
    Actuator,
    RateLimitedLog,
    RoutingActuator,
    Setpoint,
    is_loopback_host,
)
from voltsense.actuation.simulated import reactive_capability
from voltsense.actuation.sunspec import SunSpecInverterClient
from voltsense.actuation.udp import SequenceCounter, UdpSetpointSender
from voltsense.errors import ConfigError, VoltsenseError
from voltsense.estimation.defaults import DEFAULTS
from voltsense.live.aligner import Aligner, MeasurementRow, PmuLayout
from voltsense.live.c37118 import ConfigFrame, DataFrame
from voltsense.live.channels import (
    ANALOG_GHI,
    ANALOG_TEMP_AIR,
    StreamLayout,
    check_stream_config,
    current_channel,
    site_layouts,
    voltage_channel,
)
from voltsense.live.log import RunLog, Severity
from voltsense.live.pdc_client import PdcClient, PdcEvent
from voltsense.live.plausibility import ReportScreen
from voltsense.live.site import SiteConfig

__all__ = ["ProbeSettings", "Recorder", "recording_columns"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class ProbeSettings:
    """Bounded, randomised curtailment steps for identification.

    Attributes
    ----------
    share : float
        Largest curtailment of a step, as a share of the plant's measured power (0, 0.5].
    period_s : int
        Seconds between steps (at UTC multiples), at least 2.
    seed : int
        Seed of the random steps (the same seed, the same steps).
    q_depth : float
        Reactive probes of the four-quadrant plants: the share of the reactive capability
        absorbed in a step [0, 1]; 0 = q stays 0.
    """

    share: float = 0.2
    period_s: int = 30
    seed: int = 0
    q_depth: float = DEFAULTS.seed_probe_q_depth

    def __post_init__(self) -> None:
        problems = []
        if not (isinstance(self.share, int | float) and 0.0 < self.share <= 0.5):
            problems.append(f"probe share={self.share!r}; allowed: a number in (0, 0.5]")
        if (
            isinstance(self.period_s, bool)
            or not isinstance(self.period_s, int)
            or self.period_s < 2
        ):
            problems.append(f"probe period_s={self.period_s!r}; allowed: an integer >= 2")
        if not (
            isinstance(self.q_depth, int | float)
            and not isinstance(self.q_depth, bool)
            and 0.0 <= self.q_depth <= 1.0
        ):
            problems.append(f"probe q_depth={self.q_depth!r}; allowed: a number in [0, 1]")
        if problems:
            raise ConfigError(problems, source="record")


def _reactive_ratings(site: SiteConfig) -> dict[str, tuple[float, float]]:
    """``(s_kva, pf_min)`` of each plant whose ``[[inverter]]`` says ``q_control = true``
    (``pf_min`` defaults to 0.9, as a scenario's ``[[pv]]``)."""
    out: dict[str, tuple[float, float]] = {}
    problems = []
    for i, inv in enumerate(site.inverters):
        keys = dict(inv.plant_keys)
        if keys.get("q_control") is not True:
            continue
        s_kva, pf_min = keys.get("s_kva"), keys.get("pf_min", 0.9)
        if isinstance(s_kva, bool) or not isinstance(s_kva, int | float) or not s_kva > 0:
            problems.append(
                f"inverter[{i}].s_kva: {s_kva!r}; reactive probes need the converter's rating "
                "(a number > 0 [kVA]), or record --probe-q-depth 0"
            )
            continue
        if isinstance(pf_min, bool) or not isinstance(pf_min, int | float) or not 0 < pf_min <= 1:
            problems.append(f"inverter[{i}].pf_min: {pf_min!r}; allowed: a number in (0, 1]")
            continue
        out[inv.plant] = (float(s_kva), float(pf_min))
    if problems:
        raise ConfigError(problems, source=site.source)
    return out


def recording_columns(layouts: tuple[StreamLayout, ...]) -> list[str]:
    """The columns of a recording, in order (after ``timestamp``)."""
    pmu_buses = [lay.bus for lay in layouts]
    inj = [b for lay in layouts for b in lay.current_buses]
    return [
        *(f"vm_pu.{b}" for b in pmu_buses),
        *(f"p_kw.{b}" for b in inj),
        *(f"q_kvar.{b}" for b in inj),
        "ghi",
        "temp_air",
    ]


class Recorder:
    """Record the PMUs of a model-less site.

    Parameters
    ----------
    site : SiteConfig
        A site whose ``[[pmu]]`` entries give ``base_kv``, ``voltage_buses`` and
        ``current_buses``.
    out : path-like
        The Parquet file written at the end.
    log_path : path-like, optional
        The crash-safe log of the recording (default: ``<out>.sqlite``).
    reduction : {"average", "decimate"}
        How the reports of a second become its row.
    wait_s : float
        How long after the end of a second late reports are waited for [s].
    probe : ProbeSettings, optional
        Curtailment steps through the site's inverters (see the module docstring).
    clock : callable
        Wall clock, integer ns since the Unix epoch.
    """

    def __init__(
        self,
        site: SiteConfig,
        out: str | os.PathLike[str],
        *,
        log_path: str | os.PathLike[str] | None = None,
        reduction: str = "average",
        wait_s: float = 0.5,
        probe: ProbeSettings | None = None,
        clock: Callable[[], int] = time.time_ns,
    ) -> None:
        self.site = site
        self.probe = probe
        self.out = Path(out)
        if self.out.suffix.lower() not in (".parquet", ".pq"):
            raise ConfigError(f"record --out {self.out}: allowed: a .parquet file")
        if self.out.is_dir():
            raise ConfigError(f"record --out {self.out} is a directory; allowed: a .parquet file")
        self.log_path = Path(log_path) if log_path is not None else Path(f"{self.out}.sqlite")
        self.clock = clock
        self.layouts, self._bases = site_layouts(site)
        self.aligner = Aligner(
            [
                PmuLayout(lay.idcode, lay.name, lay.voltage_channels, lay.current_channels)
                for lay in self.layouts
            ],
            reduction="decimate" if reduction == "decimate" else "average",
            wait_s=wait_s,
            clock=clock,
        )
        self.pmu_buses = tuple(lay.bus for lay in self.layouts)
        self.injection_buses = tuple(b for lay in self.layouts for b in lay.current_buses)
        vcols = {c: k for k, c in enumerate(self.aligner.voltage_columns)}
        icols = {c: k for k, c in enumerate(self.aligner.current_columns)}
        carrier = {b: lay for lay in self.layouts for b in lay.current_buses}
        self._vm_col = np.array(
            [vcols[f"{lay.name}.{voltage_channel(lay.bus)}"] for lay in self.layouts]
        )
        self._vm_base = np.array([self._bases[lay.bus] for lay in self.layouts])
        self._sv_col = np.array(
            [vcols[f"{carrier[b].name}.{voltage_channel(b)}"] for b in self.injection_buses],
            dtype=np.int64,
        )
        self._si_col = np.array(
            [icols[f"{carrier[b].name}.{current_channel(b)}"] for b in self.injection_buses],
            dtype=np.int64,
        )
        self.columns = recording_columns(self.layouts)
        self._plants = [inv.plant for inv in site.inverters]
        self._ratings: dict[str, tuple[float, float]] = {}
        if probe is not None:
            if not site.inverters:
                raise ConfigError("record --probe: the site file has no [[inverter]] to probe")
            unmeasured = [
                f"inverter[{i}].bus: {inv.bus!r} has no current phasor in the [[pmu]] entries "
                "(current_buses); probing needs the plant's measured power"
                for i, inv in enumerate(site.inverters)
                if inv.bus not in self.injection_buses
            ]
            if unmeasured:
                raise ConfigError(unmeasured, source=site.source)
            self.columns += [f"p_cap_kw.{plant}" for plant in self._plants]
            if probe.q_depth > 0:
                self._ratings = _reactive_ratings(site)
                self.columns += [f"q_set_kvar.{plant}" for plant in self._ratings]
        self._rng = np.random.default_rng(probe.seed if probe is not None else 0)
        # the reactive steps' own stream: the caps are those of a recording without them
        self._q_rng = np.random.default_rng([probe.seed if probe is not None else 0, 1])
        self._caps: dict[str, float] = dict.fromkeys(self._plants, math.inf)
        self._q_set: dict[str, float] = dict.fromkeys(self._plants, 0.0)
        self._q_probe_steps = 0
        self._last_p: dict[str, float] = {}
        self._actuator: RoutingActuator | None = None
        self._closers: list[Any] = []
        self._probe_steps = 0
        self._log: RunLog | None = None
        self._clients: list[PdcClient] = []
        self._checked: dict[int, tuple[ConfigFrame, str | None]] = {}
        self._screens: dict[int, ReportScreen] = {}
        self._rejects: Counter[str] = Counter()
        self._analogs: dict[int, list[dict[str, float]]] = {}
        self._warn = RateLimitedLog(log)
        self._rows = 0
        self._rows_complete = 0
        self._log_errors = 0
        self._exported = 0

    # -- ingestion (the same checks as run) ----------------------------------------------

    def _now(self) -> float:
        return self.clock() / 1e9

    def _event(
        self, severity: Severity, message: str, *, source: str, data: dict[str, Any] | None = None
    ) -> None:
        if self._log is not None:
            self._log.add_event(self._now(), severity, message, source=source, data=data)

    def _on_pdc_event(self, name: str, event: PdcEvent) -> None:
        severity: Severity = (
            "error"
            if event.kind == "crashed"
            else "warning"
            if event.kind in ("stale", "disconnected", "connect_failed", "refused")
            else "info"
        )
        self._event(
            severity,
            f"PMU {name} (IDCODE {event.idcode}): {event.kind} {event.detail}".strip(),
            source=f"pdc.{name}",
            data={"kind": event.kind, "idcode": event.idcode},
        )

    def _config_ok(self, index: int, config: ConfigFrame) -> bool:
        cached = self._checked.get(index)
        if cached is None or cached[0] is not config:
            lay = self.layouts[index]
            problem = check_stream_config(lay, config)
            self._checked[index] = (config, None if problem is None else problem[0])
            if problem is None:
                block = config.pmus[0]
                self._screens[index] = ReportScreen(
                    voltage_base_v=[self._bases[b] for b in lay.voltage_buses],
                    voltage_index=block.voltage_indices,
                    current_index=block.current_indices,
                    nominal_hz=float(block.nominal_frequency_hz),
                    limits=self.site.limits,
                )
            else:
                log.error("%s", problem[1])
                self._event("error", problem[1], source=f"pdc.{lay.name}")
            cached = self._checked[index]
        if cached[1] is None:
            return True
        self._rejects[cached[1]] += 1
        return False

    def _on_frame(self, index: int, frame: DataFrame, config: ConfigFrame) -> None:
        if not self._config_ok(index, config):
            return
        lay = self.layouts[index]
        sample = frame.pmus[0]
        problem = self._screens[index].problem(sample)
        if problem is not None:
            self._rejects["implausible"] += 1
            message = f"PMU {lay.name}: report rejected as implausible: {problem}"
            if self._warn.log(logging.ERROR, f"implausible-{index}", "%s", message):
                self._event("error", message, source=f"pdc.{lay.name}")
            return
        block = config.pmus[0]
        if lay.analogs and block.analogs and sample.stat.usable:
            values = {
                a.name: float(x)
                for a, x in zip(block.analogs, sample.analogs, strict=False)
                if a.name in lay.analogs
            }
            self._analogs.setdefault(frame.timestamp.soc, []).append(values)
            while len(self._analogs) > 120:
                del self._analogs[min(self._analogs)]
        for row in self.aligner.add(frame, config):
            self._row(row)

    def _weather(self, soc: int) -> tuple[float, float]:
        reports = self._analogs.pop(soc, [])
        for old in [s for s in self._analogs if s < soc]:
            del self._analogs[old]

        def mean(name: str) -> float:
            values = [r[name] for r in reports if math.isfinite(r.get(name, math.nan))]
            return float(np.mean(values)) if values else math.nan

        return mean(ANALOG_GHI), mean(ANALOG_TEMP_AIR)

    def _row(self, row: MeasurementRow) -> None:
        vm_pu = row.vm_v[self._vm_col] / self._vm_base
        v = row.vm_v[self._sv_col] * np.exp(1j * row.va_rad[self._sv_col])
        i = row.im_a[self._si_col] * np.exp(1j * row.ia_rad[self._si_col])
        s_kva = 3.0 * v * np.conj(i) / 1000.0
        ghi, temp_air = self._weather(row.soc)
        numbers = [*vm_pu, *s_kva.real, *s_kva.imag, ghi, temp_air]
        if self.probe is not None:
            numbers += [self._caps[plant] for plant in self._plants]  # inf: not stored
            numbers += [self._q_set[plant] for plant in self._ratings]
            free = {inv.bus for inv in self.site.inverters if self._caps[inv.plant] == math.inf}
            for b, p in zip(self.injection_buses, s_kva.real, strict=True):
                if math.isfinite(p) and b in free:
                    self._last_p[b] = float(p)  # the plant's power with no cap in force
        values = dict(zip(self.columns, numbers, strict=True))
        self._rows += 1
        if np.isfinite(vm_pu).all() and np.isfinite(s_kva).all():
            self._rows_complete += 1
        if self._log is not None:
            self._log.add_measurement_row(float(row.soc), {k: float(x) for k, x in values.items()})
            self._commit()

    def _commit(self) -> None:
        lg = self._log
        if lg is None:
            return
        try:
            lg.commit()
        except Exception as exc:
            self._log_errors += 1
            self._warn.log(
                logging.ERROR,
                "commit",
                "the recording log %s cannot be written (%s); retried every second",
                lg.path,
                exc,
            )

    # -- probing -----------------------------------------------------------------------

    async def _start_actuation(self) -> None:
        site, act = self.site, self.site.actuation
        routes: dict[str, Actuator] = {}
        udp = [inv for inv in site.inverters if inv.protocol == "udp"]
        if udp:
            assert site.key is not None  # load_site requires one for UDP
            sender = UdpSetpointSender(
                {inv.plant: (inv.host, inv.port) for inv in udp},
                key=site.key,
                sender_id=act.sender_id,
                ack=act.ack,
                timeout_s=act.timeout_s,
                retries=act.retries,
                validity_s=act.validity_s,
                sequence=SequenceCounter(self.log_path.with_name(self.log_path.name + ".seq")),
                clock=self.clock,
            )
            local = "127.0.0.1" if all(is_loopback_host(i.host) for i in udp) else "0.0.0.0"
            await sender.start(local)
            self._closers.append(sender)
            routes.update({inv.plant: sender for inv in udp})
        for inv in site.inverters:
            if inv.protocol == "sunspec":
                client = SunSpecInverterClient(
                    inv.host,
                    inv.port,
                    plant=inv.plant,
                    unit_id=inv.unit_id or 1,
                    timeout_s=act.timeout_s,
                    retries=act.retries,
                    reactive=inv.plant in self._ratings,
                    clock=lambda: self.clock() / 1e9,
                )
                self._closers.append(client)
                routes[inv.plant] = client
        self._actuator = RoutingActuator(routes)

    def _send(self, caps: dict[str, float], *, source: str) -> None:
        assert self._actuator is not None
        valid_until = self._now() + self.site.actuation.validity_s
        setpoints = [
            Setpoint(plant, cap, self._q_set[plant], valid_until=valid_until)
            for plant, cap in caps.items()
        ]
        try:
            self._actuator.send(setpoints)
        except Exception as exc:  # never let actuation stop the recording
            log.exception("sending probe setpoints failed")
            self._event("error", f"sending probe setpoints failed: {exc}", source="probe")
        if self._log is not None:
            self._log.add_setpoints(self._now(), setpoints, source=source)

    def _step(self) -> None:
        """One probing step: each plant capped at most ``share`` below its last measured
        power without a cap (so steps never compound), or released."""
        assert self.probe is not None
        caps = {}
        by_plant = {inv.plant: inv.bus for inv in self.site.inverters}
        for plant in self._plants:
            p = self._last_p.get(by_plant[plant], math.nan)
            if math.isfinite(p) and p > 0.0 and self._rng.random() < 0.5:
                caps[plant] = p * (1.0 - self.probe.share * float(self._rng.random()))
            else:
                caps[plant] = math.inf
        self._caps = caps
        for plant, (s_kva, pf_min) in self._ratings.items():
            p = min(caps[plant], self._last_p.get(by_plant[plant], math.nan))
            q = 0.0
            if math.isfinite(p) and p > 0.0 and self._q_rng.random() < 0.5:
                cap = reactive_capability(min(p, s_kva), s_kva=s_kva, pf_min=pf_min, q_capable=True)
                q = -self.probe.q_depth * float(cap)
                self._q_probe_steps += 1
            self._q_set[plant] = q
        self._probe_steps += 1
        self._send(caps, source="probe")

    async def _probing(self) -> None:
        assert self.probe is not None
        period = self.probe.period_s
        while True:
            now = self._now()
            await asyncio.sleep(period - now % period)
            try:
                self._step()
            except Exception:
                log.exception("probe step failed")

    async def _housekeeping(self) -> None:
        while True:
            await asyncio.sleep(0.1)
            try:
                for row in self.aligner.poll():
                    self._row(row)
                self._commit()
            except Exception:
                log.exception("recorder housekeeping failed")

    # -- lifecycle -----------------------------------------------------------------------

    async def run(
        self,
        *,
        duration_s: float | None = None,
        stop: asyncio.Event | None = None,
        on_ready: Callable[[Recorder], None] | None = None,
    ) -> dict[str, Any]:
        """Record until ``duration_s`` passed or ``stop`` is set; write the output file and
        return the counters."""
        stop = stop if stop is not None else asyncio.Event()
        lg = RunLog(self.log_path, synchronous=self.site.log_synchronous, clock=self.clock)
        self._log = lg
        task: asyncio.Task[None] | None = None
        probing: asyncio.Task[None] | None = None
        try:
            self._event(
                "info",
                f"record started: {len(self.site.pmus)} PMUs, output {self.out}",
                source="record",
            )
            self._commit()
            for k, (entry, lay) in enumerate(zip(self.site.pmus, self.layouts, strict=True)):
                client = PdcClient(
                    host=entry.host,
                    port=entry.port,
                    idcode=entry.idcode,
                    on_frame=partial(self._on_frame, k),
                    on_event=partial(self._on_pdc_event, lay.name),
                    backoff_max_s=5.0,
                    clock=self.clock,
                )
                await client.start()
                self._clients.append(client)
            task = asyncio.create_task(self._housekeeping(), name="record-housekeeping")
            if self.probe is not None:
                await self._start_actuation()
                probing = asyncio.create_task(self._probing(), name="record-probing")
            if on_ready is not None:
                on_ready(self)
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(stop.wait(), duration_s)
        finally:
            for t in (task, probing):
                if t is not None:
                    t.cancel()
                    with contextlib.suppress(asyncio.CancelledError, Exception):
                        await t
            if self._actuator is not None:  # release every plant, then wait for the acks
                self._caps = dict.fromkeys(self._plants, math.inf)
                self._q_set = dict.fromkeys(self._plants, 0.0)
                self._send(self._caps, source="release")
                waits = [a.drain() for a in self._closers]
                with contextlib.suppress(TimeoutError, Exception):
                    await asyncio.wait_for(asyncio.gather(*waits), 2.0)
                for closer in self._closers:
                    with contextlib.suppress(Exception):
                        await closer.close()
            for client in self._clients:
                with contextlib.suppress(Exception):
                    await client.stop()
            for row in self.aligner.flush():
                self._row(row)
            self._event("info", "record stopped", source="record", data=self.counters)
            self._commit()
            try:
                self._export(lg)
            finally:
                try:
                    lg.close()
                except Exception as exc:
                    self._log_errors += 1
                    log.error("the recording log %s could not be closed: %s", lg.path, exc)
        return self.counters

    def _export(self, lg: RunLog) -> None:
        """Write every committed row of the log to the output file (atomically)."""
        meas = lg.measurements()
        frame = meas.reindex(columns=self.columns)
        frame.index.name = "timestamp"
        table = frame.reset_index()
        tmp = self.out.with_name(self.out.name + ".tmp")
        try:
            self.out.parent.mkdir(parents=True, exist_ok=True)
            table.to_parquet(tmp, index=False)
            os.replace(tmp, self.out)
        except OSError as exc:
            with contextlib.suppress(OSError):
                tmp.unlink()
            raise VoltsenseError(
                f"record --out {self.out}: cannot write it ({exc.strerror or exc}); the rows "
                f"are in {lg.path}"
            ) from None
        self._exported = len(table)

    @property
    def counters(self) -> dict[str, Any]:
        """JSON-ready counters of this recording."""
        pdc = [c.counters for c in self._clients]
        rejected: dict[str, int] = dict(self._rejects)
        for c in pdc:
            for reason, n in c.rejected.items():
                rejected[reason] = rejected.get(reason, 0) + n
        al = asdict(self.aligner.counters)
        act = self._actuator.counters if self._actuator is not None else {}
        return {
            "frames_received": sum(c.frames_received for c in pdc),
            "frames_rejected": sum(c.frames_rejected for c in pdc) + sum(self._rejects.values()),
            "rejected": rejected,
            "reconnects": sum(c.reconnects for c in pdc),
            "connect_failures": sum(c.connect_failures for c in pdc),
            "connections_refused": sum(c.connections_refused for c in pdc),
            "stale_events": sum(c.stale_events for c in pdc),
            "rows": self._rows,
            "rows_complete": self._rows_complete,
            "rows_written": self._exported,
            "reports_late": al["late_dropped"],
            "reports_duplicate": al["duplicates"],
            "reports_out_of_window": al["out_of_window"],
            "probe_steps": self._probe_steps,
            "q_probe_steps": self._q_probe_steps,
            "setpoints_sent": int(act.get("setpoints_sent", 0)),
            "setpoints_acked": int(act.get("setpoints_acked", 0)),
            "setpoints_failed": int(act.get("setpoints_failed", 0)),
            "log_errors": self._log_errors,
            "out": str(self.out),
            "log": str(self.log_path),
        }
