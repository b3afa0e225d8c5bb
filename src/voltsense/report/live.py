"""``voltsense log report``: one offline HTML page of a live run, from its SQLite log.

The log is opened read-only (a run may still be writing it, or have been killed). The page
holds the PMU voltages over the run against the limits, each plant's setpoints, the cycle
times, the cycles' outcome (fallbacks by reason, triggered cycles), the counters the log
knows and the latest events; figures are PNGs embedded in the page, so it is one file that
opens anywhere without a network.
"""

from __future__ import annotations

import base64
import html
import io
import json
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from voltsense import __version__
from voltsense.errors import ConfigError

__all__ = ["write_live_report"]

STYLE = """
body { font-family: system-ui, sans-serif; max-width: 1050px; margin: 2em auto; color: #222; }
h1 { font-size: 1.5em; } h2 { margin-top: 1.5em; border-bottom: 1px solid #ddd; }
table { border-collapse: collapse; margin: 0.6em 0; font-size: 0.85em; display: block;
        overflow-x: auto; }
th, td { border: 1px solid #ccc; padding: 3px 8px; text-align: right; }
th:first-child, td:first-child { text-align: left; }
img { max-width: 100%; border: 1px solid #eee; margin: 0.4em 0; }
.note { color: #555; font-size: 0.9em; }
"""


def _png(fig: Any) -> str:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100)
    import matplotlib.pyplot as plt

    plt.close(fig)
    data = base64.b64encode(buf.getvalue()).decode("ascii")
    return f'<img alt="figure" src="data:image/png;base64,{data}">'


def _detail(value: Any) -> dict[str, Any]:
    if isinstance(value, dict):
        return value
    if not value:
        return {}
    try:
        out = json.loads(value)
    except (TypeError, ValueError):
        return {}
    return out if isinstance(out, dict) else {}


def _voltage_figure(meas: pd.DataFrame, v_min: float | None, v_max: float | None) -> str:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cols = [c for c in meas.columns if c.startswith("vm_pu.")]
    fig, ax = plt.subplots(figsize=(10, 3.6), constrained_layout=True)
    for c in cols[:12]:
        ax.plot(meas.index, meas[c], lw=0.8, label=c.removeprefix("vm_pu."))
    if len(cols) > 12:
        rest = meas[cols[12:]]
        ax.fill_between(meas.index, rest.min(axis=1), rest.max(axis=1), color="0.8", label="others")
    for limit in (v_min, v_max):
        if limit is not None:
            ax.axhline(limit, color="k", ls=":", lw=0.8)
    ax.set_ylabel("measured |V| [pu]")
    ax.set_xlabel("UTC")
    ax.grid(alpha=0.3)
    ax.legend(loc="center left", bbox_to_anchor=(1.0, 0.5), fontsize=8)
    return _png(fig)


def _setpoint_figure(sp: pd.DataFrame) -> str:
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 3.0), constrained_layout=True)
    for plant, rows in sp.groupby("plant"):
        p = rows["p_kw"].to_numpy(dtype=float)
        axes[0].step(
            rows["timestamp"], np.where(np.isfinite(p), p, np.nan), where="post", label=str(plant)
        )
        axes[1].step(rows["timestamp"], rows["q_kvar"], where="post", label=str(plant))
    axes[0].set_ylabel("P cap [kW] (∞: uncapped)")
    axes[1].set_ylabel("Q setpoint [kvar]")
    for ax in axes:
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
        ax.set_xlabel("UTC")
    return _png(fig)


def _cycle_figure(cycles: pd.DataFrame) -> str:
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(10, 2.6), constrained_layout=True)
    ax.plot(cycles["timestamp"], cycles["duration_ms"], ".", ms=3)
    ax.set_ylabel("cycle [ms]")
    ax.set_xlabel("UTC")
    ax.grid(alpha=0.3)
    return _png(fig)


def write_live_report(
    log_path: Path,
    out: Path,
    *,
    v_min_pu: float | None = None,
    v_max_pu: float | None = None,
    events: int = 50,
) -> Path:
    """Write ``out`` (one HTML file) from the run log ``log_path``; return ``out``.

    Parameters
    ----------
    log_path : path
        The SQLite log of ``voltsense run``.
    out : path
        The HTML file to write.
    v_min_pu, v_max_pu : float, optional
        Limits drawn on the voltage figure [pu].
    events : int
        How many of the latest events are listed.
    """
    from voltsense.live.log import RunLog

    log_path = Path(log_path)
    if not log_path.is_file():
        raise ConfigError(f"log report: {log_path}: no such file")
    with RunLog(log_path, readonly=True) as lg:
        meas = lg.measurements()
        sp = lg.setpoints()
        cycles = lg.cycles()
        ev = lg.events()
        sessions = lg.sessions()
    details = [_detail(d) for d in cycles["detail"]] if len(cycles) else []
    reasons: dict[str, int] = {}
    triggered: dict[str, int] = {}
    for d in details:
        if d.get("fallback"):
            r = str(d.get("reason") or "unknown")
            reasons[r] = reasons.get(r, 0) + 1
        if d.get("triggered"):
            t = str(d["triggered"])
            triggered[t] = triggered.get(t, 0) + 1
    dur = cycles["duration_ms"].to_numpy(dtype=float) if len(cycles) else np.zeros(0)
    dur = dur[np.isfinite(dur)]
    summary = {
        "measurement rows": len(meas),
        "first row (UTC)": str(meas.index[0]) if len(meas) else "—",
        "last row (UTC)": str(meas.index[-1]) if len(meas) else "—",
        "cycles": len(cycles),
        "fallbacks": sum(reasons.values()),
        "fallback reasons": ", ".join(f"{k}: {v}" for k, v in sorted(reasons.items())) or "none",
        "triggered cycles": ", ".join(f"{k}: {v}" for k, v in sorted(triggered.items())) or "none",
        "cycle ms p50 / p99": (
            f"{np.percentile(dur, 50):.2f} / {np.percentile(dur, 99):.2f}" if dur.size else "—"
        ),
        "setpoints": len(sp),
        "setpoints acknowledged": int((sp["status"] == "acked").sum()) if len(sp) else 0,
        "sessions": len(sessions),
    }
    parts = [
        "<!doctype html><html><head><meta charset='utf-8'>",
        f"<title>voltsense live run: {html.escape(log_path.name)}</title>",
        f"<style>{STYLE}</style></head><body>",
        f"<h1>voltsense live run: <code>{html.escape(log_path.name)}</code></h1>",
        f"<p class='note'>voltsense {html.escape(__version__)}; read from the run log "
        "(read-only). Voltages are what the PMUs reported; there is no ground truth in a live "
        "run.</p>",
        "<h2>Summary</h2>",
        pd.DataFrame({"": list(summary.values())}, index=list(summary)).to_html(border=0),
    ]
    if len(meas):
        parts += ["<h2>Measured voltages</h2>", _voltage_figure(meas, v_min_pu, v_max_pu)]
    if len(sp):
        parts += ["<h2>Setpoints</h2>", _setpoint_figure(sp)]
    if len(cycles):
        parts += ["<h2>Cycle times</h2>", _cycle_figure(cycles)]
    if len(ev):
        latest = ev.tail(events)
        cols = [c for c in ("timestamp", "severity", "source", "message") if c in latest.columns]
        parts += [
            f"<h2>Latest events ({len(latest)} of {len(ev)})</h2>",
            latest[cols].to_html(border=0, index=False, escape=True),
        ]
    parts.append("</body></html>")
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text("\n".join(parts), encoding="utf-8")
    return out
