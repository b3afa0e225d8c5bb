"""The day's RLS updates replayed through the numpy kernel and the compiled one (issue 13).

One ``simulate`` of the default day records the estimator as the loop built it and every
block it was given (``h``, ``γ``, ``contiguous``); the blocks are then replayed through
copies of that estimator with each kernel, alternately, and the CPU time of all the day's
updates (``process_time``), the time per block and the agreement of the final states and
of the residuals are printed.

    python benchmarks/rls_replay.py [--controller robust] [--repeat 3] [--set KEY=VALUE ...]
"""

from __future__ import annotations

import argparse
import time
from typing import Any

import numpy as np

import voltsense.simulation.engine as engine
from voltsense.estimation.rls import RecursiveLeastSquares
from voltsense.simulation.engine import prepare, simulate

Block = tuple[np.ndarray, np.ndarray, Any]


def record(controller: str, overrides: list[str]) -> tuple[RecursiveLeastSquares, list[Block]]:
    """The loop's estimator before its first update and the day's update calls."""
    prep = prepare("desl-2022-07-18", overrides=overrides)
    original = engine.build_loop
    calls: list[Block] = []
    start: list[RecursiveLeastSquares] = []

    def instrumented(*args: Any, **kwargs: Any) -> Any:
        loop = original(*args, **kwargs)
        est = loop.estimator
        update = est.update

        def recording(h: Any, gamma: Any, *, contiguous: Any = None) -> Any:
            if not start:
                snapshot = est.copy()
                # copy() takes the instance's __dict__, this wrapper included: drop it, or
                # a replay would record into ``calls`` while iterating over them
                del snapshot.__dict__["update"]
                start.append(snapshot)
            calls.append(
                (
                    np.array(h, dtype=float),
                    np.array(gamma, dtype=float),
                    None if contiguous is None else np.array(contiguous, dtype=bool),
                )
            )
            return update(h, gamma, contiguous=contiguous)

        est.update = recording  # type: ignore[method-assign]
        return loop

    engine.build_loop = instrumented
    try:
        simulate(prep, controller)
    finally:
        engine.build_loop = original
    return start[0], calls


def replay(
    est0: RecursiveLeastSquares, calls: list[Block], kernel: str
) -> tuple[float, np.ndarray, RecursiveLeastSquares, list[float]]:
    """(CPU s of all updates, residuals stacked, final estimator, CPU s per block)."""
    est = est0.copy()
    est._kernel = kernel  # type: ignore[attr-defined]
    out = []
    per_block = []
    clock = time.process_time
    start = clock()
    for h, g, c in calls:
        t = clock()
        out.append(est.update(h, g, contiguous=c))
        per_block.append(clock() - t)
    total = clock() - start
    return total, np.vstack([np.atleast_2d(r) for r in out]), est, per_block


def _rel(a: np.ndarray, b: np.ndarray) -> float:
    ok = np.isfinite(b)
    scale = float(np.max(np.abs(b[ok]), initial=0.0)) or 1.0
    return float(np.max(np.abs(a[ok] - b[ok]), initial=0.0)) / scale


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--controller", default="robust")
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--set", action="append", default=[], dest="overrides")
    args = parser.parse_args()
    est0, calls = record(args.controller, args.overrides)
    rows = sum(np.atleast_2d(h).shape[0] for h, _, _ in calls)
    print(
        f"{len(calls)} updates, {rows} rows; method {est0.method}, "
        f"{est0.n_features} features, {est0.n_outputs} outputs, fast={est0._fast}"
    )
    replay(est0, calls[:5], "numba")  # the compilation (or the cache load) stays out
    times: dict[str, list[float]] = {"numpy": [], "numba": []}
    blocks: dict[str, list[float]] = {"numpy": [], "numba": []}
    final: dict[str, tuple[np.ndarray, RecursiveLeastSquares]] = {}
    for _ in range(args.repeat):
        for kernel in ("numpy", "numba"):
            total, res, est, per_block = replay(est0, calls, kernel)
            times[kernel].append(total)
            blocks[kernel] = per_block
            final[kernel] = (res, est)
    for kernel in ("numpy", "numba"):
        ms = np.array(blocks[kernel]) * 1e3
        print(
            f"{kernel:>6}: the day's updates "
            + " / ".join(f"{t:.3f}" for t in times[kernel])
            + f" s CPU; per update p50 {np.median(ms):.3f} ms, p99 "
            f"{np.percentile(ms, 99):.3f} ms, max {ms.max():.3f} ms (last run)"
        )
    (ra, a), (rb, b) = final["numba"], final["numpy"]
    print("numba against numpy, max |difference| / max |numpy| of the final state:")
    for name in ("coef", "covariance", "estimate_covariance", "noise_variance"):
        print(f"  {name:>20}: {_rel(getattr(a, name), getattr(b, name)):.1e}")
    same_nan = bool(np.array_equal(np.isnan(ra), np.isnan(rb)))
    print(f"  {'residuals':>20}: {_rel(ra, rb):.1e} (NaN at the same rows: {same_nan})")
    counters = [(e.n_updates, e.n_skipped, e.n_repairs, e.n_limited) for e in (a, b)]
    print(f"  counters (updates, skipped, repairs, limited) equal: {counters[0] == counters[1]}")


if __name__ == "__main__":
    main()
