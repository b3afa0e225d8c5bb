"""``voltsense record``: a site's PMUs into a measurement file, with no grid model."""

from __future__ import annotations

import argparse
import asyncio
import json
import signal
import sys
from pathlib import Path
from typing import Any

from voltsense.errors import ConfigError
from voltsense.estimation.defaults import DEFAULTS

EPILOG = """\
Reads every [[pmu]] of the site file (CFG-2, turn on, reconnect with backoff; the same
checks as 'run': one IDCODE per connection, the channel convention, the [limits] bounds),
aligns the reports into 1-s rows and commits them every second to a crash-safe log next
to the output (<out>.sqlite, or --log). At the end (after --duration, or on SIGTERM/SIGINT)
the whole log is written to --out in the 'voltsense estimate' input format: a timestamp
column, vm_pu.<bus> at the PMU buses, p_kw.<bus> and q_kvar.<bus> where a current phasor
is measured, ghi and temp_air from the first PMU's analog channels. Recording again with
the same output appends to its log. A JSON line of counters goes to stdout.

--probe: every --probe-period seconds each inverter's plant is, with probability 1/2,
capped at most --probe-share below the power it last delivered without a cap, else
released; each four-quadrant plant (q_control = true and s_kva in its [[inverter]])
also absorbs, with probability 1/2 and drawn apart, --probe-q-depth of its reactive
capability at that power, else q = 0 (docs/estimation.md, "Probing the seed's Q"); the
setpoints go out as 'run' sends them (UDP with acks, SunSpec) with the site's [actuation]
validity, are logged, appear as p_cap_kw.<plant> (NaN: no cap) and q_set_kvar.<plant>,
and every plant is released at the end. Each inverter's bus needs a current phasor.

The site file must say what each PMU streams (no grid model is read): per [[pmu]]
base_kv, voltage_buses (its own bus first) and current_buses.

examples:
  voltsense record --site site.toml --duration 3600 --out day.parquet
  voltsense record --site site.toml --duration 3600 --out probe.parquet --probe
  voltsense estimate day.parquet --out est
"""


def register(subparsers: Any) -> None:
    parser = subparsers.add_parser(
        "record",
        help="record a site's PMUs into a measurement file (no grid model needed)",
        description="Record the site's PMUs (C37.118.2) into a Parquet measurement file in "
        "the 'voltsense estimate' input format, through a crash-safe log.",
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--site", required=True, metavar="FILE", help="site file (TOML)")
    parser.add_argument(
        "--duration",
        type=float,
        required=True,
        metavar="SECONDS",
        help="record for this many seconds (SIGTERM/SIGINT stop earlier)",
    )
    parser.add_argument(
        "--out", type=Path, required=True, metavar="FILE", help="output file (.parquet)"
    )
    parser.add_argument(
        "--log", type=Path, default=None, metavar="FILE", help="the log (default <out>.sqlite)"
    )
    parser.add_argument(
        "--reduction",
        choices=("average", "decimate"),
        default="average",
        help="one row per second: the mean of the reports, or the report at the top of the "
        "second (default: %(default)s)",
    )
    parser.add_argument(
        "--probe",
        action="store_true",
        help="identification probing: random, bounded curtailment steps through the site's "
        "inverters (what a site needs before it can be controlled)",
    )
    parser.add_argument(
        "--probe-share",
        type=float,
        default=0.2,
        metavar="SHARE",
        help="largest step below a plant's power, (0, 0.5] (default: %(default)s)",
    )
    parser.add_argument(
        "--probe-period",
        type=int,
        default=30,
        metavar="SECONDS",
        help="seconds between steps (default: %(default)s)",
    )
    parser.add_argument(
        "--probe-q-depth",
        type=float,
        default=DEFAULTS.seed_probe_q_depth,
        metavar="SHARE",
        help="reactive steps of the four-quadrant plants, as a share of their reactive "
        "capability, [0, 1]; 0 = q stays 0 (default: %(default)s)",
    )
    parser.add_argument(
        "--probe-seed", type=int, default=0, metavar="N", help="seed of the random steps"
    )
    parser.add_argument("-v", "--verbose", action="store_true", help="log connections too")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Record until --duration or a signal; exit code 0 after a clean stop."""
    from voltsense.cli.emulate import configure_logging
    from voltsense.live.recorder import ProbeSettings, Recorder
    from voltsense.live.site import load_site

    configure_logging(args.verbose)
    if not args.duration > 0:
        raise ConfigError(f"--duration={args.duration}; allowed: a number of seconds > 0")
    site = load_site(args.site)
    probe = (
        ProbeSettings(
            share=args.probe_share,
            period_s=args.probe_period,
            seed=args.probe_seed,
            q_depth=args.probe_q_depth,
        )
        if args.probe
        else None
    )
    recorder = Recorder(site, args.out, log_path=args.log, reduction=args.reduction, probe=probe)
    counters = asyncio.run(_run(recorder, args.duration))
    print(json.dumps(counters), flush=True)
    return 0


async def _run(recorder: Any, duration: float) -> dict[str, Any]:
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGTERM, signal.SIGINT):
        loop.add_signal_handler(sig, stop.set)

    def ready(r: Any) -> None:
        print(
            f"voltsense record: ready: {len(r.site.pmus)} PMUs, log {r.log_path}",
            file=sys.stderr,
            flush=True,
        )

    try:
        result: dict[str, Any] = await recorder.run(duration_s=duration, stop=stop, on_ready=ready)
    finally:
        for sig in (signal.SIGTERM, signal.SIGINT):
            loop.remove_signal_handler(sig)
    return result
