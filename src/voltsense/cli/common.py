"""Options several subcommands share."""

from __future__ import annotations

import argparse


def add_overrides(parser: argparse.ArgumentParser, *, help: str) -> None:
    """``--set KEY=VALUE`` (repeatable) into ``args.overrides``: scenario key overrides."""
    parser.add_argument(
        "--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE", help=help
    )
