"""A sweep's directory: one folder per finished run, written atomically, and ``runs.parquet``.

Layout of ``DIR``::

    spec.toml            the spec of the latest sweep into DIR
    runs.parquet         one row per run of that spec
    runs/<run_id>/       run.json (the row, status, error) and the run's outputs
    runs/.tmp-*/         a run being written (renamed into place when complete)

A run's folder appears complete or not at all (written under a temporary name, then
``os.replace``), so the presence of ``runs/<run_id>/run.json`` means the run is finished, and
a rerun of the same sweep skips it. A failed run is finished too: it has ``run.json`` with its
error and nothing else; ``--retry-failed`` runs it again.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import uuid
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import pandas as pd

from voltsense.sweep.spec import RunRow, SweepSpec

__all__ = [
    "RUNS_FILE",
    "finished_runs",
    "flatten_metrics",
    "read_record",
    "read_runs",
    "run_dir",
    "runs_frame",
    "write_run_dir",
    "write_runs_file",
]

RUNS_FILE = "runs.parquet"
RECORD_FILE = "run.json"
_TMP_PREFIX = ".tmp-"

#: Columns of ``runs.parquet`` before the swept keys and the metrics.
ID_COLUMNS: tuple[str, ...] = ("run_id", "scenario", "controller", "seed")
STATUS_COLUMNS: tuple[str, ...] = ("status", "error_type", "error")


def run_dir(out_dir: Path, run_id: str) -> Path:
    return out_dir / "runs" / run_id


def read_record(out_dir: Path, run_id: str) -> dict[str, Any] | None:
    """The ``run.json`` of a finished run, or None if the run is not finished."""
    path = run_dir(out_dir, run_id) / RECORD_FILE
    try:
        return dict(json.loads(path.read_text(encoding="utf-8")))
    except FileNotFoundError:
        return None


def finished_runs(out_dir: Path, runs: Iterable[RunRow]) -> dict[str, dict[str, Any]]:
    """The records of those of ``runs`` that are finished in ``out_dir``, by run id."""
    out: dict[str, dict[str, Any]] = {}
    for r in runs:
        rec = read_record(out_dir, r.run_id)
        if rec is not None:
            out[r.run_id] = rec
    return out


def _json_safe(obj: Any) -> Any:
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if isinstance(obj, Mapping):
        return {str(k): _json_safe(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_json_safe(v) for v in obj]
    if hasattr(obj, "isoformat"):
        return obj.isoformat()
    return obj


def record_of(row: RunRow) -> dict[str, Any]:
    """The description of a run, the start of its ``run.json``."""
    return {
        "run_id": row.run_id,
        "scenario": row.scenario,
        "controller": row.controller,
        "seed": row.seed,
        "grid": {k: v for k, v in row.grid},
        "overrides": list(row.overrides),
    }


def write_run_dir(
    out_dir: Path,
    row: RunRow,
    record: Mapping[str, Any],
    write_outputs: Any = None,
) -> Path:
    """Write a run's folder atomically: outputs and ``run.json`` into a temporary folder, then
    rename it into place. ``write_outputs(folder)``, if given, writes the outputs.

    If the run's folder exists already (the same run finished by another worker, for example
    a task retried after its worker was lost), the new one is dropped: both are the same pure
    function of the row.
    """
    final = run_dir(out_dir, row.run_id)
    tmp = out_dir / "runs" / f"{_TMP_PREFIX}{row.run_id}-{uuid.uuid4().hex[:8]}"
    tmp.mkdir(parents=True)
    try:
        if write_outputs is not None:
            write_outputs(tmp)
        (tmp / RECORD_FILE).write_text(
            json.dumps(_json_safe(record), indent=2) + "\n", encoding="utf-8"
        )
        try:
            os.replace(tmp, final)
        except OSError:
            if not (final / RECORD_FILE).is_file():
                raise
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    return final


def clean_partial(out_dir: Path) -> int:
    """Remove the temporary folders of runs whose writer died; return how many."""
    n = 0
    runs = out_dir / "runs"
    if runs.is_dir():
        for p in runs.iterdir():
            if p.name.startswith(_TMP_PREFIX) and p.is_dir():
                shutil.rmtree(p, ignore_errors=True)
                n += 1
    return n


def flatten_metrics(metrics: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    """``{"voltage": {"max_pu": x}}`` as ``{"voltage.max_pu": x}`` (``controller`` left out)."""
    out: dict[str, Any] = {}
    for k, v in metrics.items():
        if not prefix and k == "controller":
            continue
        key = f"{prefix}{k}"
        if isinstance(v, Mapping):
            out.update(flatten_metrics(v, key + "."))
        else:
            out[key] = v
    return out


def _metric_order(name: str) -> tuple[int, str]:
    groups = ("voltage.", "voltage_no_control.", "curtailment.", "estimation.", "timing.")
    for i, g in enumerate(groups):
        if name.startswith(g):
            return i, "" if g == "estimation." else name
    return len(groups), name


def runs_frame(
    spec: SweepSpec,
    records: Mapping[str, Mapping[str, Any]],
    out_dir: Path,
) -> pd.DataFrame:
    """One row per run of ``spec`` that has a record, in the spec's order.

    Columns: ``run_id, scenario, controller, seed``, every swept key, ``status`` (``ok`` or
    ``failed``), ``error_type``, ``error``, then the flattened ``metrics.json`` of the run.
    """
    rows: list[dict[str, Any]] = []
    metric_names: dict[str, None] = {}
    for run in spec.runs():
        rec = records.get(run.run_id)
        if rec is None:
            continue
        row: dict[str, Any] = {
            "run_id": run.run_id,
            "scenario": run.scenario,
            "controller": run.controller,
            "seed": run.seed,
        }
        for k, v in run.grid:
            row[k] = v
        row["status"] = rec.get("status", "failed")
        row["error_type"] = rec.get("error_type")
        row["error"] = rec.get("error")
        metrics_path = run_dir(out_dir, run.run_id) / "metrics.json"
        if row["status"] == "ok" and metrics_path.is_file():
            flat = flatten_metrics(json.loads(metrics_path.read_text(encoding="utf-8")))
            for name in flat:
                metric_names.setdefault(name)
            row.update(flat)
        rows.append(row)
    columns = [*ID_COLUMNS, *spec.grid_keys, *STATUS_COLUMNS]
    columns += sorted(metric_names, key=_metric_order)
    frame = pd.DataFrame(rows, columns=columns)
    for key in spec.grid_keys:
        # a column of mixed kinds (1.0 and "auto", lists) is written as TOML text
        values = [v for v in frame[key] if v is not None]
        if len({type(v) for v in values}) > 1 or any(isinstance(v, list) for v in values):
            frame[key] = [_toml_text(v) for v in frame[key]]
    for col in ("status", "error_type", "error", "scenario", "controller", "run_id"):
        frame[col] = frame[col].astype("string")
    for name in metric_names:
        if frame[name].dtype == object:
            frame[name] = pd.to_numeric(frame[name], errors="coerce")
    return frame


def _toml_text(v: Any) -> str | None:
    from voltsense.sweep.spec import toml_literal

    return None if v is None else toml_literal(v)


def write_runs_file(out_dir: Path, frame: pd.DataFrame) -> Path:
    """Write ``runs.parquet`` atomically."""
    path = out_dir / RUNS_FILE
    tmp = out_dir / f"{_TMP_PREFIX}{RUNS_FILE}-{uuid.uuid4().hex[:8]}"
    frame.to_parquet(tmp, index=False)
    os.replace(tmp, path)
    return path


def read_runs(out_dir: str | Path) -> pd.DataFrame:
    """``DIR/runs.parquet`` of a sweep as a DataFrame (one row per run).

    Raises
    ------
    InputDataError
        If ``DIR`` holds no ``runs.parquet``.
    """
    from voltsense.errors import InputDataError

    path = Path(out_dir) / RUNS_FILE
    if not path.is_file():
        raise InputDataError(f"{path}: no such file; is {out_dir} the --out of a sweep?")
    return pd.read_parquet(path)
