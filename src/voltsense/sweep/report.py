"""``DIR/report.html`` of a sweep: distributions per controller, estimation quality, the worst
runs with links to their folders. One self-contained page (figures embedded as PNG)."""

from __future__ import annotations

import base64
import html
import io
from collections.abc import Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt
import numpy as np
import pandas as pd

from voltsense import __version__
from voltsense.report.html import STYLE
from voltsense.simulation.result import PAPER_COEFFICIENTS, coefficient_name
from voltsense.sweep.store import read_runs, run_dir

__all__ = ["LABELS", "label", "write_sweep_report"]

DPI = 100
WORST = 12

#: Human-readable names of the columns the report shows (the others are spelled out).
LABELS: dict[str, str] = {
    "run_id": "run",
    "scenario": "scenario",
    "controller": "controller",
    "seed": "seed",
    "status": "status",
    "error_type": "error",
    "error": "message",
    "voltage.seconds_above_max": "time above v_max [s]",
    "voltage.seconds_below_min": "time below v_min [s]",
    "voltage.max_pu": "max voltage [pu]",
    "voltage.min_pu": "min voltage [pu]",
    "voltage.violation_pu_s": "violation [pu·s]",
    "voltage_no_control.seconds_above_max": "without control: time above v_max [s]",
    "voltage_no_control.max_pu": "without control: max voltage [pu]",
    "curtailment.curtailed_share": "curtailed share [%]",
    "curtailment.curtailed_kwh": "curtailed energy [kWh]",
    "curtailment.available_kwh": "available PV energy [kWh]",
    "timing.cycle_ms_p99": "cycle time p99 [ms]",
    "timing.cycle_ms_p50": "cycle time p50 [ms]",
    "timing.fallbacks": "fallbacks",
    "timing.wall_s": "run wall time [s]",
}

#: The four distributions per controller: column, scale factor to the label's unit.
CONTROL_PANELS: tuple[tuple[str, float], ...] = (
    ("voltage.seconds_above_max", 1.0),
    ("voltage.max_pu", 1.0),
    ("curtailment.curtailed_share", 100.0),
    ("timing.cycle_ms_p99", 1.0),
)


def label(column: str) -> str:
    """The human-readable header of a ``runs.parquet`` column."""
    if column in LABELS:
        return LABELS[column]
    if column.startswith("estimation."):
        name, _, metric = column.removeprefix("estimation.").rpartition(".")
        return f"{metric.upper()} {name}"
    return column  # a swept scenario key, as the spec names it


def _png(fig: plt.Figure) -> str:
    buf = io.BytesIO()
    fig.tight_layout()
    fig.savefig(buf, format="png", dpi=DPI)
    plt.close(fig)
    data = base64.b64encode(buf.getvalue()).decode("ascii")
    return f'<img alt="figure" src="data:image/png;base64,{data}">'


def _boxes(ax: plt.Axes, groups: Sequence[tuple[str, np.ndarray]], ylabel: str) -> None:
    data = [v[np.isfinite(v)] for _, v in groups]
    keep = [i for i, d in enumerate(data) if d.size]
    if not keep:
        ax.text(0.5, 0.5, "no data", ha="center", va="center", transform=ax.transAxes)
    else:
        ax.boxplot(
            [data[i] for i in keep],
            tick_labels=[groups[i][0] for i in keep],
            showfliers=True,
        )
        for pos, i in enumerate(keep, start=1):  # every run as a dot: a sweep is small
            x = np.full(data[i].size, pos) + np.linspace(-0.12, 0.12, data[i].size)
            ax.plot(x, data[i], ".", color="tab:blue", alpha=0.45, ms=4)
    ax.set_ylabel(ylabel)
    ax.grid(True, axis="y", alpha=0.3)
    ax.tick_params(axis="x", rotation=20)


def control_figure(ok: pd.DataFrame, controllers: Sequence[str]) -> str:
    """Box plots per controller of time above the limit, max voltage, curtailment, cycle time."""
    fig, axes = plt.subplots(2, 2, figsize=(10, 6.6))
    for ax, (col, scale) in zip(axes.ravel(), CONTROL_PANELS, strict=True):
        if col not in ok:
            ax.set_visible(False)
            continue
        groups = [
            (c, ok.loc[ok["controller"] == c, col].to_numpy(dtype=float) * scale)
            for c in controllers
        ]
        _boxes(ax, groups, label(col))
        if col == "voltage.seconds_above_max":  # the uncontrolled day dwarfs the others
            ax.set_yscale("symlog", linthresh=10.0)
        ax.set_title(label(col), fontsize=10)
    return _png(fig)


def estimated_coefficients(frame: pd.DataFrame) -> list[str]:
    """Names of the coefficients with PICP in ``frame`` (``Kp[B09,B03]``...), in its order."""
    names: list[str] = []
    for col in frame.columns:
        if col.startswith("estimation.") and col.endswith(".picp"):
            names.append(col.removeprefix("estimation.").removesuffix(".picp"))
    return names


def shown_coefficients(names: Sequence[str], *, limit: int = 8) -> list[str]:
    """The paper's four coefficients where present, else the first ``limit``."""
    paper = [coefficient_name("p", b, w) for b, w in PAPER_COEFFICIENTS]
    return [n for n in paper if n in names] or list(names[:limit])


def estimation_table(ok: pd.DataFrame, names: Sequence[str]) -> pd.DataFrame:
    """Per coefficient over the runs: median and lowest PICP, median and highest PINAW."""
    rows = []
    for n in names:
        picp = ok[f"estimation.{n}.picp"].to_numpy(dtype=float)
        pinaw = ok[f"estimation.{n}.pinaw"].to_numpy(dtype=float)
        rows.append(
            {
                "coefficient": n,
                "median PICP": float(np.nanmedian(picp)),
                "lowest PICP": float(np.nanmin(picp)),
                "median PINAW": float(np.nanmedian(pinaw)),
                "highest PINAW": float(np.nanmax(pinaw)),
            }
        )
    return pd.DataFrame(rows)


def estimation_figure(ok: pd.DataFrame, names: Sequence[str]) -> str:
    """PICP and PINAW of each estimated coefficient over the runs."""
    fig, (ax_c, ax_w) = plt.subplots(2, 1, figsize=(10, 6.6))
    for ax, metric, ylabel in ((ax_c, "picp", "PICP [1]"), (ax_w, "pinaw", "PINAW [1]")):
        groups = [(n, ok[f"estimation.{n}.{metric}"].to_numpy(dtype=float)) for n in names]
        _boxes(ax, groups, ylabel)
    ax_c.set_title("Interval coverage (PICP; nominal 0.99) and width (PINAW) over the runs")
    return _png(fig)


def _link(out_dir: Path, run_id: str) -> str:
    folder = run_dir(out_dir, run_id)
    target = f"runs/{run_id}/report.html" if (folder / "report.html").is_file() else None
    target = target or f"runs/{run_id}/"
    return f'<a href="{html.escape(target)}"><code>{html.escape(run_id)}</code></a>'


def _table(frame: pd.DataFrame, out_dir: Path, *, relabel: bool = True) -> str:
    shown = frame.copy()
    if "run_id" in shown:
        shown["run_id"] = [_link(out_dir, r) for r in shown["run_id"]]
    if "curtailment.curtailed_share" in shown:
        shown["curtailment.curtailed_share"] = shown["curtailment.curtailed_share"] * 100
    if relabel:
        shown.columns = [label(c) for c in shown.columns]
    return shown.to_html(
        border=0, index=False, escape=False, float_format="{:.5g}".format, na_rep="–"
    )


def summary_table(frame: pd.DataFrame, controllers: Sequence[str]) -> pd.DataFrame:
    """Per controller: runs, failed runs and the median of the main metrics."""
    rows = []
    for c in controllers:
        sub = frame[frame["controller"] == c]
        ok = sub[sub["status"] == "ok"]
        row: dict[str, object] = {"controller": c, "runs": len(sub), "failed": len(sub) - len(ok)}
        for col, scale in (*CONTROL_PANELS, ("voltage.violation_pu_s", 1.0)):
            if col in ok:
                row[f"median {label(col)}"] = (
                    float(np.nanmedian(ok[col] * scale)) if len(ok) else None
                )
        rows.append(row)
    return pd.DataFrame(rows)


def write_sweep_report(out_dir: str | Path) -> Path:
    """Write ``DIR/report.html`` from ``DIR/runs.parquet``; return its path."""
    out = Path(out_dir)
    frame = read_runs(out)
    controllers = list(dict.fromkeys(frame["controller"].astype(str)))
    ok = frame[frame["status"] == "ok"]
    failed = frame[frame["status"] != "ok"]
    grid_keys = [
        c
        for c in frame.columns
        if c not in ("run_id", "scenario", "controller", "seed", "status", "error_type", "error")
        and not c.startswith(("voltage.", "voltage_no_control.", "curtailment.", "estimation."))
        and not c.startswith("timing.")
    ]
    parts = [
        "<!doctype html><html><head><meta charset='utf-8'>",
        f"<title>voltsense sweep: {html.escape(str(out))}</title>",
        f"<style>{STYLE}</style></head><body>",
        f"<h1>voltsense sweep: {len(frame)} runs</h1>",
        f"<p class='note'>voltsense {html.escape(__version__)}; {len(ok)} ok, {len(failed)} "
        f"failed; scenarios: {html.escape(', '.join(map(str, frame['scenario'].unique())))}; "
        f"controllers: {html.escape(', '.join(controllers))}; seeds: "
        f"{frame['seed'].nunique()}; swept keys: "
        f"{html.escape(', '.join(grid_keys) or 'none')}. Each run id links to its folder.</p>",
        "<h2>Controllers</h2>",
        _table(summary_table(frame, controllers), out, relabel=False),
    ]
    if len(ok):
        parts += [
            "<h2>Distributions per controller</h2>",
            "<p class='note'>Each dot is one run (scenario, grid row, seed); boxes: quartiles "
            "and 1.5 IQR whiskers. Voltages are the twin's true voltages at all buses.</p>",
            control_figure(ok, controllers),
        ]
        names = estimated_coefficients(ok)
        if names:
            shown = shown_coefficients(names)
            parts += [
                "<h2>Estimated coefficients</h2>",
                f"<p class='note'>Figure: {html.escape(', '.join(shown))} over all runs; "
                f"table: all {len(names)} estimated coefficients.</p>",
                estimation_figure(ok, shown),
                _table(estimation_table(ok, names), out, relabel=False),
            ]
        controlled = ok[ok["controller"] != "none"]
        if "voltage.violation_pu_s" in controlled and len(controlled):
            worst = controlled.sort_values(
                ["voltage.violation_pu_s", "voltage.seconds_above_max"], ascending=False
            ).head(WORST)
            cols = [
                "run_id",
                "scenario",
                "controller",
                "seed",
                *grid_keys,
                "voltage.seconds_above_max",
                "voltage.max_pu",
                "voltage.violation_pu_s",
                "curtailment.curtailed_share",
            ]
            parts += [
                f"<h2>The {len(worst)} worst controlled runs (largest violation)</h2>",
                _table(worst[[c for c in cols if c in worst]], out),
            ]
    if len(failed):
        cols = ["run_id", "scenario", "controller", "seed", *grid_keys, "error_type", "error"]
        parts += [f"<h2>Failed runs ({len(failed)})</h2>", _table(failed[cols], out)]
    parts.append("</body></html>")
    path = out / "report.html"
    path.write_text("\n".join(parts), encoding="utf-8")
    return path
