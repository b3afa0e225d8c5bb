"""``report.html``: one self-contained page (figures embedded) a person can open offline."""

from __future__ import annotations

import base64
import html
import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import pandas as pd

from voltsense import __version__
from voltsense.simulation.result import PAPER_COEFFICIENTS, SimulationResult, coefficient_name

# The paper's Table II (RLS-SF on the real microgrid), for side-by-side reading.
PAPER_TABLE_II = {
    "Kp[B09,B03]": (0.88, 1.0, 11.75, 11.75),
    "Kp[B09,B09]": (0.37, 1.0, 3.60, 3.60),
    "Kp[B11,B03]": (0.95, 1.0, 11.03, 11.03),
    "Kp[B11,B11]": (0.13, 0.9, 0.78, 1.44),
}

STYLE = """
body { font-family: system-ui, sans-serif; max-width: 1100px; margin: 2em auto; padding: 0 1em;
       color: #222; }
h1 { font-size: 1.6em; } h2 { margin-top: 1.6em; border-bottom: 1px solid #ddd; }
.scroll { overflow-x: auto; max-width: 100%; }
table { border-collapse: collapse; margin: 0.6em 0; font-size: 0.82em; display: block;
        overflow-x: auto; max-width: 100%; }
th { white-space: normal; max-width: 9em; vertical-align: bottom; }
th, td { border: 1px solid #ccc; padding: 3px 6px; text-align: right; }
th:first-child, td:first-child { text-align: left; }
img { max-width: 100%; border: 1px solid #eee; margin: 0.4em 0; }
pre { background: #f6f6f6; padding: 0.8em; overflow-x: auto; font-size: 0.8em; max-height: 28em; }
.note { color: #555; font-size: 0.9em; }
"""


def _img(path: Path) -> str:
    data = base64.b64encode(path.read_bytes()).decode("ascii")
    return f'<img alt="{html.escape(path.stem)}" src="data:image/png;base64,{data}">'


#: Human headers for the metric keys the tables show (units in brackets).
HEADERS = {
    "controller": "controller",
    "max_pu": "max |v| [pu]",
    "min_pu": "min |v| [pu]",
    "seconds_above_max": "time above v_max [s]",
    "seconds_below_min": "time below v_min [s]",
    "violation_pu_s": "violation [pu·s]",
    "available_kwh": "available PV [kWh]",
    "delivered_kwh": "delivered PV [kWh]",
    "curtailed_kwh": "curtailed PV [kWh]",
    "curtailed_share": "curtailed share",
    "cycles": "cycles",
    "cycle_ms_mean": "cycle mean [ms]",
    "cycle_ms_p50": "cycle p50 [ms]",
    "cycle_ms_p99": "cycle p99 [ms]",
    "cycle_ms_max": "cycle max [ms]",
    "fallbacks": "fallbacks",
    "wall_s": "wall time [s]",
    "triggered_cycles": "triggered cycles",
    "from_bus": "from",
    "to_bus": "to",
    "max_i_a": "ampacity [A]",
    "max_loading_percent": "highest loading [%]",
    "mean_loading_percent": "mean loading [%]",
    "seconds_over_100": "time above 100 % [s]",
    "time_of_max": "at",
}


def human_headers(frame: pd.DataFrame) -> pd.DataFrame:
    """``frame`` with the metric keys as readable headers (unknown ones made readable)."""
    return frame.rename(columns=lambda c: HEADERS.get(str(c), str(c).replace("_", " ")))


def _table(frame: pd.DataFrame, *, floatfmt: str = "{:.5g}") -> str:
    body = human_headers(frame).to_html(border=0, float_format=floatfmt.format, na_rep="–")
    return f"<div class='scroll'>{body}</div>"


def estimation_table(result: SimulationResult) -> pd.DataFrame:
    """The paper's Table II form for the report's coefficients.

    On DESL the paper's four, beside the paper's values; on any network the controllable
    plants' own coefficients (:func:`~voltsense.report.figures.report_coefficients`).
    """
    from voltsense.report.figures import report_coefficients

    rows = []
    est = result.metrics.get("estimation", {})
    paper_names = {coefficient_name("p", b, w) for b, w in PAPER_COEFFICIENTS}
    names = report_coefficients(result) or [n for n in paper_names if n in est]
    with_paper = any(n in paper_names for n in names)
    for name in names:
        if name not in est:
            continue
        m = est[name]
        row = {
            "coefficient": name,
            "RMSE": m["rmse"],
            "PICP": m["picp"],
            "CWC": m["cwc"],
            "PINAW": m["pinaw"],
        }
        if with_paper:
            paper = PAPER_TABLE_II.get(name, (float("nan"),) * 4)
            row.update(
                {
                    "paper RMSE": paper[0],
                    "paper PICP": paper[1],
                    "paper CWC": paper[2],
                    "paper PINAW": paper[3],
                }
            )
        rows.append(row)
    return pd.DataFrame(rows).set_index("coefficient") if rows else pd.DataFrame()


def control_table(result: SimulationResult) -> pd.DataFrame:
    """Voltages with and without control, curtailment and timing as one table."""
    m = result.metrics
    rows = {
        f"with control ({result.controller})": m["voltage"],
        "without control": m["voltage_no_control"],
    }
    return pd.DataFrame(rows).T


def write_report(
    path: Path,
    result: SimulationResult,
    figures: Sequence[Path],
    *,
    comparison: pd.DataFrame | None = None,
    comparison_figure: Path | None = None,
) -> Path:
    """Write ``report.html`` for one run (and the controller comparison, if given)."""
    m = result.metrics
    parts: list[str] = [
        "<!doctype html><html><head><meta charset='utf-8'>",
        f"<title>voltsense report: {html.escape(result.scenario_name)}</title>",
        f"<style>{STYLE}</style></head><body>",
        f"<h1>voltsense: {html.escape(result.scenario_name)}, controller "
        f"<code>{html.escape(result.controller)}</code></h1>",
        f"<p class='note'>voltsense {html.escape(__version__)}; a simulated day on the grid twin. "
        "Voltages are the twin's true voltages at all buses; estimates are judged against the "
        "twin's model-based coefficients at each cycle.</p>",
        "<h2>Control summary</h2>",
        _table(control_table(result)),
        _table(pd.DataFrame([m["curtailment"]], index=["PV energy"])),
        _table(pd.DataFrame([m["timing"]], index=["cycles"])),
        _between_cycles(result),
        _identification(result),
    ]
    if comparison is not None:
        parts += [
            "<h2>Controllers compared (same scenario, same sensors)</h2>",
            _table(comparison.set_index("controller")),
        ]
        if comparison_figure is not None and comparison_figure.exists():
            parts.append(_img(comparison_figure))
    table = estimation_table(result)
    if len(table):
        parts += [
            "<h2>Estimation (paper Table II form)</h2>",
            "<p class='note'>RMSE = ‖X_true − X̂‖/‖X_true‖ over the cycles; PICP: share of "
            "cycles whose interval holds the true value; PINAW: mean interval width over the "
            "largest |X_true|; CWC = PINAW·(1 + η e^{−ν(PICP − α)}), η = 1 if PICP &lt; α "
            "(α = 0.99, ν = 50; Khosravi et al. 2013). Paper columns, where shown: the real "
            "microgrid. Coefficients are in pu/kW (Kp) and pu/kvar (Kq) in the figures and "
            "in coefficients.parquet.</p>",
            _table(table),
        ]
    parts += _line_loading(result)
    parts.append("<h2>Figures</h2>")
    parts += [_img(p) for p in figures if p.exists()]
    parts += [
        "<h2>Scenario</h2>",
        f"<pre>{html.escape(result.scenario_toml)}</pre>",
        "<h2>metrics.json</h2>",
        f"<pre>{html.escape(json.dumps(_rounded(m), indent=2))}</pre>",
        "</body></html>",
    ]
    path.write_text("\n".join(parts), encoding="utf-8")
    return path


#: Lines shown in the report's line-loading table (all of them are in ``lines.csv``).
LINES_SHOWN = 10


def _line_loading(result: SimulationResult) -> list[str]:
    """The most loaded lines of the twin against their ampacity (``lines.csv`` has all)."""
    frame = result.line_loading
    if not len(frame):
        return []
    over = frame[frame["seconds_over_100"] > 0]
    shown = frame.head(LINES_SHOWN).copy()
    shown["time_of_max"] = ["" if pd.isna(t) else f"{t:%H:%M:%S} UTC" for t in shown["time_of_max"]]
    headline = (
        f"{len(over)} of {len(frame)} lines above their ampacity for at least one second "
        f"(the longest: {html.escape(str(over.sort_values('seconds_over_100').iloc[-1]['line']))}"
        f", {int(over['seconds_over_100'].max())} s)"
        if len(over)
        else f"no line of {len(frame)} above its ampacity"
    )
    return [
        "<h2>Line loading (the twin)</h2>",
        f"<p class='note'>Current at the more loaded end of each line over its ampacity "
        f"(pandapower's <code>loading_percent</code>, derating factor 1): {headline}. The "
        f"{min(LINES_SHOWN, len(frame))} most loaded lines; all are in "
        "<code>lines.csv</code>.</p>",
        _table(shown.set_index("line")),
    ]


def _between_cycles(result: SimulationResult) -> str:
    """One sentence on the extra cycles and the local safety net (docs/control.md)."""
    d = result.details
    if "triggered_cycles" not in d:
        return ""
    reasons = d.get("triggered_cycles") or {}
    supp = d.get("triggers_suppressed") or {}
    said = ", ".join(f"{html.escape(str(k))}: {v}" for k, v in reasons.items()) or "none"
    return (
        "<p class='note'>Between the cycles: "
        f"{int(result.metrics['timing'].get('triggered_cycles', 0))} triggered cycles "
        f"({said}); suppressed by the minimum interval {int(supp.get('min_interval', 0))}, "
        f"by the cap per period {int(supp.get('cap_per_period', 0))}. "
        f"The local safety net lowered a plant's output in "
        f"{int(d.get('safety_net_seconds', 0))} s.</p>"
    )


def _identification(result: SimulationResult) -> str:
    """One sentence on what the loop did for the estimator: probes and dropped pairs."""
    d = result.details
    if "probes" not in d:
        return ""
    return (
        f"<p class='note'>Identification: {int(d['probes'])} probes (a plant's P setpoint "
        "lowered for one period so that the estimator can tell the plants apart; "
        'docs/control.md, "Probing"); '
        + (
            f"{int(d['q_probes'])} reactive probes (a four-quadrant plant's Q moved towards "
            'absorption for one period; docs/control.md, "Reactive probes"); '
            if d.get("q_probes")
            else ""
        )
        + f"{int(d.get('slack_step_pairs_dropped', 0))} regression pairs left out for an "
        "upstream voltage step (docs/estimation.md)." + _seed_probes(d.get("seed_probes")) + "</p>"
    )


def _seed_probes(counts: Any) -> str:
    """The seed day's probes, in a sentence (none if the run has no such counts)."""
    if not isinstance(counts, dict) or not counts:
        return ""
    return (
        f" The seed day (previous day, LS seed) had {int(counts.get('p', 0))} plant-periods "
        f"with a P probe and {int(counts.get('q', 0))} with a reactive one "
        '(docs/simulation.md, "Two estimator details").'
    )


def _rounded(obj: Any) -> Any:
    if isinstance(obj, float):
        return float(f"{obj:.6g}")
    if isinstance(obj, dict):
        return {k: _rounded(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_rounded(v) for v in obj]
    return obj
