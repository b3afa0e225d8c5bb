"""Writing a simulated day to a directory: metrics.json, timeseries.parquet, figures, report."""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import pandas as pd

from voltsense.report import all_figures, comparison_figure, write_report
from voltsense.simulation.result import SimulationResult

COMPARISON_COLUMNS = [
    "controller",
    "max_pu",
    "seconds_above_max",
    "seconds_below_min",
    "violation_pu_s",
    "curtailed_kwh",
    "curtailed_share",
    "cycle_ms_p99",
    "fallbacks",
]


def _json_safe(obj: Any) -> Any:
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if isinstance(obj, dict):
        return {k: _json_safe(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_json_safe(v) for v in obj]
    return obj


def comparison_table(results: Mapping[str, SimulationResult]) -> pd.DataFrame:
    """One row per controller with the columns of ``comparison.csv``."""
    rows = []
    for name, r in results.items():
        m = r.metrics
        rows.append(
            {
                "controller": name,
                **{
                    k: m["voltage"][k]
                    for k in ("max_pu", "seconds_above_max", "seconds_below_min", "violation_pu_s")
                },
                "curtailed_kwh": m["curtailment"]["curtailed_kwh"],
                "curtailed_share": m["curtailment"]["curtailed_share"],
                "cycle_ms_p99": m["timing"]["cycle_ms_p99"],
                "fallbacks": m["timing"]["fallbacks"],
            }
        )
    return pd.DataFrame(rows, columns=COMPARISON_COLUMNS)


def write_run(
    out: Path,
    result: SimulationResult,
    *,
    comparison: pd.DataFrame | None = None,
    comparison_png: Path | None = None,
) -> list[Path]:
    """Write one run's outputs into ``out``; return the files written."""
    out.mkdir(parents=True, exist_ok=True)
    written = []
    metrics_path = out / "metrics.json"
    metrics_path.write_text(json.dumps(_json_safe(result.metrics), indent=2) + "\n")
    written.append(metrics_path)
    details_path = out / "details.json"
    details_path.write_text(json.dumps(_json_safe(result.details), indent=2) + "\n")
    written.append(details_path)
    ts_path = out / "timeseries.parquet"
    result.timeseries().to_parquet(ts_path)
    written.append(ts_path)
    meas_path = out / "measurements.parquet"
    result.measurements().to_parquet(meas_path, index=False)
    written.append(meas_path)
    cycles_path = out / "cycles.parquet"
    result.cycles.to_parquet(cycles_path)
    written.append(cycles_path)
    coef_path = out / "coefficients.parquet"
    result.coefficients.to_parquet(coef_path)
    written.append(coef_path)
    figures = all_figures(result, out)
    written += figures
    written.append(
        write_report(
            out / "report.html",
            result,
            figures,
            comparison=comparison,
            comparison_figure=comparison_png,
        )
    )
    return written


def write_all(
    out: Path, results: Mapping[str, SimulationResult], *, main: str = "robust"
) -> list[Path]:
    """``--controller all``: each run in ``out/<controller>/``, the comparison and the main
    controller's report at the top of ``out``."""
    out.mkdir(parents=True, exist_ok=True)
    table = comparison_table(results)
    csv = out / "comparison.csv"
    table.to_csv(csv, index=False)
    png = comparison_figure(table, out / "comparison.png")
    written = [csv, png]
    for name, result in results.items():
        written += write_run(out / name, result)
    head = results.get(main) or next(iter(results.values()))
    written += write_run(out, head, comparison=table, comparison_png=png)
    return written
