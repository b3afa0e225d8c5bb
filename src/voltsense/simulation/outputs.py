"""Writing a simulated day to a directory: metrics.json, timeseries.parquet, figures, report.

How much is written is one of :data:`OUTPUTS`:

* ``"full"``: everything (``metrics.json``, ``details.json``, ``timeseries.parquet`` at 1 s,
  ``measurements.parquet``, ``cycles.parquet``, ``coefficients.parquet``, the figures and
  ``report.html``);  what the sensors reported is only in ``measurements.parquet``, and under
  :func:`write_all` the controller-independent 1-s columns (slack and no-control voltages,
  uncontrollable injections, MPP) only in the top folder's ``day.parquet``;
  ``lines.csv`` is the twin's line loading, one row per line;
* ``"light"``: everything except the two 1-s files (``timeseries.parquet``,
  ``measurements.parquet``): what a sweep keeps of each run;
* ``"metrics"``: ``metrics.json`` and ``details.json`` only.

Floating-point columns of the Parquet files are stored as float32 (relative precision
6e-8: 6e-8 pu on a voltage, 1e-6 kW on 20 kW, well below the 1e-4 pu that a violation is
judged at and below every sensor's noise), with byte-stream-split encoding and zstd
compression; timestamps are delta-encoded. Metrics are computed in float64 before anything
is written.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq

from voltsense.errors import ConfigError
from voltsense.report import all_figures, comparison_figure, write_report
from voltsense.simulation.result import OUTPUTS, Outputs, SimulationResult

__all__ = [
    "COMPARISON_COLUMNS",
    "OUTPUTS",
    "Outputs",
    "check_outputs",
    "comparison_table",
    "write_all",
    "write_parquet",
    "write_run",
]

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


def check_outputs(outputs: str) -> Outputs:
    """``outputs`` if it is one of :data:`OUTPUTS`, else :class:`ConfigError`."""
    if outputs not in OUTPUTS:
        raise ConfigError(f"outputs: {outputs!r} is not allowed; allowed: {', '.join(OUTPUTS)}")
    return outputs  # type: ignore[return-value]


def write_parquet(frame: pd.DataFrame, path: Path, *, index: bool = True) -> Path:
    """Write ``frame`` compactly: floats as float32 (byte-stream split), zstd, delta times."""
    table = pa.Table.from_pandas(frame, preserve_index=index)
    columns = []
    for field in table.schema:
        col = table.column(field.name)
        if pa.types.is_float64(field.type):
            col = col.cast(pa.float32())
        columns.append(col)
    table = pa.Table.from_arrays(columns, names=table.column_names).replace_schema_metadata(
        table.schema.metadata
    )
    floats = [f.name for f in table.schema if pa.types.is_floating(f.type)]
    times = [f.name for f in table.schema if pa.types.is_timestamp(f.type)]
    pq.write_table(
        table,
        path,
        compression="zstd",
        use_dictionary=[
            f.name for f in table.schema if f.name not in floats and f.name not in times
        ],
        use_byte_stream_split=floats,
        column_encoding={name: "DELTA_BINARY_PACKED" for name in times},
    )
    return path


def _same_day(a: SimulationResult, b: SimulationResult) -> bool:
    """Whether two runs share their controller-independent series (one scenario and seed)."""
    if a is b:
        return True
    da, db = a.day_series(), b.day_series()
    return (
        da.index.equals(db.index)
        and list(da.columns) == list(db.columns)
        and bool(np.array_equal(da.to_numpy(), db.to_numpy(), equal_nan=True))
    )


def _write_json(path: Path, obj: Any) -> Path:
    path.write_text(json.dumps(_json_safe(obj), indent=2) + "\n")
    return path


def write_run(
    out: Path,
    result: SimulationResult,
    *,
    outputs: Outputs = "full",
    comparison: pd.DataFrame | None = None,
    comparison_png: Path | None = None,
    day: bool = True,
) -> list[Path]:
    """Write one run's outputs into ``out``; return the files written.

    Parameters
    ----------
    out : path
        The run's directory (created).
    result : SimulationResult
    outputs : {"full", "light", "metrics"}
        How much to write (see the module docstring).
    comparison, comparison_png : optional
        The controllers' comparison table and figure, for the report.
    day : bool, default True
        Keep the controller-independent columns (:meth:`SimulationResult.day_series`) in
        ``timeseries.parquet``; :func:`write_all` writes them once, to ``day.parquet``.
    """
    mode = check_outputs(outputs)
    out.mkdir(parents=True, exist_ok=True)
    written = [
        _write_json(out / "metrics.json", result.metrics),
        _write_json(out / "details.json", result.details),
    ]
    if mode == "metrics":
        return written
    if mode == "full":
        series = result.timeseries(measured=False, day=day)
        written.append(write_parquet(series, out / "timeseries.parquet"))
        written.append(
            write_parquet(result.measurements(), out / "measurements.parquet", index=False)
        )
    written.append(write_parquet(result.cycles, out / "cycles.parquet"))
    written.append(write_parquet(result.coefficients, out / "coefficients.parquet"))
    if len(result.line_loading):
        lines_csv = out / "lines.csv"
        result.line_loading.to_csv(lines_csv, index=False, float_format="%.6g")
        written.append(lines_csv)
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
    out: Path,
    results: Mapping[str, SimulationResult],
    *,
    main: str = "robust",
    outputs: Outputs = "full",
) -> list[Path]:
    """``--controller all``: each run in ``out/<controller>/``, the comparison and the main
    controller's report, figures and metrics at the top of ``out``.

    The main controller's data files are not repeated at the top: they are in its folder.
    """
    mode = check_outputs(outputs)
    out.mkdir(parents=True, exist_ok=True)
    table = comparison_table(results)
    csv = out / "comparison.csv"
    table.to_csv(csv, index=False)
    written = [csv]
    head = results.get(main) or next(iter(results.values()))
    shared = mode == "full" and all(_same_day(head, r) for r in results.values())
    if shared:
        written.append(write_parquet(head.day_series(), out / "day.parquet"))
    for name, result in results.items():
        written += write_run(out / name, result, outputs=mode, day=not shared)
    if mode == "metrics":
        return written + write_run(out, head, outputs="metrics")
    png = comparison_figure(table, out / "comparison.png")
    written.append(png)
    written += [
        _write_json(out / "metrics.json", head.metrics),
        _write_json(out / "details.json", head.details),
    ]
    figures = all_figures(head, out)
    written += figures
    written.append(
        write_report(out / "report.html", head, figures, comparison=table, comparison_figure=png)
    )
    return written
