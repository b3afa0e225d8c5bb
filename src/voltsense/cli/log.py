"""``voltsense log show``: the state of a run log, for people or (``--json``) for scripts."""

from __future__ import annotations

import argparse
import sys
from typing import Any

EPILOG = """\
'log show' reads the log read-only (also while 'run' writes it, or after a kill -9) and
prints the latest cycle, voltages, setpoints, coefficients with half-widths, counters and
status. --json prints the document of the dashboard's GET /api/state (docs/live.md), so

  voltsense log show out/site-loopback.sqlite --json | jq .cycle.status

'log export' writes the log's tables as Parquet into DIR: measurements.parquet in the
'voltsense estimate' input format (as simulate's), coefficients.parquet, setpoints.parquet,
cycles.parquet (the cycle detail as columns) and events.parquet.

'log report' writes one offline HTML page of the run: the measured voltages against the
limits, the plants' coefficients with their intervals, the setpoints against the MPP
forecast and the measured P, the cycle times, fallbacks and triggered cycles, the latest
events. --out DIR writes DIR/report.html and the PNG figures beside it. The log does not
say where the plants are: --site FILE gives their buses (else the scenario the log names).

examples:
  voltsense log show out/site-loopback.sqlite
  voltsense log show out/site-loopback.sqlite --json
  voltsense log export out/site-loopback.sqlite --out out/live-export
  voltsense estimate out/live-export/measurements.parquet --out out/live-est
  voltsense log report out/site-loopback.sqlite --out out/live-report.html
  voltsense log report out/site-loopback.sqlite --out out/live --site examples/site-loopback.toml
"""


def register(subparsers: Any) -> None:
    parser = subparsers.add_parser(
        "log",
        help="inspect the SQLite log of a live run ('log show', 'log export', 'log report')",
        description="Inspect the SQLite run log of 'voltsense run'.",
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    sub = parser.add_subparsers(title="log commands", dest="log_command", metavar="COMMAND")
    show = sub.add_parser(
        "show",
        help="the latest state of a run log (text, or --json)",
        description="Print the latest state of a run log.",
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    show.add_argument("log", metavar="LOG", help="the run log (SQLite)")
    show.add_argument("--json", action="store_true", help="print the /api/state JSON document")
    show.set_defaults(func=run_show)
    export = sub.add_parser(
        "export",
        help="the log's tables as Parquet files (measurements in the 'estimate' format)",
        description="Write the tables of a run log (read-only) as Parquet files into DIR.",
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    export.add_argument("log", metavar="LOG", help="the run log (SQLite)")
    export.add_argument("--out", required=True, metavar="DIR", help="the directory to write")
    export.set_defaults(func=run_export)
    report = sub.add_parser(
        "report",
        help="one offline HTML page of the run",
        description="Write one offline HTML page of a run from its log (read-only).",
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    report.add_argument("log", metavar="LOG", help="the run log (SQLite)")
    report.add_argument(
        "--out",
        required=True,
        metavar="FILE.html|DIR",
        help="the page to write; a directory (or a path without .html): DIR/report.html "
        "and the PNG figures beside it",
    )
    report.add_argument(
        "--site",
        default=None,
        metavar="FILE",
        help="the run's site file: the plants' buses for the coefficient and setpoint figures "
        "(the log does not hold them)",
    )
    report.add_argument("--v-min", type=float, default=None, metavar="PU", help="limit drawn")
    report.add_argument("--v-max", type=float, default=None, metavar="PU", help="limit drawn")
    report.set_defaults(func=run_report)
    parser.set_defaults(func=lambda args: _usage(parser))


def _usage(parser: argparse.ArgumentParser) -> int:
    parser.print_help(sys.stderr)
    return 2


def run_show(args: argparse.Namespace) -> int:
    from pathlib import Path

    from voltsense.dashboard.app import dumps
    from voltsense.dashboard.reader import LogReader
    from voltsense.errors import ConfigError

    path = Path(args.log)
    if not path.exists():
        raise ConfigError(f"log show: {path}: no such file")
    reader = LogReader(path)
    try:
        state = reader.state()
    finally:
        reader.close()
    if args.json:
        print(dumps(state))
        return 0
    print(format_state(state))
    return 0


def run_export(args: argparse.Namespace) -> int:
    from pathlib import Path

    from voltsense.live.export import export_log

    for item in export_log(Path(args.log), Path(args.out)):
        print(f"log export: {item.path} ({item.rows} rows)", file=sys.stderr)
    return 0


def run_report(args: argparse.Namespace) -> int:
    from pathlib import Path

    from voltsense.report.live import write_live_report

    out = write_live_report(
        Path(args.log),
        Path(args.out),
        v_min_pu=args.v_min,
        v_max_pu=args.v_max,
        site=None if args.site is None else Path(args.site),
    )
    print(f"report: {out}")
    return 0


def format_state(state: dict[str, Any]) -> str:
    """A few readable lines of a state document."""

    def num(v: Any, fmt: str) -> str:
        return "—" if v is None else format(v, fmt)

    lines = [f"log        {state['log']}  ({state.get('scenario')}, {state.get('controller')})"]
    lines.append(f"status     {state['status']['level']}")
    lines += [f"  ! {b['message']}" for b in state["status"]["banners"]]
    c = state.get("cycle")
    if c:
        lines.append(
            f"cycle      {c['cycle']} at {c['timestamp']}: {c['status']}"
            + (f" (fallback: {c['reason']})" if c["fallback"] else "")
            + f", {num(c['duration_ms'], '.1f')} ms (solve {num(c['solve_ms'], '.1f')} ms)"
        )
    v = state.get("voltages")
    if v:
        lines.append(
            f"voltages   at {v['timestamp']}: "
            + ", ".join(f"{b} {num(x, '.4f')}" for b, x in v["vm_pu"].items())
            + " pu"
        )
    for s in state.get("setpoints", []):
        cap = num(s["p_kw"], ".2f") if s["capped"] else "no cap"
        lines.append(
            f"setpoint   {s['plant']}: P cap {cap} kW (MPP {num(s['p_mpp_kw'], '.2f')} kW), "
            f"Q {num(s['q_kvar'], '.2f')} kvar, {s['source']}, {s['status'] or 'pending'}"
        )
    k = state.get("counters", {})
    keys = ("frames_received", "frames_rejected", "cycles", "fallbacks", "setpoints_sent")
    lines.append(
        f"counters   ({k.get('source')}) "
        + ", ".join(f"{key} {k.get(key, '—') if k.get(key) is not None else '—'}" for key in keys)
        + f", setpoints_acked {k.get('setpoints_acked')}"
    )
    coef = state.get("coefficients")
    if coef:
        lines.append(f"estimates  at {coef['timestamp']} ({len(coef['rows'])} coefficients):")
        lines += [
            f"  {r['name']:<14} {num(r['coef'], '+.3e')} ± {num(r['half_width'], '.3e')}"
            for r in coef["rows"]
        ]
    return "\n".join(lines)
