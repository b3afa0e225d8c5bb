"""A closed-loop day against pandapower's ``run_timeseries`` for the same day's power flows alone.

voltsense: the whole default day (prepare: both days' inputs, the uncontrolled day, the LS seed;
then 86 400 power flows, sensors, 2 880 control cycles with RLS every second, robust QP).
pandapower: ``run_timeseries`` on the DESL microgrid fed with the same injections and slack
voltage (the robust run's true injections), measured on a sample of the day's steps and scaled
to 86 400 steps, because the whole day would take it over an hour. Also: the cycle time p50/p99
against the paper's 12.8 s mean cycle.
"""

from __future__ import annotations

import subprocess
import sys
import time
import warnings
from typing import Any

import numpy as np
import pandapower as pp
import pandas as pd
from pandapower.control import ConstControl
from pandapower.timeseries import DFData, OutputWriter, run_timeseries

from voltsense.networks import desl_pandapower
from voltsense.scenario.day import with_pv
from voltsense.simulation.engine import prepare, simulate

SAMPLE_STEPS = 600
PAPER_CYCLE_S = 12.8


def _pandapower_seconds_per_step(
    p_kw: np.ndarray, q_kvar: np.ndarray, vm0: np.ndarray, rows: np.ndarray
) -> tuple[float, np.ndarray]:
    net = desl_pandapower()
    buses = list(range(1, len(net.bus)))
    sgen = [pp.create_sgen(net, b, p_mw=0.0) for b in buses]
    frame = pd.DataFrame(
        np.column_stack([p_kw[rows][:, 1:] / 1000, q_kvar[rows][:, 1:] / 1000, vm0[rows]]),
        columns=[f"p{b}" for b in buses] + [f"q{b}" for b in buses] + ["vm0"],
    )
    data = DFData(frame)
    ConstControl(
        net,
        element="sgen",
        variable="p_mw",
        element_index=sgen,
        data_source=data,
        profile_name=[f"p{b}" for b in buses],
    )
    ConstControl(
        net,
        element="sgen",
        variable="q_mvar",
        element_index=sgen,
        data_source=data,
        profile_name=[f"q{b}" for b in buses],
    )
    ConstControl(
        net,
        element="ext_grid",
        variable="vm_pu",
        element_index=[0],
        data_source=data,
        profile_name=["vm0"],
    )
    writer = OutputWriter(net, time_steps=range(len(rows)), output_path=None, log_variables=[])
    writer.log_variable("res_bus", "vm_pu")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        pp.runpp(desl_pandapower())  # warm-up: numba compilation stays out of the timing
        start = time.perf_counter()
        run_timeseries(net, time_steps=range(len(rows)), verbose=False)
        elapsed = time.perf_counter() - start
    vm = writer.output["res_bus.vm_pu"].to_numpy()
    return elapsed / len(rows), vm


REPEAT = 3
TARGET_DAY_S = 2.5


def _day() -> tuple[float, float, float, Any, Any]:
    """One closed-loop day, prepare included: (total s, prepare s, loop CPU s, prep, result)."""
    start = time.perf_counter()
    prep = prepare("desl-2022-07-18")
    t_prepare = time.perf_counter() - start
    cpu = time.process_time()
    result = simulate(prep, "robust")
    cpu = time.process_time() - cpu
    return time.perf_counter() - start, t_prepare, cpu, prep, result


_FRESH = """
import time
start = time.perf_counter()
from voltsense.simulation.engine import prepare, simulate
prep = prepare("desl-2022-07-18")
ready = time.perf_counter()
simulate(prep, "robust")
print(time.perf_counter() - start, ready - start)
"""


def _fresh_day() -> tuple[float, float]:
    """A day in a new interpreter, as ``voltsense simulate`` runs one: (total s, of it the
    imports and the first prepare s), wall. This process has imported pandapower for the
    peer, so its own first prepare no longer shows what the imports cost."""
    out = subprocess.run(
        [sys.executable, "-c", _FRESH], capture_output=True, text=True, check=True
    ).stdout.split()
    return float(out[-2]), float(out[-1])


def run() -> None:
    # The first prepare in a process builds the network and the solar geometry of both days;
    # later ones of the same date and site reuse them (a sweep's seeds and controllers).
    start = time.perf_counter()
    prepare("desl-2022-07-18")
    t_first = time.perf_counter() - start
    fresh, fresh_ready = _fresh_day()
    print(
        f"closed-loop day in a fresh process: {fresh:.2f} s wall "
        f"(imports and the first prepare {fresh_ready:.2f} s)"
    )
    days = [_day() for _ in range(REPEAT)]
    ranked = sorted(days, key=lambda d: d[0])
    ours, t_prepare, loop_cpu, prep, result = ranked[len(ranked) // 2]  # the median day
    print(
        f"closed-loop days (prepare included), {REPEAT} runs: "
        + ", ".join(f"{d[0]:.2f} s" for d in days)
        + f"; median {ours:.2f} s against the {TARGET_DAY_S} s target "
        f"(prepare: first in the process {t_first:.2f} s, then {t_prepare:.2f} s; "
        f"the loop {loop_cpu:.2f} s CPU)"
    )
    day = prep.inputs.day
    p, q = with_pv(
        day.p_kw,
        day.q_kvar,
        p_pv_kw=result.p_pv_kw,
        q_pv_kvar=result.q_pv_kvar,
        bus_index=prep.inputs.plant_bus_index,
    )
    rows = np.linspace(0, day.n_steps - 1, SAMPLE_STEPS).astype(int)
    per_step, vm_pp = _pandapower_seconds_per_step(p, q, day.vm_slack_pu, rows)
    theirs = per_step * day.n_steps
    agree = float(np.max(np.abs(vm_pp - result.vm_pu[rows])))
    timing = result.metrics["timing"]
    print(
        f"closed-loop day (DESL, robust): {ours:7.1f} s wall, median of {REPEAT} "
        f"(prepare {t_prepare:.1f} s, {timing['cycles']} cycles)"
    )
    print(
        f"pandapower run_timeseries:      {theirs:7.1f} s for the day's power flows alone "
        f"({per_step * 1e3:.1f} ms/step measured on {SAMPLE_STEPS} steps, scaled to "
        f"{day.n_steps})"
    )
    print(f"speed-up:                       {theirs / ours:7.1f} x  (target >= 250 x)")
    print(f"voltages vs run_timeseries:     {agree:.1e} pu max difference")
    print(
        f"cycle time: p50 {timing['cycle_ms_p50']:.2f} ms, p99 {timing['cycle_ms_p99']:.2f} ms "
        f"(target < 1 ms), max {timing['cycle_ms_max']:.2f} ms, "
        f"mean {timing['cycle_ms_mean']:.2f} ms vs the paper's {PAPER_CYCLE_S} s mean "
        f"({PAPER_CYCLE_S * 1000 / timing['cycle_ms_mean']:.0f} x)"
    )


if __name__ == "__main__":
    run()
