"""A simulated day: the grid twin at 1 s, the sensors, and the control loop at its period.

``simulate(scenario, controller)`` is a pure function of (scenario, controller, seed): it
builds everything it needs, keeps no global state, writes no file, and returns a
:class:`~voltsense.simulation.result.SimulationResult`. ``prepare`` does the work every
controller shares (the day's inputs, the uncontrolled day, the LS seed from the previous day),
so that ``--controller all`` compares controllers on the same scenario and the same sensors.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import pandas as pd
from numpy.typing import NDArray

from voltsense import metrics as est_metrics
from voltsense.actuation.simulated import deliver_injection, reactive_capability
from voltsense.control import (
    CONTROLLER_NAMES,
    LocalInverterControl,
    LocalSettings,
    PlantSpec,
)
from voltsense.control.safety_net import SafetyNet, settle
from voltsense.errors import ConfigError
from voltsense.estimation import FeatureLayout
from voltsense.estimation.decoupling import Decoupling
from voltsense.estimation.pipeline import (
    measurement_regressors,
    regressor_options,
    seed_from_settings,
)
from voltsense.grid.catalog import load_network
from voltsense.grid.loading import LineModel, line_loading_summary
from voltsense.grid.network import Network
from voltsense.loop import (
    ControlLoop,
    CycleRecord,
    LoopSetup,
    MppForecaster,
    TriggerReason,
    TriggerSettings,
    loop_setup,
)
from voltsense.loop import build_loop as build_setup_loop
from voltsense.loop.setup import CENTRAL_CONTROLLERS as CENTRAL_CONTROLLERS  # re-exported
from voltsense.loop.setup import (
    controller_for,
    plant_specs,
    safety_net_for,
    trigger_for,
)
from voltsense.measurement.sensors import SensorModel
from voltsense.scenario import Scenario, build_day, load_scenario
from voltsense.scenario.day import DayInputs, DaySeries, with_pv
from voltsense.scenario.profiles import stream
from voltsense.simulation.outcome import curtailment_metrics, timing_metrics, voltage_metrics
from voltsense.simulation.result import PAPER_COEFFICIENTS, SimulationResult, coefficient_name
from voltsense.simulation.twin_sensors import mpp_forecaster

log = logging.getLogger(__name__)

FloatArray = NDArray[np.float64]


ProgressFactory = Callable[[int, str], Any]


@dataclass(frozen=True, eq=False)
class Prepared:
    """What every controller of one scenario shares."""

    scenario: Scenario
    network: Network
    inputs: DayInputs
    plants: tuple[PlantSpec, ...]
    pmu_buses: tuple[str, ...]
    injection_buses: tuple[str, ...]
    q_buses: tuple[str, ...]
    pmu_idx: NDArray[np.int64]
    inj_idx: NDArray[np.int64]
    vm_no_control_pu: FloatArray
    seed_state: dict[str, Any]
    layout: FeatureLayout
    whitener_state: dict[str, Any] | None
    decoupling: Decoupling
    seed_probes: dict[str, int]
    """Plant-periods of the seed day with a P probe in force (``p``: capped while it
    produced) and with a reactive probe (``q``)."""


def _plant_specs(inputs: DayInputs) -> tuple[PlantSpec, ...]:
    # A plant shares its bus if anything else injects there on either day (a load, an
    # uncontrolled generator): the bus's PMU then measures the sum, not the plant.
    idx = inputs.plant_bus_index
    other = np.zeros(idx.size, dtype=bool)
    for series in (inputs.day, inputs.previous):
        other |= np.any(series.p_kw[:, idx] != 0.0, axis=0)
        other |= np.any(series.q_kvar[:, idx] != 0.0, axis=0)
    return plant_specs(inputs.plants, other.tolist())


def _network(scenario: Scenario) -> Network:
    return load_network(scenario.grid.network, scenario.base_dir)


class _Delivery:
    """The plants' delivery rule (:func:`deliver_injection`) with their ratings as arrays,
    built once per day instead of every block."""

    def __init__(self, plants: Sequence[PlantSpec]) -> None:
        self.s_kva = np.array([p.s_kva for p in plants], dtype=float)
        self.pf_min = np.array([p.pf_min for p in plants], dtype=float)
        self.q_capable = np.array([p.q_control for p in plants], dtype=bool)

    def __call__(
        self, p_set: FloatArray, q_set: FloatArray, p_avail: FloatArray
    ) -> tuple[FloatArray, FloatArray]:
        """Delivered ``(p_kw, q_kvar)``; the setpoints broadcast against ``p_avail``."""
        out = deliver_injection(
            p_set,
            q_set,
            p_avail,
            s_kva=self.s_kva,
            pf_min=self.pf_min,
            q_capable=self.q_capable,
        )
        return out.p_kw, out.q_kvar


def probe_caps(n_t: int, n_pv: int, *, share: float, period_s: int, seed: int) -> FloatArray:
    """Seed-day probing: per period and plant, the cap is ``1 - share`` of the MPP with
    probability 1/2 and the MPP otherwise (a seeded pseudo-random binary sequence).

    A clear sky moves a PV plant too smoothly for its coefficients to be told apart from
    sensor noise; these steps give the LS seed something to learn from at a small cost.
    """
    if share <= 0 or n_pv == 0:
        return np.ones((n_t, n_pv))
    rng = stream(seed, "seed-probe")
    n_periods = -(-n_t // period_s)
    steps = 1.0 - share * rng.integers(0, 2, (n_periods, n_pv))
    return np.repeat(steps, period_s, axis=0)[:n_t]


def probe_q(
    p_pv_kw: FloatArray,
    plants: Sequence[PlantSpec],
    *,
    depth: float,
    period_s: int,
    seed: int,
) -> FloatArray:
    """Seed-day reactive probing [kvar]: per period and four-quadrant plant, with
    probability 1/2, a reactive setpoint that absorbs ``depth`` of the plant's capability at
    its P of the period's first second, held for the period and clipped to the capability
    every second (what the converter delivers); 0 otherwise and for P-only plants.

    Drawn from its own stream, so the P probes (:func:`probe_caps`) do not change with it.
    The P probes alone leave a four-quadrant plant's Q at 0 all day: its Kq is then seen
    only through the sensor noise on Q and comes out attenuated towards 0 with an interval
    too narrow for the error (docs/estimation.md, "Probing the seed's Q").
    """
    n_t, n_pv = p_pv_kw.shape
    if depth <= 0 or n_pv == 0 or not any(p.q_control for p in plants):
        return np.zeros((n_t, n_pv))
    deliver = _Delivery(plants)
    rng = stream(seed, "seed-probe-q")
    n_periods = -(-n_t // period_s)
    drawn = rng.integers(0, 2, (n_periods, n_pv)).astype(bool) & deliver.q_capable
    first = np.clip(p_pv_kw[::period_s], 0.0, deliver.s_kva)
    q_max = reactive_capability(
        first, s_kva=deliver.s_kva, pf_min=deliver.pf_min, q_capable=deliver.q_capable
    )
    q_set = np.where(drawn, -depth * q_max, 0.0)
    q_set = np.repeat(q_set, period_s, axis=0)[:n_t]
    return deliver(p_pv_kw, q_set, p_pv_kw)[1]


def _open_loop(
    network: Network,
    series: DaySeries,
    bus_index: NDArray[np.int64],
    caps: FloatArray | None = None,
    q_pv_kvar: FloatArray | None = None,
) -> Any:
    """The day with every controllable plant at its maximum power (times ``caps``) and Q
    ``q_pv_kvar`` (default 0)."""
    p_pv = series.p_mpp_kw if caps is None else series.p_mpp_kw * caps
    p, q = with_pv(
        series.p_kw,
        series.q_kvar,
        p_pv_kw=p_pv,
        q_pv_kvar=np.zeros_like(series.p_mpp_kw) if q_pv_kvar is None else q_pv_kvar,
        bus_index=bus_index,
    )
    return network.power_flow(p, q, vm_slack_pu=series.vm_slack_pu), p, q


def _sensors(
    scenario: Scenario,
    network: Network,
    pmu_buses: Sequence[str],
    injection_buses: Sequence[str],
    series: DaySeries,
) -> SensorModel:
    """The scenario's sensors; the noise streams are keyed by the date (same biases daily)."""
    return SensorModel(
        bus_names=network.bus_names,
        pmu_buses=pmu_buses,
        injection_buses=injection_buses,
        settings=scenario.measurement,
        seed=scenario.seed,
        key=series.date.isoformat(),
    )


def prepare(scenario: Scenario | str, *, overrides: Sequence[str] = ()) -> Prepared:
    """Build the day, the uncontrolled day and the LS seed of the estimator."""
    if not isinstance(scenario, Scenario):
        scenario = load_scenario(scenario, overrides=overrides)
    elif overrides:
        scenario = scenario.with_overrides(overrides)
    network = _network(scenario)
    inputs = build_day(scenario, bus_names=network.bus_names)
    plants = _plant_specs(inputs)
    meas = scenario.measurement
    pmu_buses = tuple(meas.pmu_buses) or network.bus_names
    if pmu_buses[0] != network.slack:
        pmu_buses = (network.slack, *[b for b in pmu_buses if b != network.slack])
    injection_buses = tuple(meas.injection_buses) or tuple(
        dict.fromkeys(
            [
                *(p.bus for p in scenario.pv),
                *(ld.bus for ld in scenario.load),
                *(pr.bus for pr in scenario.prosumer),
            ]
        )
    )
    # A P-only plant's bus has no reactive-power regressor only if nothing else there
    # moves Q: a load beside it does (a scenario's, the net's own, a file's), and leaving
    # that Q out biases the plant's Kp.
    q_day = inputs.day.q_kvar
    q_moving = {p.bus for p in plants if p.q_control} | {
        b for b in injection_buses if np.ptp(q_day[:, network.index([b])[0]]) > 0.0
    }
    p_only = {p.bus for p in plants if not p.q_control} - q_moving
    q_buses = tuple(b for b in injection_buses if b not in p_only)

    no_control, _, _ = _open_loop(network, inputs.day, inputs.plant_bus_index)
    est = scenario.estimation
    caps = probe_caps(
        inputs.previous.n_steps,
        len(plants),
        share=est.seed_probe_share,
        period_s=scenario.control.period_s,
        seed=scenario.seed,
    )
    q_probes = probe_q(
        inputs.previous.p_mpp_kw * caps,
        plants,
        depth=est.seed_probe_q_depth,
        period_s=scenario.control.period_s,
        seed=scenario.seed,
    )
    previous, p_prev, q_prev = _open_loop(
        network, inputs.previous, inputs.plant_bus_index, caps, q_probes
    )
    period = scenario.control.period_s
    seed_probes = {
        "p": int(np.sum((caps[::period] < 1.0) & (inputs.previous.p_mpp_kw[::period] > 0.0))),
        "q": int(np.sum(q_probes[::period] < 0.0)),
    }

    sensors = _sensors(scenario, network, pmu_buses, injection_buses, inputs.previous)
    seen = sensors.measure(previous.vm_pu, previous.va_degree, p_prev, q_prev)
    q_cols = [injection_buses.index(b) for b in q_buses]
    reg, decoupling, _ = measurement_regressors(
        seen.vm_pu[:, 1:],
        seen.p_kw,
        seen.q_kvar[:, q_cols],
        output_buses=pmu_buses[1:],
        injection_buses=injection_buses,
        q_buses=q_buses,
        slack_bus=pmu_buses[0] if est.slack_regressor else None,
        vm_slack_pu=seen.vm_pu[:, 0],
        timestamps=np.arange(inputs.previous.n_steps, dtype=float),
        max_step_s=1.5,
        **regressor_options(est),
    )
    seed = seed_from_settings(reg, decoupling, est, noise_window=scenario.control.window_s)
    return Prepared(
        scenario=scenario,
        network=network,
        inputs=inputs,
        plants=plants,
        pmu_buses=pmu_buses,
        injection_buses=injection_buses,
        q_buses=q_buses,
        pmu_idx=network.index(list(pmu_buses)),
        inj_idx=network.index(list(injection_buses)),
        vm_no_control_pu=no_control.vm_pu,
        seed_state=seed.estimator.state(),
        layout=reg.layout,
        whitener_state=None if seed.prewhitener is None else seed.prewhitener.state(),
        decoupling=decoupling,
        seed_probes=seed_probes,
    )


def _controller(prep: Prepared, name: str) -> Any:
    return controller_for(_setup(prep), name)


def _local_settings(scenario: Scenario) -> LocalSettings:
    s = scenario.control.local
    return LocalSettings(
        volt_var_v_pu=tuple(s.volt_var_v_pu),  # type: ignore[arg-type]
        volt_var_q_frac=tuple(s.volt_var_q_pu),  # type: ignore[arg-type]
        volt_var_response_s=s.volt_var_response_s,
        volt_watt_v_pu=tuple(s.volt_watt_v_pu),  # type: ignore[arg-type]
        volt_watt_p_frac=tuple(s.volt_watt_p_pu),  # type: ignore[arg-type]
        volt_watt_response_s=s.volt_watt_response_s,
    )


def simulate(
    scenario: Scenario | str | Prepared = "desl-2022-07-18",
    controller: str = "robust",
    *,
    overrides: Sequence[str] = (),
    progress: ProgressFactory | None = None,
) -> SimulationResult:
    """Simulate one day in closed loop with ``controller``.

    Parameters
    ----------
    scenario : Scenario, str or Prepared
        A scenario, a built-in name or a TOML path, or the output of :func:`prepare`.
    controller : {"robust", "nonrobust", "oracle", "local", "none"}
    overrides : sequence of "KEY=VALUE"
        Scenario overrides (ignored for a ``Prepared``).
    progress : callable, optional
        ``progress(total, description)`` returning an object with ``update(n)`` and
        ``close()`` (a tqdm factory); None for silence.
    """
    if controller not in CONTROLLER_NAMES:
        raise ConfigError(
            f"controller {controller!r} is not known; allowed: {', '.join(CONTROLLER_NAMES)}"
        )
    wall_start = time.perf_counter()
    prep = scenario if isinstance(scenario, Prepared) else prepare(scenario, overrides=overrides)
    return _closed_loop(prep, controller, progress=progress, wall_start=wall_start)


def build_loop(
    prep: Prepared,
    name: str,
    *,
    forecaster: MppForecaster | None = None,
    stale_after_s: float = 10.0,
) -> ControlLoop:
    """The control loop of controller ``name`` on a prepared scenario.

    The scenario's setup as plain data (:func:`voltsense.loop.loop_setup`) into the one
    builder of the loop (:func:`voltsense.loop.build_loop`), which the live ``run`` calls
    with the setup of its site file. ``forecaster`` replaces the twin's MPP forecaster;
    ``stale_after_s`` is the loop's stale-data limit [s].
    """
    period = prep.scenario.control.period_s
    return build_setup_loop(
        _setup(prep),
        name,
        forecaster=(
            forecaster if forecaster is not None else mpp_forecaster(prep.inputs, period_s=period)
        ),
        stale_after_s=stale_after_s,
    )


def _setup(prep: Prepared) -> LoopSetup:
    """The loop's setup of a prepared scenario (plain data, :mod:`voltsense.loop.setup`)."""
    return loop_setup(
        plants=prep.plants,
        pmu_buses=prep.pmu_buses,
        injection_buses=prep.injection_buses,
        q_buses=prep.q_buses,
        layout=prep.layout,
        seed_state=prep.seed_state,
        whitener_state=prep.whitener_state,
        decoupling=prep.decoupling,
        control=prep.scenario.control,
        estimation=prep.scenario.estimation,
        probe_seed=int(stream(prep.scenario.seed, "loop-probe").integers(2**62)),
    )


def trigger_settings(scenario: Scenario, controller: str) -> TriggerSettings:
    """The event trigger of ``controller`` from ``[control.trigger]`` (off for the others
    than :data:`CENTRAL_CONTROLLERS`)."""
    t = scenario.control.trigger
    return trigger_for(
        TriggerSettings(
            enabled=bool(t.enabled),
            band_pu=t.band_pu,
            rise_pu=t.rise_pu,
            output_jump=t.output_jump,
            min_interval_s=t.min_interval_s,
            max_per_period=t.max_per_period,
        ),
        controller,
    )


def safety_net(
    scenario: Scenario, plants: Sequence[PlantSpec], controller: str
) -> SafetyNet | None:
    """The local curves under ``controller``'s setpoints from ``[control.safety_net]``, or
    None (disabled, or a controller that is not central)."""
    return safety_net_for(
        scenario.control.safety_net,
        v_max_pu=scenario.control.v_max_pu,
        plants=plants,
        controller=controller,
    )


def simulate_many(
    prep: Prepared,
    controllers: Sequence[str],
    *,
    workers: int = 1,
    progress: ProgressFactory | None = None,
) -> dict[str, SimulationResult]:
    """Simulate several controllers on the same prepared scenario, in parallel processes.

    Runs are independent (a pure function of scenario, controller and seed), so they spread
    over ``workers`` processes; the results are the same as one by one, in the given order.
    """
    names = list(controllers)
    if workers <= 1 or len(names) <= 1:
        return {name: simulate(prep, name, progress=progress) for name in names}
    import concurrent.futures
    import multiprocessing

    context = multiprocessing.get_context("spawn")
    bar = progress(len(names), "controllers") if progress else None
    results: dict[str, SimulationResult] = {}
    with concurrent.futures.ProcessPoolExecutor(
        max_workers=min(workers, len(names)), mp_context=context
    ) as pool:
        futures = {pool.submit(simulate, prep, name): name for name in names}
        for future in concurrent.futures.as_completed(futures):
            results[futures[future]] = future.result()
            if bar is not None:
                bar.update(1)
    if bar is not None:
        bar.close()
    return {name: results[name] for name in names}


def _closed_loop(
    prep: Prepared, name: str, *, progress: ProgressFactory | None, wall_start: float
) -> SimulationResult:
    sc = prep.scenario
    day = prep.inputs.day
    network = prep.network
    plants = prep.plants
    n_t = day.n_steps
    period = sc.control.period_s
    n_pv = len(plants)
    bus_idx = prep.inputs.plant_bus_index
    loop = build_loop(prep, name)
    local = LocalInverterControl(plants, _local_settings(sc)) if name == "local" else None
    sensors = _sensors(sc, network, prep.pmu_buses, prep.injection_buses, day)
    weather = sensors.measure_weather(day.ghi, day.temp_air)

    vm = np.full((n_t, network.n_bus), np.nan)
    vm_meas = np.full((n_t, len(prep.pmu_buses)), np.nan)
    p_meas = np.full((n_t, len(prep.injection_buses)), np.nan)
    q_meas = np.full_like(p_meas, np.nan)
    p_pv = np.zeros((n_t, n_pv))
    q_pv = np.zeros((n_t, n_pv))
    p_set = np.full((n_t, n_pv), np.inf)
    q_set = np.zeros((n_t, n_pv))
    records: list[CycleRecord] = []
    truth: list[tuple[int, Any]] = []
    cap_p = np.full(n_pv, np.inf)
    cap_q = np.zeros(n_pv)
    out_idx = prep.pmu_idx[1:]
    bar = progress(n_t, f"{sc.name} / {name}") if progress else None
    seconds = np.arange(n_t, dtype=np.int64)
    lines = LineModel(network.lines, network.bus_names, network.vn_kv)
    # the twin's angles, for the line loading computed after the run (elementwise per row)
    va = np.full((n_t, network.n_bus), np.nan)

    net = safety_net(sc, plants, name)
    delivery = _Delivery(plants)
    net_seconds = 0
    net_unsettled = 0

    def twin(rows: slice) -> Any:
        """Solve the twin for ``rows`` with the plants' delivery in ``p_pv``/``q_pv``; measure.

        With the safety net, the rows where a plant's terminal voltage passes the curves'
        first breakpoint are settled to the curves' steady state first.
        """
        nonlocal net_seconds, net_unsettled
        vm_slack = day.vm_slack_pu[rows]

        def flow(sub: Any, pv_p: FloatArray, pv_q: FloatArray) -> Any:
            p_tot, q_tot = with_pv(
                day.p_kw[rows][sub],
                day.q_kvar[rows][sub],
                p_pv_kw=pv_p,
                q_pv_kvar=pv_q,
                bus_index=bus_idx,
            )
            return network.power_flow(p_tot, q_tot, vm_slack_pu=vm_slack[sub]), p_tot, q_tot

        everything = slice(None)
        res, p_tot, q_tot = flow(everything, p_pv[rows], q_pv[rows])
        if net is not None:
            acting = np.flatnonzero(net.acts(res.vm_pu[:, bus_idx]))
            if acting.size:
                avail = day.p_mpp_kw[rows][acting]

                def solve(pv_p: FloatArray, pv_q: FloatArray) -> FloatArray:
                    return np.asarray(flow(acting, pv_p, pv_q)[0].vm_pu[:, bus_idx])

                def deliver(cap: FloatArray, q_cap: FloatArray) -> tuple[FloatArray, FloatArray]:
                    return delivery(cap, q_cap, avail)

                settled = settle(
                    net, solve, deliver, p_set[rows][acting], q_set[rows][acting], avail
                )
                base = np.arange(rows.start, rows.stop)[acting]
                lowered = np.any(settled.p_kw < p_pv[base] - 1e-9, axis=1) | np.any(
                    settled.q_kvar < q_pv[base] - 1e-9, axis=1
                )
                net_seconds += int(lowered.sum())
                net_unsettled += int(not settled.converged) * acting.size
                p_pv[base], q_pv[base] = settled.p_kw, settled.q_kvar
                res, p_tot, q_tot = flow(everything, p_pv[rows], q_pv[rows])
        vm[rows] = res.vm_pu
        va[rows] = res.va_degree
        seen = sensors.measure(res.vm_pu, res.va_degree, p_tot, q_tot)
        vm_meas[rows], p_meas[rows], q_meas[rows] = seen.vm_pu, seen.p_kw, seen.q_kvar
        return res

    start = 0
    next_regular = min(period, n_t)
    while start < n_t:
        stop = min(next_regular, n_t)
        sl = slice(start, stop)
        triggered: TriggerReason = ""
        end = stop
        if local is not None:
            # IEEE 1547 curves act at the inverter every second on the voltage it senses at
            # its own terminals (the twin's voltage at its bus, one second old): no PMU needed.
            for t in range(start, stop):
                v_local = vm[t - 1, bus_idx] if t > 0 else np.ones(n_pv)
                v_local = np.where(np.isfinite(v_local), v_local, 1.0)
                out = local.step(v_local, day.p_mpp_kw[t], 1.0)
                p_pv[t], q_pv[t] = out.p_kw, out.q_kvar
                p_set[t], q_set[t] = out.p_kw, out.q_kvar
                solved = twin(slice(t, t + 1))
            last = solved.snapshot(-1)
        else:
            # Inverters deliver min(setpoint, available) within their capability all period.
            # (the setpoints broadcast along the block: elementwise, the same numbers)
            p_pv[sl], q_pv[sl] = delivery(cap_p, cap_q, day.p_mpp_kw[sl])
            p_set[sl], q_set[sl] = cap_p, cap_q
            solved = twin(sl)
            found = loop.check_trigger(seconds[sl], vm_meas[sl], p_meas[sl])
            if found is not None and start + found[0] + 1 < stop:
                # An extra cycle at the next second; the rest of the block is simulated
                # again with its setpoints (and the same sensor errors).
                end = start + found[0] + 1
                triggered = found[1]
                sensors.seek(end)
            last = solved.snapshot(end - 1 - start)
        loop.ingest(
            seconds[start:end],
            vm_meas[start:end],
            p_meas[start:end],
            q_meas[start:end],
            weather.ghi[start:end],
            weather.temp_air[start:end],
        )
        if end < n_t:
            # The twin's operating point at the cycle: the truth the estimates are judged by.
            true_coefficients = None
            if name == "oracle":  # the oracle decides on the truth: needed now
                sens = network.sensitivities(last)
                truth.append((end, sens))
                true_coefficients = (
                    sens.kp_pu_per_kw[np.ix_(out_idx, bus_idx)],
                    sens.kq_pu_per_kvar[np.ix_(out_idx, bus_idx)],
                )
            else:  # judged after the run, in one batch
                truth.append((end, last))
            record = loop.cycle(
                end,
                true_coefficients=true_coefficients,
                triggered=triggered,
            )
            records.append(record)
            if local is None:
                cap_p, cap_q = record.p_kw, record.q_kvar
        if bar is not None:
            bar.update(end - start)
        if end == stop:
            next_regular = stop + period
        start = end
    if bar is not None:
        bar.close()

    judged = (
        _TruthTable.of_sensitivities(truth, outputs=out_idx, inputs=prep.inj_idx)
        if name == "oracle"
        else _batched_truth(network, truth, outputs=out_idx, inputs=prep.inj_idx)
    )
    details_extra = {
        "safety_net_seconds": net_seconds,
        "safety_net_unsettled_seconds": net_unsettled,
    }
    return _result(
        prep,
        name,
        vm,
        vm_meas,
        p_meas,
        q_meas,
        p_pv,
        q_pv,
        p_set,
        q_set,
        records,
        judged,
        loop,
        wall_start,
        details_extra,
        line_loading_summary(lines, _day_loading(lines, vm, va), day.index),
    )


def _day_loading(lines: LineModel, vm: FloatArray, va: FloatArray) -> NDArray[np.float32]:
    """The day's line loading [%] from the twin's voltages, in cache-sized blocks of rows.

    Each row's loading depends on that row alone (elementwise arithmetic), so this is the
    loading the twin's blocks would give one by one, at the cost of one call per 4 096 s
    instead of one per 30-s block (issue 13). float32 as in the Parquet files: 1e-5 % of
    loading is far below anything judged.
    """
    loading = np.full((vm.shape[0], lines.n_line), np.nan, dtype=np.float32)
    if lines.n_line:
        for c0 in range(0, vm.shape[0], 4096):
            rows = slice(c0, c0 + 4096)
            loading[rows] = lines.loading_percent(vm[rows], va[rows])
    return loading


def _row_maxima(rows: Sequence[FloatArray]) -> list[float]:
    """``nanmax`` of each row (0 for an empty one, NaN for an all-NaN one, without
    ``nanmax``'s warning: a fallback cycle has no margin), in one call when the rows have
    one size."""
    sizes = {row.size for row in rows}
    if len(sizes) == 1 and 0 not in sizes:
        table = np.array(rows).reshape(len(rows), -1)
        return [float(x) for x in np.fmax.reduce(table, axis=1)]
    return [float(np.fmax.reduce(row)) if row.size else 0.0 for row in rows]


@dataclass(frozen=True, eq=False)
class _TruthTable:
    """The twin's coefficients the estimates are judged by, one row per cycle.

    ``kp``/``kq`` are ``(cycles, n_out, n_inj)`` [pu/kW], [pu/kvar]: the layout's outputs
    (the PMU buses without the slack) against the injection buses; ``seconds`` the cycles'
    times [s].
    """

    seconds: list[int]
    kp: FloatArray
    kq: FloatArray

    @classmethod
    def of_sensitivities(
        cls,
        truth: Sequence[tuple[int, Any]],
        *,
        outputs: NDArray[np.int64],
        inputs: NDArray[np.int64],
    ) -> _TruthTable:
        """From whole per-cycle :class:`~voltsense.grid.sensitivity.Sensitivities` (the
        oracle's, computed during the run): their entries at ``outputs`` × ``inputs``."""
        n = len(truth)
        if not n:
            return cls(
                [],
                np.zeros((0, outputs.size, inputs.size)),
                np.zeros((0, outputs.size, inputs.size)),
            )
        kp = np.array([s.kp_pu_per_kw for _, s in truth])
        kq = np.array([s.kq_pu_per_kvar for _, s in truth])
        return cls(
            [sec for sec, _ in truth],
            kp[:, outputs][:, :, inputs],
            kq[:, outputs][:, :, inputs],
        )


def _batched_truth(
    network: Network,
    snaps: Sequence[tuple[int, Any]],
    *,
    outputs: NDArray[np.int64],
    inputs: NDArray[np.int64],
) -> _TruthTable:
    """The truth coefficients of every cycle's snapshot, computed in one batch after the
    run and only the entries judged (:func:`~voltsense.grid.sensitivity.coefficients_at`:
    the Jacobian solved for the injection buses' unit right-hand sides, not the whole
    inverse; the same entries, issue 13)."""
    from voltsense.grid.powerflow import PowerFlowResult
    from voltsense.grid.sensitivity import coefficients_at

    if not snaps:
        return _TruthTable.of_sensitivities([], outputs=outputs, inputs=inputs)
    stack = [s for _, s in snaps]
    batch = PowerFlowResult(
        vm_pu=np.array([s.vm_pu for s in stack]),
        va_degree=np.array([s.va_degree for s in stack]),
        converged=np.array([s.converged for s in stack]),
        iterations=np.array([s.iterations for s in stack]),
        max_mismatch_kva=np.array([s.max_mismatch_kva for s in stack]),
        p_kw=np.array([s.p_kw for s in stack]),
        q_kvar=np.array([s.q_kvar for s in stack]),
        vm_slack_pu=np.array([s.vm_slack_pu for s in stack]),
    )
    kp, kq = coefficients_at(
        network.ybus, batch, s_base_mva=network.s_base_mva, outputs=outputs, inputs=inputs
    )
    return _TruthTable([sec for sec, _ in snaps], kp, kq)


def _coefficient_rows(
    prep: Prepared, records: Sequence[CycleRecord], truth: _TruthTable
) -> pd.DataFrame:
    """Long-form estimates vs truth for every (output, injection) pair, per cycle."""
    from voltsense.simulation.result import coefficient_frame

    index = prep.inputs.day.index
    lay = prep.layout
    n_out = len(lay.output_buses)
    # the truth's columns are the injection buses: the p features are all of them
    q_cols = [prep.injection_buses.index(b) for b in lay.q_buses]

    def stack(values: list[Any], cols: int) -> FloatArray:
        return np.array(values).reshape(len(values), n_out, cols)

    return coefficient_frame(
        index[[min(second, len(index) - 1) for second in truth.seconds]],
        output_buses=lay.output_buses,
        p_buses=lay.p_buses,
        q_buses=lay.q_buses,
        kp=stack([r.kp_pu_per_kw for r in records], len(lay.p_buses)),
        dkp=stack([r.dkp_pu_per_kw for r in records], len(lay.p_buses)),
        kp_true=truth.kp,
        kq=stack([r.kq_pu_per_kvar for r in records], len(lay.q_buses)),
        dkq=stack([r.dkq_pu_per_kvar for r in records], len(lay.q_buses)),
        kq_true=truth.kq[:, :, q_cols],
    )


def estimation_metrics(coefficients: pd.DataFrame, *, confidence: float) -> dict[str, Any]:
    """RMSE, PICP, PINAW, CWC per coefficient over the cycles (paper Table I)."""
    out: dict[str, Any] = {}
    if not len(coefficients):
        return out
    for name, rows in coefficients.groupby("name", sort=False):
        x_true = rows["true"].to_numpy(dtype=float)
        x_est = rows["coef"].to_numpy(dtype=float)
        hw = rows["half_width"].to_numpy(dtype=float)
        lower, upper = x_est - hw, x_est + hw
        p = float(est_metrics.picp(x_true, lower, upper))
        w = float(est_metrics.pinaw(lower, upper, x_true))
        out[str(name)] = {
            "rmse": float(est_metrics.rmse(x_true, x_est)),
            "picp": p,
            "pinaw": w,
            "cwc": float(est_metrics.cwc(p, w, alpha=confidence)),
        }
    # The paper's four first, then the others in their order.
    paper = [coefficient_name("p", b, w) for b, w in PAPER_COEFFICIENTS]
    ordered = {k: out[k] for k in paper if k in out}
    ordered.update({k: v for k, v in out.items() if k not in ordered})
    return ordered


def combination_metrics(
    prep: Prepared,
    loop: ControlLoop,
    records: Sequence[CycleRecord],
    truth: _TruthTable,
    *,
    confidence: float,
) -> dict[str, Any]:
    """RMSE, PICP, PINAW of each identifiable combination ``Kp + t·Kq`` against the twin's."""
    out: dict[str, Any] = {}
    if not loop.collinear or not records:
        return out
    lay = prep.layout
    est = np.array([r.combination_coef for r in records])
    hw = np.array([r.combination_half_width for r in records])
    if est.ndim != 3 or est.shape[1] != len(loop.collinear):
        return out
    for k, pair in enumerate(loop.collinear):
        j = prep.injection_buses.index(pair.wrt_bus)
        true = truth.kp[:, :, j] + pair.q_weight * truth.kq[:, :, j]
        for i, bus in enumerate(lay.output_buses):
            x_true, x_est, w = true[:, i], est[:, k, i], hw[:, k, i]
            p = float(est_metrics.picp(x_true, x_est - w, x_est + w))
            out[f"Kp{pair.q_weight:+.3g}Kq[{bus},{pair.wrt_bus}]"] = {
                "rmse": float(est_metrics.rmse(x_true, x_est)),
                "picp": p,
                "pinaw": float(est_metrics.pinaw(x_est - w, x_est + w, x_true)),
            }
    return out


def _result(
    prep: Prepared,
    name: str,
    vm: FloatArray,
    vm_meas: FloatArray,
    p_meas: FloatArray,
    q_meas: FloatArray,
    p_pv: FloatArray,
    q_pv: FloatArray,
    p_set: FloatArray,
    q_set: FloatArray,
    records: Sequence[CycleRecord],
    truth: _TruthTable,
    loop: ControlLoop,
    wall_start: float,
    details_extra: dict[str, Any] | None = None,
    line_loading: pd.DataFrame | None = None,
) -> SimulationResult:
    sc = prep.scenario
    day = prep.inputs.day
    c = sc.control
    coefficients = _coefficient_rows(prep, records, truth)
    cycles = pd.DataFrame(
        {
            "timestamp": day.index[[min(r.second, day.n_steps - 1) for r in records]],
            "status": [r.status for r in records],
            "fallback": [r.fallback for r in records],
            "reason": [r.reason for r in records],
            "triggered": [r.triggered for r in records],
            "cycle_ms": [r.cycle_ms for r in records],
            "solve_ms": [r.solve_ms for r in records],
            "rls_updates": [r.rls_updates for r in records],
            "margin_upper_max_pu": _row_maxima([r.margin_upper_pu for r in records]),
            "slack_max_pu": _row_maxima([r.slack_pu for r in records]),
        }
    )
    inj = prep.inj_idx
    p_unc = day.p_kw[:, inj].copy()
    q_unc = day.q_kvar[:, inj].copy()
    wall = time.perf_counter() - wall_start
    metrics: dict[str, Any] = {
        "controller": name,
        "voltage": voltage_metrics(vm, v_min_pu=c.v_min_pu, v_max_pu=c.v_max_pu),
        "voltage_no_control": voltage_metrics(
            prep.vm_no_control_pu, v_min_pu=c.v_min_pu, v_max_pu=c.v_max_pu
        ),
        "curtailment": curtailment_metrics(day.p_mpp_kw, p_pv),
        "estimation": estimation_metrics(coefficients, confidence=c.confidence),
        "timing": timing_metrics(
            [r.cycle_ms for r in records],
            fallbacks=loop.counters.fallbacks,
            wall_s=wall,
            triggered_cycles=loop.counters.triggered_cycles,
        ),
    }
    details = {
        "scenario": sc.name,
        "not_identifiable_separately": [
            {
                "wrt_bus": c.wrt_bus,
                "correlation": c.correlation,
                "combination": f"Kp + {c.q_weight:.4g}·Kq",
            }
            for c in loop.collinear
        ],
        "identifiable_combinations": combination_metrics(
            prep, loop, records, truth, confidence=c.confidence
        ),
        "fallback_reasons": dict(loop.counters.fallback_reasons),
        "controller_slack_cycles": int(np.sum(cycles["slack_max_pu"] > 1e-9)) if len(cycles) else 0,
        "rls_updates": loop.counters.rls_updates,
        "probes": loop.counters.probes,
        "q_probes": loop.counters.q_probes,
        "seed_probes": dict(prep.seed_probes),
        "rows_ingested": loop.counters.rows_ingested,
        "slack_step_pairs_dropped": loop.counters.slack_step_pairs_dropped,
        "sign_bound_conflicts": loop.counters.sign_bound_conflicts,
        "triggered_cycles": dict(loop.trigger.counters.by_reason),
        "triggers_suppressed": {
            "min_interval": loop.trigger.counters.suppressed_interval,
            "cap_per_period": loop.trigger.counters.suppressed_cap,
        },
        **(details_extra or {}),
        "lines_over_ampacity": (
            0 if line_loading is None else int(np.sum(line_loading["seconds_over_100"] > 0))
        ),
        "pmu_buses": list(prep.pmu_buses),
        "injection_buses": list(prep.injection_buses),
    }
    return SimulationResult(
        controller=name,
        scenario_name=sc.name,
        scenario_toml=sc.to_toml(comments=False),
        index=day.index,
        bus_names=prep.network.bus_names,
        pmu_buses=prep.pmu_buses,
        injection_buses=prep.injection_buses,
        plant_names=tuple(p.name for p in prep.plants),
        plant_buses=tuple(p.bus for p in prep.plants),
        v_min_pu=c.v_min_pu,
        v_max_pu=c.v_max_pu,
        vm_pu=vm,
        vm_no_control_pu=prep.vm_no_control_pu,
        vm_meas_pu=vm_meas,
        p_meas_kw=p_meas,
        q_meas_kvar=q_meas,
        p_uncontrolled_kw=p_unc,
        q_uncontrolled_kvar=q_unc,
        p_mpp_kw=np.asarray(day.p_mpp_kw),
        p_pv_kw=p_pv,
        q_pv_kvar=q_pv,
        p_set_kw=p_set,
        q_set_kvar=q_set,
        vm_slack_pu=np.asarray(day.vm_slack_pu),
        cycles=cycles,
        coefficients=coefficients,
        metrics=metrics,
        details=details,
        line_loading=pd.DataFrame() if line_loading is None else line_loading,
    )
