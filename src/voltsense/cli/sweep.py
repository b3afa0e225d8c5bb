"""``voltsense sweep``: many simulated days on a Dask cluster, and their report.

The CLI only parses and prints: the work is :func:`voltsense.sweep.run_sweep` and
:func:`voltsense.sweep.report.write_sweep_report`.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from voltsense.errors import ConfigError
from voltsense.simulation.result import OUTPUTS

USAGE = """\
voltsense sweep SPEC.toml --out DIR [--scheduler ADDRESS] [--workers N] [--outputs MODE]
       voltsense sweep report DIR"""

EPILOG = """\
SPEC.toml (every problem of it is reported at once):
  scenario = "desl-2022-07-18"            # or a scenario file; or a list of them
  controllers = ["robust", "nonrobust", "oracle", "none"]
  seeds = [1, 2, 3, 4]                     # or {start = 1, count = 20}
  [grid]                                   # the Cartesian product of these overrides
  "weather.sky" = ["clear", "cloudy"]
  "slack.vm_pu" = [1.02, 1.03]
  [set]                                    # fixed overrides for every run
  "control.period_s" = 30

outputs in --out: runs.parquet (one row per run: run_id, the swept keys, scenario,
controller, seed, status, error, the flattened metrics.json), runs/<run_id>/ (each run's
outputs and run.json), spec.toml. A rerun skips the runs already finished.

examples:
  voltsense sweep sweep.toml --out out/sweep --workers 2
  voltsense sweep sweep.toml --out /shared/sweep --scheduler tcp://10.0.0.5:8786
  voltsense sweep report out/sweep         writes out/sweep/report.html
"""


def register(subparsers: Any) -> None:
    parser = subparsers.add_parser(
        "sweep",
        help="run many simulated days (scenarios x grid x seeds x controllers) on Dask",
        description="Run every run of a sweep spec on a Dask cluster (a LocalCluster of one "
        "single-threaded process per core by default, or an existing scheduler): one task "
        "per scenario, grid row and seed prepares the day once and runs its controllers. "
        "Each run is written atomically, a failed run is recorded with its error, and a "
        "rerun skips what is finished. 'voltsense sweep report DIR' writes DIR/report.html.",
        usage=USAGE,
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("spec", metavar="SPEC.toml", help="the sweep spec (or: report)")
    parser.add_argument("report_dir", nargs="?", metavar="DIR", help=argparse.SUPPRESS)
    parser.add_argument("--out", type=Path, metavar="DIR", help="the sweep's directory")
    parser.add_argument(
        "--scheduler",
        metavar="ADDRESS",
        help="a running Dask scheduler, tcp://HOST:PORT (default: a LocalCluster)",
    )
    parser.add_argument(
        "--workers",
        type=int,
        metavar="N",
        help="processes of the LocalCluster (default: one per core)",
    )
    parser.add_argument(
        "--outputs",
        default="light",
        choices=OUTPUTS,
        help="what each run writes: light (metrics, cycles, coefficients at the cycles, "
        "figures; no 1-s series), metrics (metrics.json, details.json), full "
        "(default: %(default)s)",
    )
    parser.add_argument(
        "--retry-failed", action="store_true", help="run the runs recorded as failed again"
    )
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    if args.spec == "report" and not Path(args.spec).is_file():
        if args.report_dir is None:
            raise ConfigError("sweep report: give the directory: voltsense sweep report DIR")
        from voltsense.sweep.report import write_sweep_report

        print(f"report: {write_sweep_report(Path(args.report_dir))}")
        return 0
    if args.report_dir is not None:
        raise ConfigError(f"sweep: unexpected argument {args.report_dir!r}; usage:\n{USAGE}")
    if args.out is None:
        raise ConfigError("sweep: --out DIR is required: where the runs and runs.parquet go")
    from voltsense.sweep import load_spec, run_sweep

    spec = load_spec(args.spec)
    print(f"sweep: {spec!r}", file=sys.stderr)
    summary = run_sweep(
        spec,
        args.out,
        scheduler=args.scheduler,
        workers=args.workers,
        outputs=args.outputs,
        progress=not args.quiet,
        retry_failed=args.retry_failed,
    )
    print(f"sweep: {summary}")
    return 0
