"""The grid emulator: the scenario's twin in real time, exposed as the real site would be.

:class:`Emulator` runs the twin of a prepared scenario on the wall clock (see
:class:`~voltsense.live.clock.TwinClock`): every UTC second shows one second of the scenario
day. At each second it delivers the controllable plants' power from the setpoints in force
(:class:`~voltsense.actuation.simulated.SimulatedActuator`, fed by the inverter endpoints),
solves the power flow and keeps the true state. The site's endpoints see it as hardware:

* one C37.118.2 PMU server per ``[[pmu]]`` (:class:`~voltsense.live.pmu_server.PmuServer`),
  streaming the voltage phasor of its bus and the current phasors of its injections (the
  channel convention of :mod:`voltsense.live.channels`), with the scenario's transducer
  errors drawn for every report (:class:`~voltsense.measurement.sensors.SensorModel` with
  per-report noise, so that the 1-s mean of the reports has the statistics the simulation
  uses); the first PMU also carries the meteo box (``GHI``, ``TEMP_AIR``) and the twin's
  second of the day (``TWIN_S``) as analog channels;
* one inverter endpoint per ``[[inverter]]``: an authenticated UDP
  :class:`~voltsense.actuation.udp.SetpointReceiver` or a SunSpec Modbus
  :class:`~voltsense.actuation.sunspec.SunSpecServer` (whose model 103 shows what the plant
  delivers); accepted setpoints apply from the next second. A SunSpec inverter also applies
  the volt-watt and volt-var curves written to it (models 132, 126; the local safety net,
  :class:`~voltsense.actuation.sunspec_curves.WrittenCurves`) on the twin's voltage at its
  bus: each second is settled to the steady state of curves and grid
  (:func:`~voltsense.control.safety_net.settle`), and the curves only lower what the
  setpoints in force allow.

Counters (:attr:`Emulator.counters`) are JSON-ready: ``frames_sent``,
``setpoints_accepted``, ``setpoints_rejected`` and more.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import logging
import math
import time
from collections import Counter, deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from functools import partial
from typing import Any

import numpy as np
import pandas as pd
from numpy.typing import NDArray

from voltsense.actuation.base import Setpoint
from voltsense.actuation.simulated import (
    DeliveredInjection,
    PlantCapability,
    SimulatedActuator,
    deliver_injection,
)
from voltsense.actuation.sunspec import InverterRating, SunSpecServer
from voltsense.actuation.sunspec_curves import WrittenCurves
from voltsense.actuation.udp import SetpointReceiver
from voltsense.control.safety_net import settle
from voltsense.errors import ConfigError, VoltsenseError
from voltsense.grid.network import Network
from voltsense.live.c37118 import AnalogChannel, ConfigFrame, PhasorSample
from voltsense.live.channels import (
    ANALOG_GHI,
    ANALOG_TEMP_AIR,
    ANALOG_TWIN_S,
    WEATHER_ANALOGS,
    StreamLayout,
)
from voltsense.live.clock import TwinClock
from voltsense.live.pmu_server import PmuServer, pmu_config
from voltsense.live.site import SiteConfig, check_site_against
from voltsense.measurement.sensors import SensorModel
from voltsense.scenario.day import with_pv
from voltsense.simulation.engine import Prepared

__all__ = [
    "Emulator",
    "TwinState",
    "check_site_channels",
    "phase_voltage_base_v",
    "stream_layouts",
]

log = logging.getLogger(__name__)

FloatArray = NDArray[np.float64]
ComplexArray = NDArray[np.complex128]

_NS = 1_000_000_000


MAX_CHANNEL_NAME = 16  # CHNAM is 16 bytes


def phase_voltage_base_v(network: Network, bus: str) -> float:
    """Phase-to-neutral base voltage of ``bus`` [V]: ``vn_kv · 1000 / sqrt(3)``."""
    return float(network.vn_kv[network.index(bus)]) * 1000.0 / math.sqrt(3.0)


def _hops(network: Network, source: str) -> dict[str, int]:
    """Lines between ``source`` and every bus (breadth-first on the admittance matrix)."""
    y = network.ybus.tocsr()
    names = network.bus_names
    start = network.index(source)
    dist = {int(start): 0}
    queue = deque([int(start)])
    while queue:
        k = queue.popleft()
        for j in y.indices[y.indptr[k] : y.indptr[k + 1]]:
            j = int(j)
            if j not in dist and j != k and y[k, j] != 0:
                dist[j] = dist[k] + 1
                queue.append(j)
    return {names[k]: d for k, d in dist.items()}


def stream_layouts(
    site: SiteConfig, *, network: Network, injection_buses: Sequence[str]
) -> tuple[StreamLayout, ...]:
    """The channels of every ``[[pmu]]`` of ``site`` (see the module docstring).

    Parameters
    ----------
    site : SiteConfig
        The validated site.
    network : Network
        The scenario's network (for the distances to injection buses without a PMU).
    injection_buses : sequence of str
        The scenario's power-measured buses.

    Raises
    ------
    ConfigError
        A channel name longer than 16 characters, or an injection bus that no PMU can reach.
    """
    pmu_bus = [m.bus for m in site.pmus]
    extra: dict[int, list[str]] = {k: [] for k in range(len(site.pmus))}
    problems: list[str] = []
    for bus in injection_buses:
        if bus in pmu_bus:
            continue
        hops = _hops(network, bus)
        reach = [(hops[b], k) for k, b in enumerate(pmu_bus) if b in hops]
        if not reach:
            problems.append(f"injection bus {bus!r}: no [[pmu]] is connected to it")
            continue
        extra[min(reach)[1]].append(bus)
    out = []
    inj = set(injection_buses)
    for k, m in enumerate(site.pmus):
        v_buses = (m.bus, *extra[k])
        i_buses = ((m.bus,) if m.bus in inj else ()) + tuple(extra[k])
        layout = StreamLayout(
            name=m.name,
            bus=m.bus,
            idcode=m.idcode,
            voltage_buses=v_buses,
            current_buses=i_buses,
            analogs=WEATHER_ANALOGS if k == 0 else (),
        )
        for ch in (*layout.voltage_channels, *layout.current_channels):
            if len(ch) > MAX_CHANNEL_NAME:
                problems.append(
                    f"pmu[{k}] ({m.name}): channel name {ch!r} is longer than "
                    f"{MAX_CHANNEL_NAME} characters (bus names up to "
                    f"{MAX_CHANNEL_NAME - 2} characters)"
                )
        out.append(layout)
    if problems:
        raise ConfigError(problems, source=site.source)
    return tuple(out)


def check_site_channels(
    site: SiteConfig, layouts: Sequence[StreamLayout], network: Network
) -> None:
    """The channels and base voltages a site file gives ``run`` must be what the emulator
    streams: else ``run`` would refuse every frame (``channel_mismatch``) or scale |V|
    wrongly.

    Raises
    ------
    ConfigError
        Naming every ``[[pmu]]`` key that disagrees with the network, and what it must be.
    """
    problems = []
    for k, (m, lay) in enumerate(zip(site.pmus, layouts, strict=True)):
        where = f"pmu[{k}]"
        if m.voltage_buses is not None and (
            tuple(m.voltage_buses) != lay.voltage_buses
            or tuple(m.current_buses or ()) != lay.current_buses
        ):
            problems.append(
                f"{where}.voltage_buses, {where}.current_buses: {list(m.voltage_buses)}, "
                f"{list(m.current_buses or ())}; the network makes {m.name} stream "
                f"{list(lay.voltage_buses)}, {list(lay.current_buses)}; allowed: those"
            )
        if m.base_kv is not None:
            for bus in lay.voltage_buses:
                vn_kv = float(network.vn_kv[network.index(bus)])
                if not math.isclose(m.base_kv, vn_kv, rel_tol=1e-6):
                    problems.append(
                        f"{where}.base_kv: {m.base_kv:g} kV, but bus {bus} is at {vn_kv:g} kV "
                        f"in the network; allowed: {vn_kv:g}"
                    )
    if problems:
        raise ConfigError(problems, source=site.source)


def time_base_for(rate: int) -> int:
    """A TIME_BASE in which every report of ``rate`` frames/s falls on a whole FRACSEC:
    10⁶ (µs) when it divides, else 1.2·10⁶, a multiple of every 60-Hz rate (12, 15, 30,
    60, 120). Every rate a site file accepts (``PMU_RATES``) gets one."""
    return 1_000_000 if 1_000_000 % rate == 0 else 1_200_000


@dataclass(frozen=True)
class TwinState:
    """The twin's true state during one UTC second.

    Attributes
    ----------
    soc : int
        The UTC second [s, Unix time].
    position : int
        Position in the scenario window.
    vm_pu, va_degree : array (n_bus,)
        Voltage magnitude [pu] and angle [°] at every bus.
    p_kw, q_kvar : array (n_bus,)
        Net injections at every bus, PV included, generator sign [kW], [kvar].
    p_pv_kw, q_pv_kvar : array (n_pv,)
        What the controllable plants deliver [kW], [kvar].
    p_mpp_kw : array (n_pv,)
        What they could deliver [kW].
    ghi, temp_air : float
        Measured weather of the second (meteo-box errors included) [W/m²], [°C].
    """

    soc: int
    position: int
    vm_pu: FloatArray
    va_degree: FloatArray
    p_kw: FloatArray
    q_kvar: FloatArray
    p_pv_kw: FloatArray
    q_pv_kvar: FloatArray
    p_mpp_kw: FloatArray
    ghi: float
    temp_air: float


@dataclass(frozen=True)
class _Report:
    """Measured phasors of one reporting instant (all buses at once)."""

    voltage_v: ComplexArray  # per sensor voltage bus
    current_a: ComplexArray  # per injection bus


class Emulator:
    """The scenario's twin behind the site's PMUs and inverter endpoints.

    Parameters
    ----------
    prep : Prepared
        The prepared scenario (:func:`voltsense.simulation.engine.prepare`).
    site : SiteConfig
        Which PMUs and inverters to expose, and where.
    start_s : int
        Second of the scenario day (UTC) the twin shows when it starts; must lie in the
        scenario's ``[time]`` window.
    speed : float
        Scenario seconds per wall-clock second (protocols keep real time).
    nominal_frequency_hz : {50, 60}
        FNOM of the PMU streams (the twin has no frequency dynamics: FREQ is nominal).
    clock : callable
        Wall clock in integer ns since the Unix epoch.
    """

    def __init__(
        self,
        prep: Prepared,
        site: SiteConfig,
        *,
        start_s: int = 43200,
        speed: float = 1.0,
        nominal_frequency_hz: int = 50,
        clock: Callable[[], int] = time.time_ns,
    ) -> None:
        if nominal_frequency_hz not in (50, 60):
            raise ConfigError(
                f"nominal_frequency_hz={nominal_frequency_hz!r}; allowed: 50, 60", source="emulate"
            )
        self.prep = prep
        self.site = site
        self.clock = clock
        self.nominal_frequency_hz = nominal_frequency_hz
        network = prep.network
        check_site_against(
            site,
            bus_names=network.bus_names,
            controllable_plants=[p.name for p in prep.plants],
            pmu_buses=prep.pmu_buses,
        )
        self.layouts: tuple[StreamLayout, ...] = stream_layouts(
            site, network=network, injection_buses=prep.injection_buses
        )
        check_site_channels(site, self.layouts, network)
        day = prep.inputs.day
        sc = prep.scenario
        self.twin_clock = TwinClock.starting_at(
            start_s,
            anchor_soc=clock() // _NS,
            window_start_s=sc.time.start_s,
            n_steps=day.n_steps,
            speed=speed,
        )
        # Voltage sensors: the scenario's PMU buses first (so the transducer biases are the
        # simulation's), then the site's other PMU buses, then injection-only buses.
        streamed = [b for lay in self.layouts for b in lay.voltage_buses]
        v_buses = list(prep.pmu_buses)
        v_buses += [b for b in dict.fromkeys(streamed) if b not in v_buses]
        self._v_buses = tuple(v_buses)
        m = sc.measurement
        per_report = dataclasses.replace(
            m,
            reporting="decimate",
            dropout_mean_s=max(m.dropout_mean_s * m.report_rate_hz, 1.0),
        )
        self.sensors = SensorModel(
            bus_names=network.bus_names,
            pmu_buses=self._v_buses,
            injection_buses=prep.injection_buses,
            settings=per_report,
            seed=sc.seed,
            key=day.date.isoformat(),
        )
        self._v_pos = {b: k for k, b in enumerate(self._v_buses)}
        self._i_pos = {b: k for k, b in enumerate(prep.injection_buses)}
        self._v_base = np.array([phase_voltage_base_v(network, b) for b in self._v_buses])
        inj_v = [self._v_pos[b] for b in prep.injection_buses]
        self._inj_v = np.array(inj_v, dtype=np.int64)
        self.actuator = SimulatedActuator(
            [
                PlantCapability(plant=p.name, s_kva=p.s_kva, pf_min=p.pf_min, q_capable=p.q_control)
                for p in prep.plants
            ]
        )
        self._plant_bus = network.index([p.bus for p in prep.plants])
        self._states: dict[int, TwinState] = {}
        self._last_state: TwinState | None = None
        self._reports: dict[int, _Report] = {}
        self._pmus: list[PmuServer] = []
        self._receivers: list[SetpointReceiver] = []
        self._sunspec: dict[str, SunSpecServer] = {}
        self._ticker: asyncio.Task[None] | None = None
        self._n: Counter[str] = Counter()
        self._started_ns = clock()

    def sun_time(self, soc: int) -> float:
        """UTC seconds of the twin's sun at UTC second ``soc``: the scenario day's date at
        the second of day the twin shows (:class:`~voltsense.live.clock.TwinClock`).

        ``run`` has no twin: a test that drives it against the emulator passes this as the
        runner's ``sun_clock``, so that its PV model sees the twin's sun (at any
        ``speed``), never the ``TWIN_S`` channel.
        """
        date = self.prep.inputs.day.date
        midnight = pd.Timestamp(date.isoformat(), tz="UTC").value // _NS
        return float(midnight + self.twin_clock.second_of_day(soc))

    # -- the twin ------------------------------------------------------------------------

    def state(self, soc: int) -> TwinState:
        """The true state during UTC second ``soc`` (solved on first use, then cached).

        The setpoints in force when the second is first asked for apply to all of it.
        """
        cached = self._states.get(soc)
        if cached is not None:
            return cached
        prep = self.prep
        day = prep.inputs.day
        pos = self.twin_clock.position(soc)
        p_mpp = np.asarray(day.p_mpp_kw[pos], dtype=float)
        delivered = self.actuator.deliver(p_mpp, now=float(soc))
        p, q = with_pv(
            day.p_kw[pos],
            day.q_kvar[pos],
            p_pv_kw=delivered.p_kw,
            q_pv_kvar=delivered.q_kvar,
            bus_index=prep.inputs.plant_bus_index,
        )
        weather = self.sensors.measure_weather(day.ghi[pos : pos + 1], day.temp_air[pos : pos + 1])
        try:
            res = prep.network.power_flow(p, q, vm_slack_pu=float(day.vm_slack_pu[pos]))
            ok = bool(np.all(res.converged))
            if ok:
                res, delivered, p, q = self._under_curves(soc, pos, res, delivered, p, q)
        except VoltsenseError as exc:
            log.warning("twin power flow at position %d failed: %s", pos, exc)
            ok = False
        if ok:
            self._n["twin_seconds"] += 1
            state = TwinState(
                soc=soc,
                position=pos,
                vm_pu=np.asarray(res.vm_pu, dtype=float),
                va_degree=np.asarray(res.va_degree, dtype=float),
                p_kw=p,
                q_kvar=q,
                p_pv_kw=np.asarray(delivered.p_kw, dtype=float),
                q_pv_kvar=np.asarray(delivered.q_kvar, dtype=float),
                p_mpp_kw=p_mpp,
                ghi=float(weather.ghi[0]),
                temp_air=float(weather.temp_air[0]),
            )
        else:
            self._n["power_flow_failures"] += 1
            if self._last_state is None:
                raise VoltsenseError(f"the twin's first power flow (position {pos}) failed")
            state = dataclasses.replace(self._last_state, soc=soc, position=pos)
        self._last_state = state
        self._states[soc] = state
        for old in [s for s in self._states if s < soc - 4]:
            del self._states[old]
        return state

    def written_curves(self) -> WrittenCurves | None:
        """The curves the SunSpec inverters have enabled, per plant (None: none at all)."""
        plants = self.prep.plants
        curves = [self._sunspec[p.name].curves if p.name in self._sunspec else {} for p in plants]
        if not any(curves):
            return None
        return WrittenCurves(
            volt_watt=[c.get(132) for c in curves],
            volt_var=[c.get(126) for c in curves],
            s_kva=[p.s_kva for p in plants],
            q_max_kvar=[
                InverterRating(s_kva=p.s_kva, pf_min=p.pf_min, q_capable=p.q_control).q_max_kvar
                for p in plants
            ],
            q_capable=[p.q_control for p in plants],
        )

    def _under_curves(
        self,
        soc: int,
        pos: int,
        res: Any,
        delivered: DeliveredInjection,
        p: FloatArray,
        q: FloatArray,
    ) -> tuple[Any, DeliveredInjection, FloatArray, FloatArray]:
        """The second's steady state under the written curves, if a plant's voltage reaches
        one (else everything as it was); counted in ``safety_net_seconds``."""
        net = self.written_curves()
        if net is None:
            return res, delivered, p, q
        prep, day = self.prep, self.prep.inputs.day
        vm_plants = np.asarray(res.vm_pu, dtype=float)[self._plant_bus]
        if not net.acts(vm_plants[None, :])[0]:
            return res, delivered, p, q
        caps = self.actuator.setpoints(now=float(soc))
        p_mpp = np.asarray(day.p_mpp_kw[pos], dtype=float)
        plants = prep.plants
        vm_slack = float(day.vm_slack_pu[pos])

        def totals(pv_p: FloatArray, pv_q: FloatArray) -> tuple[FloatArray, FloatArray]:
            return with_pv(
                day.p_kw[pos],
                day.q_kvar[pos],
                p_pv_kw=pv_p,
                q_pv_kvar=pv_q,
                bus_index=prep.inputs.plant_bus_index,
            )

        def solve(pv_p: FloatArray, pv_q: FloatArray) -> FloatArray:
            p_tot, q_tot = totals(pv_p[0], pv_q[0])
            r = prep.network.power_flow(p_tot, q_tot, vm_slack_pu=vm_slack)
            return np.atleast_2d(np.asarray(r.vm_pu, dtype=float))[:, self._plant_bus]

        def deliver(cap: FloatArray, q_cap: FloatArray) -> tuple[FloatArray, FloatArray]:
            out = deliver_injection(
                cap,
                q_cap,
                p_mpp[None, :],
                s_kva=np.array([x.s_kva for x in plants]),
                pf_min=np.array([x.pf_min for x in plants]),
                q_capable=np.array([x.q_control for x in plants]),
            )
            return out.p_kw, out.q_kvar

        settled = settle(net, solve, deliver, caps.p_kw[None, :], caps.q_kvar[None, :], p_mpp)
        if not settled.converged:
            self._n["safety_net_unsettled_seconds"] += 1
        pv_p, pv_q = settled.p_kw[0], settled.q_kvar[0]
        if np.any(pv_p < delivered.p_kw - 1e-9) or np.any(pv_q < delivered.q_kvar - 1e-9):
            self._n["safety_net_seconds"] += 1
        p_tot, q_tot = totals(pv_p, pv_q)
        res = prep.network.power_flow(p_tot, q_tot, vm_slack_pu=vm_slack)
        return res, DeliveredInjection(p_kw=pv_p, q_kvar=pv_q), p_tot, q_tot

    def _report(self, t_ns: int) -> _Report:
        """Measured phasors at reporting instant ``t_ns`` (drawn once, shared by the PMUs)."""
        cached = self._reports.get(t_ns)
        if cached is not None:
            return cached
        st = self.state(t_ns // _NS)
        meas = self.sensors.measure(st.vm_pu, st.va_degree, st.p_kw, st.q_kvar)
        v = meas.vm_pu * self._v_base * np.exp(1j * np.radians(meas.va_degree))
        s_kva = meas.p_kw + 1j * meas.q_kvar
        with np.errstate(invalid="ignore", divide="ignore"):
            i = np.conj(s_kva * 1000.0 / 3.0 / v[self._inj_v])
        report = _Report(voltage_v=v, current_a=i)
        self._reports[t_ns] = report
        self._n["reports_drawn"] += 1
        if len(self._reports) > 256:
            for old in sorted(self._reports)[:128]:
                del self._reports[old]
        return report

    def sample(self, index: int, timestamp: pd.Timestamp) -> PhasorSample:
        """The data-frame block of PMU ``index`` (site order) at ``timestamp`` (UTC)."""
        t_ns = int(timestamp.value)
        layout = self.layouts[index]
        rep = self._report(t_ns)
        phasors = [complex(rep.voltage_v[self._v_pos[b]]) for b in layout.voltage_buses]
        phasors += [complex(rep.current_a[self._i_pos[b]]) for b in layout.current_buses]
        analogs: tuple[float, ...] = ()
        if layout.analogs:
            st = self.state(t_ns // _NS)
            values = {
                ANALOG_GHI: st.ghi,
                ANALOG_TEMP_AIR: st.temp_air,
                ANALOG_TWIN_S: float(self.prep.scenario.time.start_s + st.position),
            }
            analogs = tuple(values[name] for name in layout.analogs)
        return PhasorSample(tuple(phasors), float(self.nominal_frequency_hz), analogs=analogs)

    def _apply(self, endpoint: str, setpoint: Setpoint) -> None:
        """An endpoint accepted ``setpoint``: the twin applies it from the next second."""
        self.actuator.send([setpoint])
        log.info("%s: setpoint %s applied to the twin", endpoint, setpoint)

    # -- lifecycle -----------------------------------------------------------------------

    def _pmu_config(self, layout: StreamLayout, rate: int) -> ConfigFrame:
        cfg = pmu_config(
            idcode=layout.idcode,
            station_name=layout.name,
            voltage_channels=layout.voltage_channels,
            current_channels=layout.current_channels,
            nominal_frequency_hz=50 if self.nominal_frequency_hz == 50 else 60,
            data_rate=rate,
            time_base=time_base_for(rate),
        )
        if not layout.analogs:
            return cfg
        block = dataclasses.replace(
            cfg.pmus[0], analogs=tuple(AnalogChannel(name, kind=1) for name in layout.analogs)
        )
        return dataclasses.replace(cfg, pmus=(block,))

    async def start(self) -> None:
        """Solve the first second and open every endpoint (returns once all listen).

        Raises
        ------
        VoltsenseError
            If an address cannot be bound (named in the message).
        """
        self.state(self.clock() // _NS)
        site = self.site
        try:
            for k, (entry, layout) in enumerate(zip(site.pmus, self.layouts, strict=True)):
                server = PmuServer(
                    config=self._pmu_config(layout, entry.rate),
                    source=partial(self.sample, k),
                    host=entry.host,
                    port=entry.port,
                    header_text=f"voltsense emulator: {entry.name} at {entry.bus}",
                    clock=self.clock,
                )
                await self._bind(
                    server.start(), f"pmu {entry.name}", entry.host, entry.port, f"pmu[{k}].port"
                )
                self._pmus.append(server)
            plants = {p.name: p for p in self.prep.plants}
            for i, inv in enumerate(site.inverters):
                where = f"inverter {inv.name} ({inv.protocol})"
                if inv.protocol == "udp":
                    assert site.key is not None  # load_site requires one for UDP
                    receiver = SetpointReceiver(
                        key=site.key,
                        plants={inv.plant},
                        on_setpoint=partial(self._apply, inv.name),
                        max_age_s=site.actuation.max_age_s,
                        max_future_s=site.actuation.max_future_s,
                        clock=self.clock,
                    )
                    await self._bind(
                        receiver.start(
                            inv.host, inv.port, allow_non_loopback=site.allow_non_loopback
                        ),
                        where,
                        inv.host,
                        inv.port,
                        f"inverter[{i}].port",
                    )
                    self._receivers.append(receiver)
                else:
                    plant = plants[inv.plant]
                    server_ss = SunSpecServer(
                        plant=inv.plant,
                        rating=InverterRating(
                            s_kva=plant.s_kva, pf_min=plant.pf_min, q_capable=plant.q_control
                        ),
                        on_setpoint=partial(self._apply, inv.name),
                        unit_id=inv.unit_id or 1,
                        clock=lambda: self.clock() / 1e9,
                    )
                    await self._bind(
                        server_ss.start(
                            inv.host, inv.port, allow_non_loopback=site.allow_non_loopback
                        ),
                        where,
                        inv.host,
                        inv.port,
                        f"inverter[{i}].port",
                    )
                    self._sunspec[inv.plant] = server_ss
        except BaseException:
            await self.stop()
            raise
        self._ticker = asyncio.create_task(self._tick(), name="emulator-twin")

    @staticmethod
    async def _bind(start: Any, where: str, host: str, port: int, key: str) -> None:
        try:
            await start
        except (OSError, RuntimeError) as exc:  # pymodbus says RuntimeError
            hint = (
                " (it lies in Linux's ephemeral range 32768-60999, where any client's "
                "connection can take it: prefer a port below 32768)"
                if 32768 <= port <= 60999
                else ""
            )
            raise VoltsenseError(
                f"{where}: cannot listen on {host}:{port}: {exc}; change {key} in the site "
                f"file{hint}"
            ) from None

    async def _tick(self) -> None:
        """Advance the twin every second and refresh the inverters' measurements."""
        names = [p.name for p in self.prep.plants]
        while True:
            now = self.clock()
            await asyncio.sleep((_NS - now % _NS) / 1e9 + 0.001)
            try:
                st = self.state(self.clock() // _NS)
                for j, name in enumerate(names):
                    server = self._sunspec.get(name)
                    if server is not None:
                        server.update_measurements(
                            p_kw=float(st.p_pv_kw[j]),
                            q_kvar=float(st.q_pv_kvar[j]),
                            vm_pu=float(st.vm_pu[self._plant_bus[j]]),
                            f_hz=float(self.nominal_frequency_hz),
                        )
            except Exception:  # the twin must keep running; counted and logged
                self._n["tick_errors"] += 1
                log.exception("emulator tick failed")

    async def stop(self) -> None:
        """Close every endpoint."""
        if self._ticker is not None:
            self._ticker.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._ticker
            self._ticker = None
        for pmu in self._pmus:
            with contextlib.suppress(Exception):
                await pmu.stop()
        for receiver in self._receivers:
            await receiver.close()
        for server in self._sunspec.values():
            with contextlib.suppress(Exception):
                await server.close()

    async def __aenter__(self) -> Emulator:
        await self.start()
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.stop()

    # -- counters ------------------------------------------------------------------------

    @property
    def counters(self) -> dict[str, Any]:
        """JSON-ready counters of the PMUs, the inverter endpoints and the twin."""
        out: dict[str, Any] = {}
        pmu: Counter[str] = Counter()
        for server in self._pmus:
            c = dataclasses.asdict(server.counters)
            pmu.update({k: int(v) for k, v in c.items()})
        out["frames_sent"] = pmu["frames_sent"]
        for key in (
            "commands_received",
            "commands_rejected",
            "bytes_discarded",
            "source_errors",
            "ticks_missed",
            "clients_dropped",
        ):
            out[key] = pmu[key]
        out["pmu_connections"] = pmu["connections"]
        out["pmu_clients"] = pmu["clients"]
        endpoint: Counter[str] = Counter()
        for counters in [r.counters for r in self._receivers] + [
            s.counters for s in self._sunspec.values()
        ]:
            endpoint.update(counters)
        out["setpoints_accepted"] = endpoint["setpoints_accepted"]
        out["setpoints_rejected"] = endpoint["setpoints_rejected"]
        out["rejected"] = {
            k.removeprefix("rejected_"): v
            for k, v in sorted(endpoint.items())
            if k.startswith("rejected_") and v
        }
        act = self.actuator.counters
        out["setpoints_applied"] = act["setpoints_sent"]
        out["setpoints_expired"] = act["setpoints_expired"]
        out["twin_seconds"] = self._n["twin_seconds"]
        out["power_flow_failures"] = self._n["power_flow_failures"]
        out["tick_errors"] = self._n["tick_errors"]
        out["safety_net_seconds"] = self._n["safety_net_seconds"]
        out["safety_net_unsettled_seconds"] = self._n["safety_net_unsettled_seconds"]
        last = self._last_state
        out["twin_second_of_day"] = (
            None if last is None else int(self.prep.scenario.time.start_s + last.position)
        )
        if last is not None:
            setpoints = self.actuator.setpoints(now=float(last.soc))
            out["plants"] = {
                p.name: {
                    "p_kw": round(float(last.p_pv_kw[j]), 4),
                    "q_kvar": round(float(last.q_pv_kvar[j]), 4),
                    "p_mpp_kw": round(float(last.p_mpp_kw[j]), 4),
                    "p_cap_kw": (
                        None
                        if math.isinf(setpoints.p_kw[j])
                        else round(float(setpoints.p_kw[j]), 4)
                    ),
                }
                for j, p in enumerate(self.prep.plants)
            }
        out["uptime_s"] = round((self.clock() - self._started_ns) / 1e9, 3)
        return out
