"""Does the dashboard delay a control cycle? Cycle times of ``run`` without a dashboard,
with ``--dashboard`` and no browser, and with a headless Chromium connected to it.

Each configuration runs ``emulate`` + ``run`` on loopback for ``--cycles`` cycles of
``--period`` seconds; the rounds interleave the three configurations (the machine's other
load changes over minutes). Figures from the run logs' ``cycles`` table: ``duration_ms``
(the loop's computation: estimation, forecast, margin, solve) and ``frame_to_wire_ms``
(from the frame that completes the cycle's second to the setpoints on the wire).

    python benchmarks/bench_dashboard.py                      # the measurement
    python benchmarks/bench_dashboard.py --screenshot docs/img/dashboard.png

The screenshot mode runs the same loopback pair for ``--seconds`` and saves the page.
Needs Debian's chromium and playwright (the test extra).
"""

from __future__ import annotations

import argparse
import json
import sqlite3
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from tests.dashboard.conftest import chromium_path  # noqa: E402
from tests.dashboard.live_harness import FAST, live_run  # noqa: E402

CONFIGS = ("no dashboard", "dashboard, no browser", "dashboard + browser")


def _cycle_times(log: Path) -> tuple[np.ndarray, np.ndarray]:
    con = sqlite3.connect(f"file:{log}?mode=ro", uri=True)
    rows = con.execute("SELECT duration_ms, detail FROM cycles ORDER BY t_ns").fetchall()
    con.close()
    rows = rows[2:]  # the first cycles include imports and the first solves
    dur = np.array([r[0] for r in rows if r[0] is not None], dtype=float)
    wire = np.array([json.loads(r[1]).get("frame_to_wire_ms", np.nan) for r in rows], float)
    return dur, wire[np.isfinite(wire)]


def _open_browser(url: str) -> tuple[Any, Any, Any]:
    from playwright.sync_api import sync_playwright

    path = chromium_path()
    if path is None:
        raise SystemExit("Debian's chromium is not installed (apt-get install -y chromium)")
    pw = sync_playwright().start()
    browser = pw.chromium.launch(executable_path=path, args=["--no-sandbox"])
    page = browser.new_page(viewport={"width": 1400, "height": 1000})
    page.goto(url)
    return pw, browser, page


def measure(*, cycles: int, period_s: int, rounds: int) -> dict[str, dict[str, np.ndarray]]:
    overrides = {**FAST, "control.period_s": period_s, "control.deadline_s": 0.75 * period_s}
    got: dict[str, dict[str, list[np.ndarray]]] = {c: {"cycle": [], "wire": []} for c in CONFIGS}
    for r in range(rounds):
        for config in CONFIGS:
            with tempfile.TemporaryDirectory() as tmp:
                dashboard = config != "no dashboard"
                with live_run(Path(tmp), dashboard=dashboard, overrides=overrides) as live:
                    browser = _open_browser(live.url) if config == "dashboard + browser" else None
                    try:
                        time.sleep(cycles * period_s + period_s)
                        if browser is not None:  # the page was live all along
                            n = browser[2].evaluate("() => window.voltsenseDashboard.updates")
                            assert n > cycles, n
                    finally:
                        if browser is not None:
                            browser[1].close()
                            browser[0].stop()
                    log = live.log
                    time.sleep(0.5)
                    dur, wire = _cycle_times(log)
                got[config]["cycle"].append(dur)
                got[config]["wire"].append(wire)
                print(f"  round {r + 1} {config}: {len(dur)} cycles", flush=True)
    return {c: {k: np.concatenate(v) for k, v in d.items()} for c, d in got.items()}


def report(results: dict[str, dict[str, np.ndarray]]) -> None:
    print(
        f"{'configuration':<24} {'n':>4} {'cycle p50':>10} {'p99':>8} {'max':>8}   "
        f"{'frame->wire p50':>15} {'p99':>8}"
    )
    for config, d in results.items():
        c, w = d["cycle"], d["wire"]
        c50, c99, w50, w99 = (np.percentile(x, q) for x, q in ((c, 50), (c, 99), (w, 50), (w, 99)))
        print(
            f"{config:<24} {len(c):>4} {c50:>8.2f}ms {c99:>6.2f}ms {c.max():>6.2f}ms   "
            f"{w50:>13.2f}ms {w99:>6.2f}ms"
        )


def screenshot(out: Path, *, seconds: float) -> None:
    with tempfile.TemporaryDirectory() as tmp, live_run(Path(tmp)) as live:
        pw, browser, page = _open_browser(live.url)
        try:
            time.sleep(seconds)
            out.parent.mkdir(parents=True, exist_ok=True)
            page.screenshot(path=str(out), full_page=True)
        finally:
            browser.close()
            pw.stop()
    print(f"wrote {out}")


def run() -> None:
    """``make bench`` entry: a shorter measurement."""
    report(measure(cycles=30, period_s=2, rounds=1))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--cycles", type=int, default=60, help="cycles per configuration and round")
    ap.add_argument("--period", type=int, default=2, help="control period [s]")
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--screenshot", type=Path, metavar="PNG", help="save a screenshot instead")
    ap.add_argument("--seconds", type=float, default=90.0, help="run time before the screenshot")
    args = ap.parse_args()
    if args.screenshot is not None:
        screenshot(args.screenshot, seconds=args.seconds)
        return 0
    report(measure(cycles=args.cycles, period_s=args.period, rounds=args.rounds))
    return 0


if __name__ == "__main__":
    sys.exit(main())
