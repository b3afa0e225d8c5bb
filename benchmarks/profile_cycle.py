"""Where a control cycle's time goes: each part of every cycle of a closed-loop day, timed.

The loop's own parts (the estimator update, the regressors, the prewhitening, the readout,
the MPP forecast, the margin, the controller, the trigger reset) are wrapped with a
``perf_counter`` timer for one ``simulate`` of the default day; each cycle's share of each
part is printed as p50 / p99 / max over the cycles, beside the cycle time the loop itself
recorded (``cycle_ms``). The wrappers cost about a microsecond per call, so the parts add
up to a little more than the loop's own figure.

    python benchmarks/profile_cycle.py [--controller robust] [--cpu] [--set KEY=VALUE ...]
"""

from __future__ import annotations

import argparse
import time
from collections import defaultdict
from collections.abc import Callable
from typing import Any

import numpy as np

import voltsense.loop.control_loop as control_loop
from voltsense.simulation.engine import build_loop, prepare, simulate

PARTS = (
    "rls",
    "regressors",
    "prewhiten",
    "readout",
    "forecast",
    "margin",
    "controller",
    "reset_trigger",
)


class _Timer:
    """Per-cycle sums of the wrapped parts' wall times [s]."""

    def __init__(self, clock: Callable[[], float]) -> None:
        self.clock = clock
        self.current: dict[str, float] = defaultdict(float)
        self.cycles: list[dict[str, float]] = []

    def wrap(self, name: str, fn: Callable[..., Any]) -> Callable[..., Any]:
        clock = self.clock
        current = self.current

        def timed(*args: Any, **kwargs: Any) -> Any:
            start = clock()
            try:
                return fn(*args, **kwargs)
            finally:
                current[name] += clock() - start

        return timed

    def close_cycle(self) -> None:
        self.cycles.append(dict(self.current))
        self.current.clear()


def profile(controller: str, overrides: list[str], *, cpu: bool = False) -> None:
    """Simulate one day with the parts of every cycle timed and print the table.

    ``cpu``: time the parts and the cycles in the thread's CPU time instead of wall time
    (steadier on a shared machine: waiting for a core is not counted).
    """
    prep = prepare("desl-2022-07-18", overrides=overrides)
    clock = time.thread_time if cpu else time.perf_counter
    timer = _Timer(clock)
    original_build = build_loop
    original_regressors = control_loop.measurement_regressors

    def instrumented(*args: Any, **kwargs: Any) -> control_loop.ControlLoop:
        loop = original_build(*args, **kwargs)
        loop.clock = clock
        est = loop.estimator
        est.update = timer.wrap("rls", est.update)  # type: ignore[method-assign]
        if loop.prewhitener is not None:
            pw = loop.prewhitener
            pw.apply = timer.wrap("prewhiten", pw.apply)  # type: ignore[method-assign]
        loop._readout = timer.wrap("readout", loop._readout)  # type: ignore[method-assign]
        loop.mpp_forecaster = timer.wrap("forecast", loop.mpp_forecaster)
        if loop.margin is not None:
            m = loop.margin
            m.margin = timer.wrap("margin", m.margin)  # type: ignore[method-assign]
        c = loop.controller
        c.solve = timer.wrap("controller", c.solve)  # type: ignore[method-assign]
        loop._reset_trigger = timer.wrap(  # type: ignore[method-assign]
            "reset_trigger", loop._reset_trigger
        )
        cycle = loop.cycle

        def cycle_and_close(*a: Any, **k: Any) -> Any:
            try:
                return cycle(*a, **k)
            finally:
                timer.close_cycle()

        loop.cycle = cycle_and_close  # type: ignore[method-assign]
        return loop

    import voltsense.simulation.engine as engine

    engine.build_loop = instrumented
    control_loop.measurement_regressors = timer.wrap("regressors", original_regressors)
    try:
        result = simulate(prep, controller)
    finally:
        engine.build_loop = original_build
        control_loop.measurement_regressors = original_regressors
    cycle_ms = result.cycles["cycle_ms"].to_numpy(dtype=float)
    kind = "CPU" if cpu else "wall"
    print(f"{controller}, {cycle_ms.size} cycles; {kind} time per cycle [ms]:")
    print(f"{'part':>14} {'p50':>8} {'p99':>8} {'max':>8} {'mean':>8} {'share':>6}")
    total = float(cycle_ms.sum())
    for name in PARTS:
        ms = np.array([c.get(name, 0.0) for c in timer.cycles]) * 1000.0
        print(
            f"{name:>14} {np.median(ms):8.3f} {np.percentile(ms, 99):8.3f} {ms.max():8.3f} "
            f"{ms.mean():8.3f} {ms.sum() / total:6.1%}"
        )
    print(
        f"{'cycle_ms':>14} {np.median(cycle_ms):8.3f} {np.percentile(cycle_ms, 99):8.3f} "
        f"{cycle_ms.max():8.3f} {cycle_ms.mean():8.3f}"
    )
    solved = np.array([c.get("controller", 0.0) for c in timer.cycles]) > 0
    margin = np.array([c.get("margin", 0.0) for c in timer.cycles]) > 0
    for label, mask in (
        ("controller ran", solved & ~margin),
        ("margin refresh", margin),
        ("neither", ~solved & ~margin),
    ):
        if mask.any():
            sub = cycle_ms[mask]
            print(
                f"{label:>14}: {mask.sum():5d} cycles, p50 {np.median(sub):.3f} ms, "
                f"p99 {np.percentile(sub, 99):.3f} ms"
            )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--controller", default="robust")
    parser.add_argument("--set", action="append", default=[], dest="overrides")
    parser.add_argument("--cpu", action="store_true", help="thread CPU time, not wall time")
    args = parser.parse_args()
    profile(args.controller, args.overrides, cpu=args.cpu)


if __name__ == "__main__":
    main()
