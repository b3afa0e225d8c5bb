"""``voltsense demo``: the main job on the built-in default (what ``make demo`` runs).

Every controller (robust, nonrobust, oracle, local, none) on the default day
``desl-2022-07-18``, with the comparison, the paper's figures and ``report.html``.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from voltsense.cli import simulate as simulate_cli
from voltsense.scenario.loader import DEFAULT_SCENARIO


def register(subparsers: Any) -> None:
    parser = subparsers.add_parser(
        "demo",
        help="every controller on the default day, compared, with the report",
        description="Run the main job on the built-in default scenario "
        f"({DEFAULT_SCENARIO}): a closed-loop day for every controller, the comparison, "
        "the paper's figures and report.html in --out. The same as "
        "'voltsense simulate --controller all'.",
    )
    parser.add_argument(
        "--out",
        type=Path,
        default=Path("out/demo"),
        metavar="DIR",
        help="output directory (default: %(default)s)",
    )
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    return simulate_cli.run(
        argparse.Namespace(
            scenario=DEFAULT_SCENARIO,
            overrides=[],
            controller="all",
            out=args.out,
            quiet=args.quiet,
        )
    )
