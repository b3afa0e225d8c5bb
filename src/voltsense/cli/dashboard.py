"""``voltsense dashboard``: the live web page of a run, served from its SQLite log."""

from __future__ import annotations

import argparse
import sys
from typing import Any

from voltsense.cli.common import add_overrides

DEFAULT_BIND = "127.0.0.1:8050"  # voltsense.dashboard.security.DEFAULT_BIND (no import here)
DEFAULT_TOKEN_ENV = "VOLTSENSE_DASHBOARD_TOKEN"

EPILOG = f"""\
The page (http://HOST:PORT/) shows the measured voltages of the last hour with the limits
and the learned margin, the coefficient estimates with their intervals, each plant's
setpoint against its MPP power and its Q, the counters, the last cycle and how stale each
PMU's data are, with a banner when the loop falls back or a PMU is silent. It is pushed to
the browser (server-sent events) at each cycle and needs no internet: every script and
style is served by the package. GET /api/state gives the same state as JSON (see
docs/live.md); the server only reads the log and cannot change anything.

Security: the server binds loopback by default. A non-loopback --bind needs a token in
${DEFAULT_TOKEN_ENV} (at least 16 characters); every request must then carry it
(Authorization: Bearer TOKEN, or open the page once as /?token=TOKEN, which sets a cookie).

examples:
  voltsense dashboard --log out/site-loopback.sqlite
  voltsense dashboard --site examples/site-loopback.toml --bind 127.0.0.1:8051
  {DEFAULT_TOKEN_ENV}=$(python -c 'import secrets; print(secrets.token_urlsafe(24))') \\
      voltsense dashboard --log run.sqlite --bind 0.0.0.0:8050
  voltsense run --site examples/site-loopback.toml --dashboard     (the same, beside a run)
"""


def add_dashboard_options(parser: argparse.ArgumentParser) -> None:
    """``--token-env`` and ``--silent-after`` (shared with ``run --dashboard``)."""
    parser.add_argument(
        "--token-env",
        default=DEFAULT_TOKEN_ENV,
        metavar="NAME",
        help="environment variable holding the dashboard token (default: %(default)s)",
    )


def register(subparsers: Any) -> None:
    parser = subparsers.add_parser(
        "dashboard",
        help="serve the live web dashboard of a run from its SQLite log (read-only)",
        description="Serve a read-only web page of a live run from its SQLite run log.",
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    source = parser.add_mutually_exclusive_group(required=True)
    source.add_argument("--log", metavar="FILE", help="the run log (SQLite) of 'voltsense run'")
    source.add_argument(
        "--site",
        metavar="FILE",
        help="a site file: its [log] path, and the voltage limits of its scenario and [set]",
    )
    add_overrides(parser, help="with --site: a scenario override, as given to 'run' (repeatable)")
    parser.add_argument(
        "--bind",
        default=DEFAULT_BIND,
        metavar="HOST:PORT",
        help="address to listen on (default: %(default)s; port 0 picks a free one)",
    )
    add_dashboard_options(parser)
    parser.add_argument(
        "--silent-after",
        type=float,
        default=5.0,
        metavar="SECONDS",
        help="a PMU bus without data for longer is flagged silent (default: %(default)s)",
    )
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Serve until SIGINT/SIGTERM."""
    from pathlib import Path

    from voltsense.dashboard.reader import Limits, limits_of_scenario
    from voltsense.dashboard.security import parse_bind, token_from_env
    from voltsense.dashboard.server import DashboardServer
    from voltsense.errors import ConfigError

    if not args.silent_after > 0:
        raise ConfigError(f"--silent-after={args.silent_after}; allowed: a number of seconds > 0")
    limits: Limits | None = None
    if args.site is not None:
        from voltsense.live.site import load_site

        site = load_site(args.site)
        log_path = Path(site.log_path)
        overrides = (*site.override_items, *args.overrides)
        limits = limits_of_scenario(site.scenario, overrides)
        if limits is not None:
            limits = Limits(limits.v_min_pu, limits.v_max_pu, f"site file {args.site}")
    else:
        if args.overrides:
            raise ConfigError("--set needs --site (the log does not name a scenario file)")
        log_path = Path(args.log)
        if not log_path.exists():
            raise ConfigError(f"--log {log_path}: no such file")
    bind = parse_bind(args.bind)
    token = token_from_env(bind, env=args.token_env)
    server = DashboardServer(
        log_path, bind=bind, token=token, limits=limits, silent_after_s=args.silent_after
    )
    server.reader.state()  # refuses a file that is not a run log before serving
    note = " (token required)" if token else ""
    print(
        f"voltsense dashboard: serving {server.url}{note} from {log_path}; Ctrl-C stops",
        file=sys.stderr,
        flush=True,
    )
    server.serve()
    return 0
