"""``voltsense emulate``: the scenario's grid twin in real time behind the site's PMUs and
inverter endpoints (a hardware stand-in for ``voltsense run``)."""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import logging
import signal
import sys
from typing import Any

from voltsense.cli.common import add_overrides
from voltsense.errors import ConfigError

EPILOG = """\
The twin runs on the wall clock: each UTC second shows one second of the scenario day,
from --start on (the day repeats after the scenario's window). Every [[pmu]] of the site
file becomes a C37.118.2 PMU server (voltage phasor of its bus, current phasors of its
injections, with the scenario's transducer errors; the first PMU also carries GHI,
TEMP_AIR and the twin's second of day TWIN_S as analog channels, which 'run' and 'record'
never read); every [[inverter]]
becomes an authenticated UDP or SunSpec Modbus endpoint whose accepted setpoints the twin
applies from the next second.

Prints "voltsense emulate: ready ..." on stderr once every endpoint listens (with the UTC
second the twin's clock is anchored at: a test that shows 'run' the twin's sun at --speed
maps its clock from it, docs/live.md). SIGUSR1
prints the counters as one JSON line on stdout and carries on; SIGTERM or SIGINT (Ctrl-C)
stops cleanly and prints them a last time (frames_sent, setpoints_accepted,
setpoints_rejected, ...).

examples:
  voltsense emulate --site examples/site-loopback.toml
  voltsense emulate --site examples/site-loopback.toml --start 14:30 --set weather.sky=cloudy
  voltsense emulate --site site.toml --speed 10 --duration 600
"""


def register(subparsers: Any) -> None:
    parser = subparsers.add_parser(
        "emulate",
        help="run the grid twin in real time as PMUs (C37.118.2) and inverters (UDP, SunSpec)",
        description="Emulate the site of a site file: the scenario's grid twin in real time, "
        "exposed as the site's PMUs and inverter endpoints on their configured addresses.",
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--site", required=True, metavar="FILE", help="site file (TOML)")
    add_overrides(parser, help="override a scenario key, after the site file's [set] (repeatable)")
    parser.add_argument(
        "--start",
        default="12:00:00",
        metavar="HH:MM[:SS]",
        help="second of the scenario day (UTC) the twin starts at (default: %(default)s)",
    )
    parser.add_argument(
        "--speed",
        type=float,
        default=1.0,
        metavar="X",
        help="scenario seconds per wall-clock second; protocols keep real time "
        "(default: %(default)s)",
    )
    parser.add_argument(
        "--duration",
        type=float,
        default=None,
        metavar="SECONDS",
        help="stop after this many seconds (default: run until SIGTERM/SIGINT)",
    )
    parser.add_argument("-v", "--verbose", action="store_true", help="log connections too")
    parser.set_defaults(func=run)


def configure_logging(verbose: bool) -> None:
    """Warnings (or, verbose, info) of every voltsense module on stderr."""
    logging.basicConfig(
        level=logging.INFO if verbose else logging.WARNING,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
        stream=sys.stderr,
    )


def run(args: argparse.Namespace) -> int:
    """Emulate until stopped; exit code 0 after a clean stop."""
    from voltsense.live.clock import parse_time_of_day
    from voltsense.live.site import load_site
    from voltsense.simulation.engine import prepare

    configure_logging(args.verbose)
    start_s = parse_time_of_day(args.start)
    if args.duration is not None and not args.duration > 0:
        raise ConfigError(f"--duration={args.duration}; allowed: a number of seconds > 0")
    site = load_site(args.site)
    prep = prepare(site.scenario, overrides=[*site.override_items, *args.overrides])
    return asyncio.run(_serve(prep, site, start_s, args.speed, args.duration))


async def _serve(prep: Any, site: Any, start_s: int, speed: float, duration: float | None) -> int:
    from voltsense.live.emulator import Emulator

    emulator = Emulator(prep, site, start_s=start_s, speed=speed)
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()

    def status() -> None:
        print(json.dumps(emulator.counters), flush=True)

    for sig in (signal.SIGTERM, signal.SIGINT):
        loop.add_signal_handler(sig, stop.set)
    loop.add_signal_handler(signal.SIGUSR1, status)
    try:
        await emulator.start()
        print(
            f"voltsense emulate: ready: {len(site.pmus)} PMUs, {len(site.inverters)} "
            f"inverters; twin at {start_s // 3600:02d}:{start_s // 60 % 60:02d}:"
            f"{start_s % 60:02d} of {prep.inputs.day.date}, speed {speed:g}, anchor "
            f"{emulator.twin_clock.anchor_soc} (UTC s)",
            file=sys.stderr,
            flush=True,
        )
        with contextlib.suppress(TimeoutError):
            await asyncio.wait_for(stop.wait(), duration)
    finally:
        await emulator.stop()
        for sig in (signal.SIGTERM, signal.SIGINT, signal.SIGUSR1):
            loop.remove_signal_handler(sig)
    status()
    return 0
