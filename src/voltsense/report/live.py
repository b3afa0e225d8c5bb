"""``voltsense log report``: one offline HTML page of a live run, from its SQLite log.

The log is opened read-only (a run may still be writing it, or have been killed). The page
holds the figures of ``simulate``'s report that a live run has data for: the PMU voltages
over the run against the limits, the controllable plants' own coefficients with their
interval bands, each plant's setpoints against its MPP forecast (and the measured P at its
bus), the cycle times; then the cycles' outcome (fallbacks by reason, triggered cycles), the
counters the log knows and the latest events. Figures are PNGs embedded in the page, so it is
one file that opens anywhere without a network; with a directory as ``out`` the PNGs are also
written beside ``report.html``, as ``simulate`` does.

The plants' buses (and which plants are four-quadrant) come from the site file when one is
given, else from the run's ``loop`` checkpoint (``plant_buses``, ``plant_q_control``, written
by ``run`` since they were added), else from the scenario named in the checkpoint when it can
be read, else they are unknown: then the coefficient figure shows each injection bus's own
``Kp[j,j]`` (and ``Kq[j,j]``), and says so in its title.
"""

from __future__ import annotations

import base64
import html
import io
import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from voltsense import __version__
from voltsense.errors import ConfigError, VoltsenseError

__all__ = [
    "MAX_COEFFICIENTS",
    "MAX_PLANTS",
    "PlantInfo",
    "report_coefficients",
    "write_live_report",
]

#: At most this many coefficient panels (as ``simulate``'s report).
MAX_COEFFICIENTS = 8
#: At most this many plant panels in the setpoint figure.
MAX_PLANTS = 8
#: Units of the coefficients by kind.
COEFFICIENT_UNIT = {"p": "pu/kW", "q": "pu/kvar", "v0": "pu/pu"}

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


@dataclass(frozen=True, slots=True)
class PlantInfo:
    """Where a controllable plant is: its bus, and whether it takes Q setpoints.

    Attributes
    ----------
    name : str
        The plant (``"PV1"``), as in the log's setpoints.
    bus : str
        Its bus (``"B11"``).
    q_control : bool
        Four-quadrant (takes Q setpoints).
    """

    name: str
    bus: str
    q_control: bool


@dataclass(frozen=True, slots=True)
class _Figure:
    """A rendered figure: the PNG file name it gets in a directory, and its bytes."""

    name: str
    png: bytes

    def img(self) -> str:
        data = base64.b64encode(self.png).decode("ascii")
        return f'<img alt="{html.escape(self.name)}" src="data:image/png;base64,{data}">'


def _render(fig: Any, name: str) -> _Figure:
    import matplotlib.pyplot as plt

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100)
    plt.close(fig)
    return _Figure(name, buf.getvalue())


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


def _voltage_figure(meas: pd.DataFrame, v_min: float | None, v_max: float | None) -> _Figure:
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
    return _render(fig, "voltages.png")


def _highest_bus(meas: pd.DataFrame, outputs: Sequence[str]) -> str | None:
    """The output bus with the highest measured voltage over the run (``simulate`` takes the
    highest without control; a live run has no such counterfactual)."""
    peaks = {
        b: float(np.nanmax(meas[f"vm_pu.{b}"].to_numpy(dtype=float)))
        for b in outputs
        if f"vm_pu.{b}" in meas and meas[f"vm_pu.{b}"].notna().any()
    }
    return max(peaks, key=lambda b: peaks[b]) if peaks else None


def report_coefficients(
    est: pd.DataFrame, plants: Sequence[PlantInfo] | None, meas: pd.DataFrame
) -> tuple[list[tuple[str, str, str]], str]:
    """The coefficients the report draws, as ``(kind, bus, wrt_bus)``, and what they are.

    With the plants known, as ``simulate``'s report: for each plant at bus ``j``,
    ``Kp[j,j]`` and ``Kp[w,j]`` (``w`` the output bus with the highest measured voltage),
    and the same ``Kq`` for four-quadrant plants. Without, each injection bus's own
    ``Kp[j,j]``, then ``Kq[j,j]``. At most :data:`MAX_COEFFICIENTS`.
    """
    if not len(est):
        return [], ""
    present = set(zip(est["kind"], est["bus"], est["wrt_bus"], strict=True))
    chosen: list[tuple[str, str, str]] = []
    if plants:
        worst = _highest_bus(meas, sorted({b for k, b, _ in present if k == "p"}))
        for kind in ("p", "q"):
            for plant in plants:
                if kind == "q" and not plant.q_control:
                    continue
                for out in (plant.bus, worst):
                    label = (kind, str(out), plant.bus)
                    if out is not None and label in present and label not in chosen:
                        chosen.append(label)
        note = "the controllable plants' own"
    else:
        for kind in ("p", "q"):
            chosen += sorted(
                label for label in present if label[0] == kind and label[1] == label[2]
            )
        note = "the plants' buses are not in the log (give --site): each injection bus's own"
    return chosen[:MAX_COEFFICIENTS], note


def _coefficient_figure(
    est: pd.DataFrame, labels: Sequence[tuple[str, str, str]], note: str
) -> _Figure:
    import matplotlib.pyplot as plt

    n = len(labels)
    fig, axes = plt.subplots(n, 1, figsize=(10, 1.9 * n + 0.8), sharex=True, squeeze=False)
    key = list(zip(est["kind"], est["bus"], est["wrt_bus"], strict=True))
    keyed = est.assign(_key=key)
    for ax, label in zip(axes[:, 0], labels, strict=True):
        rows = keyed[keyed["_key"] == label]
        t = pd.DatetimeIndex(rows["timestamp"])
        c = rows["coef"].to_numpy(dtype=float)
        hw = rows["half_width"].to_numpy(dtype=float)
        ax.fill_between(t, c - hw, c + hw, color="0.75", step="post", label="interval")
        ax.plot(t, c, color="tab:red", lw=1.0, drawstyle="steps-post", label="estimate")
        kind, bus, wrt = label
        ax.set_title(f"K{kind}[{bus},{wrt}]", fontsize=9, loc="left")
        ax.set_ylabel(f"[{COEFFICIENT_UNIT.get(kind, '')}]")
        ax.ticklabel_format(axis="y", style="sci", scilimits=(-2, 3))
        ax.grid(alpha=0.3)
    axes[0, 0].legend(loc="upper right", ncol=2, fontsize=8)
    axes[-1, 0].set_xlabel("UTC")
    fig.suptitle(f"Sensitivity coefficients with their intervals: {note}", fontsize=10)
    fig.tight_layout()
    return _render(fig, "coefficients.png")


def _mpp(
    cycles: pd.DataFrame, details: Sequence[dict[str, Any]], plants: Sequence[str]
) -> pd.DataFrame:
    """The MPP forecast of each plant at each cycle [kW] (from the cycle detail's
    ``p_mpp_kw``, in the checkpoint's plant order); empty if the log has none."""
    rows: dict[pd.Timestamp, dict[str, float]] = {}
    for t, d in zip(cycles["timestamp"], details, strict=True):
        values = d.get("p_mpp_kw")
        if values is None:
            continue
        arr = np.asarray([np.nan if v is None else v for v in np.ravel(values)], dtype=float)
        if arr.size == len(plants) and np.isfinite(arr).any():
            rows[pd.Timestamp(t)] = dict(zip(plants, arr.tolist(), strict=True))
    return pd.DataFrame.from_dict(rows, orient="index").sort_index()


def _plant_figure(
    sp: pd.DataFrame,
    mpp: pd.DataFrame,
    meas: pd.DataFrame,
    names: Sequence[str],
    buses: dict[str, str],
) -> tuple[_Figure, str]:
    """Each plant's P cap and Q setpoint against its MPP forecast and, where its bus is
    known, the measured P there; returns the figure and its title."""
    import matplotlib.pyplot as plt

    shown = list(names)[:MAX_PLANTS]
    has_mpp = any(p in mpp.columns and mpp[p].notna().any() for p in shown)
    has_meas = any(f"p_kw.{buses[p]}" in meas for p in shown if p in buses)
    if has_mpp:
        title = "Setpoints against the MPP forecast" + (
            " and the measured P at the plant's bus" if has_meas else ""
        )
    elif has_meas:
        title = "No MPP forecast in the log: setpoints against the measured P at the plant's bus"
    else:
        title = "Setpoints (no MPP forecast in the log; plant buses unknown: give --site)"
    if len(names) > len(shown):
        title += f" (first {len(shown)} of {len(names)} plants)"
    n = max(len(shown), 1)
    fig, axes = plt.subplots(n, 1, figsize=(10, 2.3 * n + 0.6), sharex=True, squeeze=False)
    for ax, plant in zip(axes[:, 0], shown, strict=False):
        if plant in mpp.columns:
            m = mpp[plant]
            ax.fill_between(
                m.index, 0, m.to_numpy(dtype=float), step="post", color="0.85", label="MPP forecast"
            )
        bus = buses.get(plant)
        col = f"p_kw.{bus}" if bus else None
        if col and col in meas:
            ax.plot(meas.index, meas[col], color="tab:blue", lw=0.8, label=f"measured P at {bus}")
        rows = sp[sp["plant"] == plant]
        if len(rows):
            p = rows["p_kw"].to_numpy(dtype=float)
            ax.step(
                rows["timestamp"],
                np.where(np.isfinite(p), p, np.nan),
                where="post",
                color="tab:red",
                lw=1.2,
                label="P cap",
            )
            q = rows["q_kvar"].to_numpy(dtype=float)
            if np.any(np.abs(q[np.isfinite(q)]) > 1e-9):
                ax.step(
                    rows["timestamp"],
                    q,
                    where="post",
                    color="tab:green",
                    lw=1.0,
                    label="Q setpoint",
                )
        ax.set_ylabel(f"{plant}" + (f" at {bus}" if bus else "") + "\n[kW, kvar]")
        ax.grid(alpha=0.3)
        ax.legend(loc="upper right", fontsize=8)
    axes[-1, 0].set_xlabel("UTC (P cap ∞ = uncapped, not drawn)")
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    return _render(fig, "pv.png"), title


def _cycle_figure(cycles: pd.DataFrame) -> _Figure:
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(10, 2.6), constrained_layout=True)
    ax.plot(cycles["timestamp"], cycles["duration_ms"], ".", ms=3)
    ax.set_ylabel("cycle [ms]")
    ax.set_xlabel("UTC")
    ax.grid(alpha=0.3)
    return _render(fig, "cycle_time.png")


def _plants_from_site(site: Path) -> list[PlantInfo]:
    from voltsense.live.site import load_site

    return [
        PlantInfo(inv.plant, inv.bus, bool(dict(inv.plant_keys).get("q_control", False)))
        for inv in load_site(site).inverters
    ]


def _plants_from_checkpoint(state: dict[str, Any]) -> list[PlantInfo] | None:
    """The plants as the run wrote them in its ``loop`` checkpoint (``plants``,
    ``plant_buses``, ``plant_q_control``); ``None`` for a log written before those keys."""
    names, buses = state.get("plants"), state.get("plant_buses")
    q = state.get("plant_q_control")
    if not names or not buses or len(names) != len(buses):
        return None
    q = q if q is not None and len(q) == len(names) else [False] * len(names)
    return [PlantInfo(str(n), str(b), bool(c)) for n, b, c in zip(names, buses, q, strict=True)]


def _plants_from_scenario(name: str) -> list[PlantInfo] | None:
    """The controllable plants of the scenario ``name`` as built in (``None`` if it cannot
    be read: a site's name is no scenario)."""
    from voltsense.scenario import load_scenario

    try:
        sc = load_scenario(name)
    except (VoltsenseError, OSError):
        return None
    return [PlantInfo(p.name, p.bus, bool(p.q_control)) for p in sc.pv if p.controllable]


def _plant_order(cp_state: dict[str, Any], sp: pd.DataFrame) -> list[str]:
    names = [str(p) for p in cp_state.get("plants", [])]
    return names or list(dict.fromkeys(str(p) for p in sp["plant"]))


def _report_path(out: Path) -> tuple[Path, Path | None]:
    """``(page, figure directory)``: ``FILE.html`` is one page (no directory); a directory
    or a path without ``.html`` gets ``report.html`` and the PNGs inside."""
    if out.suffix.lower() in (".html", ".htm") and not out.is_dir():
        return out, None
    if out.exists() and not out.is_dir():
        raise ConfigError(f"log report --out {out}: is a file; allowed: FILE.html or a directory")
    return out / "report.html", out


def write_live_report(
    log_path: Path,
    out: Path,
    *,
    v_min_pu: float | None = None,
    v_max_pu: float | None = None,
    events: int = 50,
    site: Path | None = None,
) -> Path:
    """Write the report of the run log ``log_path``; return the page written.

    Parameters
    ----------
    log_path : path
        The SQLite log of ``voltsense run``.
    out : path
        ``FILE.html``: one page, figures embedded. A directory (or a path without
        ``.html``): ``out/report.html`` (figures embedded too) and the PNG figures beside
        it (``voltages.png``, ``coefficients.png``, ``pv.png``, ``cycle_time.png``).
    v_min_pu, v_max_pu : float, optional
        Limits drawn on the voltage figure [pu].
    events : int
        How many of the latest events are listed.
    site : path, optional
        The run's site file: the plants' buses and which are four-quadrant (the log does
        not hold them).
    """
    from voltsense.live.log import RunLog

    log_path = Path(log_path)
    if not log_path.is_file():
        raise ConfigError(f"log report: {log_path}: no such file")
    page, figure_dir = _report_path(Path(out))
    plant_info = _plants_from_site(Path(site)) if site is not None else None
    with RunLog(log_path, readonly=True) as lg:
        meas = lg.measurements()
        est = lg.estimates()
        sp = lg.setpoints()
        cycles = lg.cycles()
        ev = lg.events()
        sessions = lg.sessions()
        cp = lg.checkpoint("loop")
    cp_state = cp.state if cp is not None else {}
    plant_source = f"the site file {site}" if site is not None else None
    if plant_info is None:
        plant_info = _plants_from_checkpoint(cp_state)
        plant_source = "the run's checkpoint" if plant_info else None
    if plant_info is None and cp_state.get("scenario"):
        plant_info = _plants_from_scenario(str(cp_state["scenario"]))
        plant_source = f"scenario {cp_state['scenario']} as built in" if plant_info else None
    names = _plant_order(cp_state, sp)
    if plant_info is not None:
        plant_info = [p for p in plant_info if not names or p.name in names]
    buses = {p.name: p.bus for p in plant_info or []}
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
    figures: list[_Figure] = []
    if len(meas):
        figures.append(_voltage_figure(meas, v_min_pu, v_max_pu))
        parts += ["<h2>Measured voltages</h2>", figures[-1].img()]
    labels, note = report_coefficients(est, plant_info, meas)
    if labels:
        figures.append(_coefficient_figure(est, labels, note))
        parts += [
            "<h2>Coefficients with their intervals</h2>",
            f"<p class='note'>{html.escape(note[:1].upper() + note[1:])} coefficients"
            + (f" (plants from {html.escape(plant_source)})" if plant_source else "")
            + f"; {len(labels)} of {est.groupby(['kind', 'bus', 'wrt_bus']).ngroups} "
            "estimated. No truth in a live run.</p>",
            figures[-1].img(),
        ]
    if len(sp):
        mpp = _mpp(cycles, details, names) if len(cycles) else pd.DataFrame()
        fig, title = _plant_figure(sp, mpp, meas, names or sorted(set(sp["plant"])), buses)
        figures.append(fig)
        parts += [f"<h2>{html.escape(title)}</h2>", fig.img()]
    if len(cycles):
        figures.append(_cycle_figure(cycles))
        parts += ["<h2>Cycle times</h2>", figures[-1].img()]
    if len(ev):
        latest = ev.tail(events)
        cols = [c for c in ("timestamp", "severity", "source", "message") if c in latest.columns]
        parts += [
            f"<h2>Latest events ({len(latest)} of {len(ev)})</h2>",
            latest[cols].to_html(border=0, index=False, escape=True),
        ]
    parts.append("</body></html>")
    try:
        page.parent.mkdir(parents=True, exist_ok=True)
        if figure_dir is not None:
            for f in figures:
                (figure_dir / f.name).write_bytes(f.png)
        page.write_text("\n".join(parts), encoding="utf-8")
    except OSError as exc:
        raise ConfigError(
            f"log report --out {out}: cannot write it ({exc.strerror or exc})"
        ) from None
    return page
