"""``voltsense scenario``: list the built-in scenarios, print a complete one, list its keys."""

from __future__ import annotations

import argparse
import sys
from typing import Any

from voltsense.cli.common import add_overrides
from voltsense.scenario.loader import BUILTIN_SCENARIOS, DEFAULT_SCENARIO, load_scenario
from voltsense.scenario.schema import describe_keys

EPILOG = """\
A scenario is a TOML file (or a built-in name). 'show' prints it complete: every key
with its value, defaults filled in, units and meanings as comments; the output is
itself a valid scenario file. A file may start from another scenario with
extends = "NAME|FILE" and change only some keys.

--set KEY=VALUE changes any key, with the same validation as the file (every problem
is listed at once). Tables by dots, [[pv]], [[load]] and [[prosumer]] items by name
or index; lists as B01,B03 or as TOML ["B01", "B03"].

examples:
  voltsense scenario list
  voltsense scenario show                                 the default (desl-2022-07-18)
  voltsense scenario show cigre-lv-residential
  voltsense scenario show --set weather.sky=cloudy --set pv.PV1.kwp=18 > my.toml
  voltsense scenario show my.toml --no-comments
  voltsense scenario keys                                 every key, default and range
"""


def register(subparsers: Any) -> None:
    """Add the ``scenario`` subcommand and its ``list``, ``show`` and ``keys`` actions."""
    parser = subparsers.add_parser(
        "scenario",
        help="list, show and check day scenarios (TOML)",
        description="Day scenarios: the network, the day, weather, PV plants, loads, the "
        "slack voltage, sensors and control settings.",
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    actions = parser.add_subparsers(title="actions", dest="action", metavar="ACTION")

    p_list = actions.add_parser("list", help="list the built-in scenarios")
    p_list.set_defaults(func=_list)

    p_show = actions.add_parser(
        "show",
        help="print a complete scenario as TOML (after --set overrides)",
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p_show.add_argument(
        "scenario",
        nargs="?",
        default=DEFAULT_SCENARIO,
        metavar="NAME|FILE",
        help=f"built-in name or TOML file (default: {DEFAULT_SCENARIO})",
    )
    add_overrides(p_show, help="override one key (repeatable), e.g. --set weather.sky=cloudy")
    p_show.add_argument("--no-comments", action="store_true", help="print keys and values only")
    p_show.set_defaults(func=_show)

    p_keys = actions.add_parser("keys", help="list every scenario key with its default")
    p_keys.set_defaults(func=_keys)

    from voltsense.scenario.new import add_new_parser

    add_new_parser(actions)

    parser.set_defaults(func=lambda args: _usage(parser))


def _usage(parser: argparse.ArgumentParser) -> int:
    parser.print_help()
    return 2


def _list(args: argparse.Namespace) -> int:
    for name in BUILTIN_SCENARIOS:
        s = load_scenario(name)
        mark = " (default)" if name == DEFAULT_SCENARIO else ""
        print(f"{name}{mark}\n    {s.description}")
        print(
            f"    network {s.grid.network}, {s.time.date.isoformat()}, sky {s.weather.sky}, "
            f"{len(s.pv)} PV plant(s) ({len(s.controllable_pv)} controllable)"
        )
    return 0


def _show(args: argparse.Namespace) -> int:
    scenario = load_scenario(args.scenario, overrides=args.overrides)
    sys.stdout.write(scenario.to_toml(comments=not args.no_comments))
    return 0


def _keys(args: argparse.Namespace) -> int:
    rows = describe_keys()
    for k in rows:
        default = "(required)" if k.required else repr(k.default)
        allowed = ", ".join(map(str, k.allowed))
        unit = f" [{k.unit}]" if k.unit else ""
        print(f"{k.key}{unit}: {k.kind} = {default}" + (f"; allowed {allowed}" if allowed else ""))
        if k.doc:
            print(f"    {k.doc}")
    return 0
