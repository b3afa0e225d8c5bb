"""``voltsense simulate``: a closed-loop day on the grid twin, with outputs and report."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from tqdm import tqdm

from voltsense.cli.common import add_overrides
from voltsense.control import CONTROLLER_NAMES
from voltsense.simulation.result import OUTPUTS

EPILOG = """\
outputs in --out (--outputs full): metrics.json (keys in docs/simulation.md), details.json,
timeseries.parquet (1 s: true voltages with and without control, uncontrollable injections,
MPP, delivery and setpoints, estimates with half-widths, true coefficients),
measurements.parquet (what the sensors reported, in the estimate input format),
cycles.parquet, coefficients.parquet, the paper's figures as PNG and report.html.
--outputs light: all but the two 1-s files; --outputs metrics: metrics.json, details.json.
With --controller all: comparison.csv and comparison.png, each controller in its own folder,
and day.parquet: the 1-s columns every controller shares (slack and no-control voltages,
uncontrollable injections, MPP), written once instead of in each timeseries.parquet.

examples:
  voltsense simulate                                   robust control, default scenario
  voltsense simulate --controller all --out out/all
  voltsense simulate --scenario cigre-lv-residential --set weather.sky=cloudy
  voltsense simulate --set slack.vm_pu=1.03 --set control.xi=4
"""


def register(subparsers: Any) -> None:
    parser = subparsers.add_parser(
        "simulate",
        help="simulate a closed-loop day on the grid twin and write a report",
        description="Simulate a day: the grid twin at 1 s with sensors, the control loop every "
        "control.period_s (estimation, forecast, robust optimisation), and the no-control "
        "counterfactual; write metrics, time series, figures and an HTML report.",
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument(
        "--scenario",
        default="desl-2022-07-18",
        metavar="NAME|FILE",
        help="built-in scenario name or TOML file (default: %(default)s)",
    )
    add_overrides(parser, help="override a scenario key (repeatable)")
    parser.add_argument(
        "--controller",
        default="robust",
        choices=[*CONTROLLER_NAMES, "all"],
        help="controller to run, or all of them (default: %(default)s)",
    )
    parser.add_argument(
        "--out",
        type=Path,
        default=Path("out/simulate"),
        metavar="DIR",
        help="output directory (default: %(default)s)",
    )
    parser.add_argument(
        "--outputs",
        default="full",
        choices=OUTPUTS,
        help="how much to write: full (1-s time series too), light (no 1-s series), "
        "metrics (metrics.json and details.json only) (default: %(default)s)",
    )
    parser.add_argument(
        "--workers",
        type=int,
        default=None,
        metavar="N",
        help="processes for --controller all (default: the CPU count)",
    )
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    parser.set_defaults(func=run)


def _progress(quiet: bool) -> Any:
    """A tqdm factory counting in units people read: hours of the simulated day, or
    controllers (the runs of ``--controller all`` in parallel processes)."""
    if quiet:
        return None

    def factory(total: int, description: str) -> Any:
        if description == "controllers":
            return tqdm(
                total=total,
                desc=f"{total} controllers in parallel",
                unit=" controller",
                leave=False,
                file=sys.stderr,
                mininterval=0.5,
                bar_format="{desc}: {n}/{total} done [{elapsed}]",
            )
        return tqdm(
            total=total,
            desc=description,
            leave=False,
            file=sys.stderr,
            mininterval=0.5,
            unit_scale=1 / 3600,
            bar_format="{desc}: {percentage:3.0f}%|{bar}| {n:.2f}/{total:.2f} h of the day "
            "simulated [{elapsed}<{remaining}]",
        )

    return factory


class _Step:
    """One line on stderr around a step without its own progress bar (``--quiet``: silent)."""

    def __init__(self, quiet: bool, text: str) -> None:
        self.quiet, self.text = quiet, text

    def __enter__(self) -> _Step:
        import time

        self.start = time.perf_counter()
        if not self.quiet:
            print(f"{self.text} ...", file=sys.stderr, flush=True)
        return self

    def __exit__(self, *exc: object) -> None:
        import time

        if not self.quiet and exc[0] is None:
            took = time.perf_counter() - self.start
            print(f"{self.text}: done in {took:.1f} s", file=sys.stderr, flush=True)


def run(args: argparse.Namespace) -> int:
    import os

    from voltsense.simulation.engine import prepare, simulate_many
    from voltsense.simulation.outputs import (
        check_outputs,
        comparison_table,
        write_all,
        write_run,
    )

    outputs = check_outputs(getattr(args, "outputs", "full"))  # demo passes no --outputs
    quiet = bool(args.quiet)
    with _Step(
        quiet,
        f"preparing {args.scenario}: network, the day's inputs, the uncontrolled day, "
        "the least-squares seed from the previous day",
    ):
        prep = prepare(args.scenario, overrides=args.overrides)
    names = list(CONTROLLER_NAMES) if args.controller == "all" else [args.controller]
    workers = args.workers if getattr(args, "workers", None) else (os.cpu_count() or 1)
    results = simulate_many(prep, names, workers=workers, progress=_progress(quiet))
    with _Step(quiet, f"writing {outputs} outputs to {args.out}"):
        if args.controller == "all":
            write_all(args.out, results, outputs=outputs)
        else:
            write_run(args.out, results[names[0]], outputs=outputs)
    if args.controller == "all":
        print(comparison_table(results).to_string(index=False, float_format="{:.4g}".format))
    head = results.get("robust") or results[names[0]]
    summary = {
        k: head.metrics[k] for k in ("controller", "voltage", "voltage_no_control", "curtailment")
    }
    summary["timing"] = {
        k: head.metrics["timing"][k]
        for k in ("cycles", "cycle_ms_p50", "cycle_ms_p99", "fallbacks", "wall_s")
    }
    print(json.dumps(summary, indent=2))
    if outputs != "metrics":
        print(f"report: {args.out / 'report.html'}")
    return 0
