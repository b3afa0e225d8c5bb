"""``voltsense run``: the control loop live, against the site's PMUs and inverters."""

from __future__ import annotations

import argparse
import asyncio
import json
import signal
import sys
from typing import Any

from voltsense.cli.common import add_overrides
from voltsense.errors import ConfigError

EPILOG = """\
One PDC client per [[pmu]] (CFG-2, turn on, reconnect with backoff), frames aligned into
1-s rows by their time stamps, the control loop of 'simulate' every control.period_s (at
UTC multiples of it), setpoints out over authenticated UDP or SunSpec Modbus, and
everything in the SQLite log of the site file ([log] path): measurements, estimates,
setpoints with their delivery status, cycles, events, and the loop's state after every
cycle. Started again on the same log, it resumes from that state and appends.

Prints "voltsense run: ready ..." on stderr once connecting, and at the end (after
--duration, or on SIGTERM/SIGINT) one JSON line of counters on stdout: frames_received,
frames_rejected, cycles, fallbacks, setpoints_sent, and more.

No grid model and no twin: everything comes from the site file (PMU channels and base
voltages, inverters with their ratings and PV arrays, [control] limits, period and window,
[location] for the PV model's sun; docs/live.md). The estimator starts from --seed FILE (a
recording of 'voltsense record', seeded as 'simulate' seeds its RLS, the code of
'voltsense estimate --method sf'; a recording whose buses differ from the site's is refused,
naming the missing columns), else from the log's checkpoint, else in safe mode: an empty
estimator that learns online, and no setpoint until every plant's Kp intervals are usable.

examples:
  voltsense run --site examples/site-loopback.toml --duration 300
  voltsense run --site site.toml --seed day.parquet
  voltsense run --site examples/site-loopback.toml --set control.period_s=10 \\
      --set control.deadline_s=5
  voltsense run --site site.toml --controller nonrobust
"""


# The controllers `run` offers (kept here so that --help needs no heavy import; the runner
# checks the same tuple, tests/live/test_live_cli.py keeps the two equal).
LIVE_CONTROLLERS: tuple[str, ...] = ("robust", "nonrobust", "none")


def register(subparsers: Any) -> None:
    parser = subparsers.add_parser(
        "run",
        help="run the controller live against PMU streams and inverters (see a site file)",
        description="Run the control loop live: read the site's PMUs (C37.118.2), control "
        "the site's inverters, log everything to the site's run log.",
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--site", required=True, metavar="FILE", help="site file (TOML)")
    parser.add_argument(
        "--duration",
        type=float,
        default=None,
        metavar="SECONDS",
        help="stop after this many seconds (default: run until SIGTERM/SIGINT)",
    )
    add_overrides(
        parser,
        help="override a control.* or estimation.* key of the site file, after its [set] "
        "(repeatable)",
    )
    parser.add_argument(
        "--controller",
        default="robust",
        choices=LIVE_CONTROLLERS,
        help="controller of the loop (default: %(default)s)",
    )
    parser.add_argument(
        "--stale-after",
        type=float,
        default=10.0,
        metavar="SECONDS",
        help="a cycle whose newest complete measurement is older falls back (default: %(default)s)",
    )
    parser.add_argument(
        "--dashboard",
        nargs="?",
        const="127.0.0.1:8050",
        default=None,
        metavar="HOST:PORT",
        help="serve the live dashboard beside the run (default address: %(const)s; see "
        "'voltsense dashboard --help')",
    )
    parser.add_argument(
        "--seed",
        default=None,
        metavar="FILE",
        help="seed the estimator from a recording ('voltsense record', the 'estimate' input "
        "format); on resume the rest of the checkpoint is kept",
    )
    parser.add_argument(
        "--safe-start",
        action="store_true",
        help="accepted for old scripts: with neither --seed nor a checkpoint, run always "
        "starts in safe mode (an empty estimator, no setpoint until the plants' intervals "
        "are usable)",
    )
    parser.add_argument(
        "--reset-estimator",
        action="store_true",
        help="resume from the log's checkpoint but seed the estimator again (the way out "
        "of a checkpoint refused as implausible)",
    )
    parser.add_argument(
        "-q",
        "--quiet",
        action="store_true",
        help="no line per cycle on stderr (time, max voltage, setpoints, status, fallbacks)",
    )
    parser.add_argument("-v", "--verbose", action="store_true", help="log connections too")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace, *, sun_clock: Any = None) -> int:
    """Run live until --duration or a signal; exit code 0 after a clean stop.

    ``sun_clock`` (loop second -> UTC seconds of the sun, for the PV model) is a hook for a
    test against ``voltsense emulate --speed``; the command line always uses the wall
    clock's sun.
    """
    from voltsense.cli.emulate import configure_logging
    from voltsense.live.runner import Runner
    from voltsense.live.setup import live_setup
    from voltsense.live.site import load_site

    configure_logging(args.verbose)
    if args.duration is not None and not args.duration > 0:
        raise ConfigError(f"--duration={args.duration}; allowed: a number of seconds > 0")
    site = load_site(args.site)
    setup = live_setup(site, overrides=args.overrides)
    runner = Runner(
        setup,
        site,
        controller=args.controller,
        stale_after_s=args.stale_after,
        reset_estimator=args.reset_estimator,
        seed_file=args.seed,
        safe_start=args.safe_start,
        sun_clock=sun_clock,
    )
    if not args.quiet:
        runner.on_cycle = cycle_line
    counters = asyncio.run(_run(runner, args.duration, dashboard=args.dashboard))
    print(json.dumps(counters), flush=True)
    return 0


def format_cycle(runner: Any, rec: Any) -> str:
    """One short line about a cycle: UTC time, cycle number, the highest measured voltage,
    the setpoints, the status and the fallbacks so far."""
    import datetime as dt
    import math

    when = dt.datetime.fromtimestamp(rec.second, dt.UTC).strftime("%H:%M:%S")
    vmax = runner.last_vm_max_pu
    parts = [
        f"{name} {'no cap' if not math.isfinite(p) else f'{p:.2f} kW'} {q:+.2f} kvar"
        for name, p, q in zip(runner._plant_names, rec.p_kw, rec.q_kvar, strict=True)
    ]
    status = f"fallback ({rec.reason})" if rec.fallback else str(rec.status)
    return (
        f"voltsense run: {when} cycle {runner.loop.counters.cycles}: max |V| "
        f"{'-' if math.isnan(vmax) else f'{vmax:.4f} pu'}; {'; '.join(parts)}; {status}; "
        f"fallbacks {runner.loop.counters.fallbacks}"
    )


def cycle_line(runner: Any, rec: Any) -> None:
    """Print :func:`format_cycle` on stderr (stdout keeps the one JSON line)."""
    print(format_cycle(runner, rec), file=sys.stderr, flush=True)


async def _run(runner: Any, duration: float | None, *, dashboard: str | None) -> dict[str, Any]:
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    server = None
    if dashboard is not None:  # a read-only web page in its own thread (voltsense.dashboard)
        from voltsense.dashboard.server import start_beside

        server = start_beside(runner, bind=dashboard)
        print(f"voltsense run: dashboard on {server.url}", file=sys.stderr, flush=True)
    for sig in (signal.SIGTERM, signal.SIGINT):
        loop.add_signal_handler(sig, stop.set)

    def ready(r: Any) -> None:
        print(
            f"voltsense run: ready: {len(r.site.pmus)} PMUs, {len(r.site.inverters)} "
            f"inverters, period {r.period_s} s, log {r.site.log_path}",
            file=sys.stderr,
            flush=True,
        )

    try:
        result: dict[str, Any] = await runner.run(duration_s=duration, stop=stop, on_ready=ready)
    finally:
        for sig in (signal.SIGTERM, signal.SIGINT):
            loop.remove_signal_handler(sig)
        if server is not None:
            server.stop()
    return result
