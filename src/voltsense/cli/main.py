"""Entry point of the ``voltsense`` command line.

Each subcommand lives in its own module of :mod:`voltsense.cli` and provides
``register(subparsers)``, which adds its parser and sets ``func`` to a callable
taking the parsed arguments and returning the process exit code.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

from voltsense import __version__
from voltsense.errors import VoltsenseError

# Subcommand modules, in the order ``--help`` lists them.
SUBCOMMANDS: tuple[str, ...] = (
    "demo",
    "simulate",
    "sweep",
    "scenario",
    "estimate",
    "powerflow",
    "emulate",
    "run",
    "record",
    "dashboard",
    "log",
)

DESCRIPTION = """\
voltsense keeps the voltages of a low-voltage grid within limits without a grid model:
it estimates voltage sensitivity coefficients from PMU measurements (least squares seed,
recursive least squares with selective forgetting, calibrated intervals) and sets PV
inverter active/reactive power with a robust optimisation every 30 s.
"""

EPILOG = """\
examples:
  voltsense demo --out out/demo          the main job on the built-in default, with report
  voltsense simulate --controller all    every controller on the default day, compared
  voltsense sweep sweep.toml --out sw    many days (seeds, overrides, controllers) on Dask
  voltsense scenario show                the complete default scenario as TOML
  voltsense estimate data.csv --out est  coefficients with intervals from your measurements
  voltsense powerflow                    one power flow and its coefficients as a table
  voltsense record --site s.toml --duration 3600 --out day.parquet   PMUs to a file
  voltsense dashboard --log run.sqlite   the live web page of a run (loopback, read-only)
  voltsense log show run.sqlite --json   the latest state of a run log, as JSON

Run 'voltsense COMMAND --help' for the options of a command.
"""


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    """Return the argument parser with every subcommand registered (or only ``only``).

    A subcommand module is imported to register it, and some import the simulation
    (pandapower) at the top: ``main`` registers only the command it runs, so that ``run``
    and ``record`` never import :mod:`voltsense.simulation`, :mod:`voltsense.grid` or
    pandapower (docs/live.md, "The import boundary").
    """
    parser = argparse.ArgumentParser(
        prog="voltsense",
        description=DESCRIPTION,
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--version", action="version", version=f"voltsense {__version__}")
    subparsers = parser.add_subparsers(title="commands", dest="command", metavar="COMMAND")
    for name in SUBCOMMANDS:
        if only is not None and name != only:
            continue
        module = importlib.import_module(f"voltsense.cli.{name}")
        module.register(subparsers)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run the command line; return the exit code (0 success, 1 error, 2 usage)."""
    words = list(sys.argv[1:] if argv is None else argv)
    command = next((w for w in words if not w.startswith("-")), None)
    parser = build_parser(only=command if command in SUBCOMMANDS else None)
    args = parser.parse_args(words)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        return int(args.func(args))
    except VoltsenseError as exc:
        print(f"voltsense {args.command}: error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"voltsense {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
