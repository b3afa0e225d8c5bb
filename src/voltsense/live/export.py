"""``voltsense log export``: a run log's tables as Parquet files, read-only.

:func:`export_log` reads one consistent snapshot of the log (one SQLite read transaction on
a ``mode=ro`` connection, so a ``run`` still writing it, or killed by ``kill -9``, is not
disturbed and no half-committed batch is seen) and writes into ``out``:

========================= ============================================================
file                      content
========================= ============================================================
``measurements.parquet``  the ``voltsense estimate`` input format, as ``simulate``'s:
                          ``timestamp`` (UTC), ``vm_pu.<bus>`` (in the order the log
                          first saw them: the slack first), ``p_kw.<bus>``,
                          ``q_kvar.<bus>``, ``control_sample`` (the second before each
                          cycle), then the log's other channels (``ghi``, ``temp_air``,
                          ``p_cap_kw.<plant>``); one row per second the log holds
``coefficients.parquet``  long form ``timestamp, name, kind, bus, wrt_bus, coef,
                          half_width`` (``simulate``'s without ``true``)
``setpoints.parquet``     ``timestamp, plant, p_kw, q_kvar, valid_until, source, status``
``cycles.parquet``        ``timestamp, cycle, duration_ms, status`` and the cycle detail
                          flattened: its scalars (``fallback``, ``reason``, ``triggered``,
                          ``solve_ms``...) as columns, its per-plant arrays as
                          ``p_kw.<plant>``, ``p_mpp_kw.<plant>``..., its per-output arrays as
                          ``margin_upper_pu.<bus>``..., with ``margin_upper_max_pu`` and
                          ``slack_max_pu`` as in ``simulate``'s
``events.parquet``        ``timestamp, severity, source, message, data`` (JSON text)
========================= ============================================================

Floats are stored as float32 with byte-stream split and zstd, timestamps delta-encoded, as
``simulate``'s outputs (docs/simulation.md, "Outputs"). Each file is written to a temporary
name and renamed, so an interrupted export leaves no truncated file. Nothing here imports
:mod:`voltsense.simulation`, :mod:`voltsense.grid` or pandapower.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import sqlite3
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq

from voltsense.errors import ConfigError, VoltsenseError
from voltsense.live.log import RunLog

__all__ = ["EXPORT_FILES", "Exported", "export_log", "write_parquet"]

#: The files :func:`export_log` writes, in order.
EXPORT_FILES = (
    "measurements.parquet",
    "coefficients.parquet",
    "setpoints.parquet",
    "cycles.parquet",
    "events.parquet",
)

_KINDS = ("vm_pu", "p_kw", "q_kvar")


@dataclass(frozen=True, slots=True)
class Exported:
    """One file written by :func:`export_log`.

    Attributes
    ----------
    path : pathlib.Path
        The Parquet file.
    rows : int
        Its number of rows.
    """

    path: Path
    rows: int

    def __repr__(self) -> str:
        return f"Exported({self.path.name}: {self.rows} rows)"


def write_parquet(frame: pd.DataFrame, path: Path) -> Path:
    """Write ``frame`` (no index) as ``simulate`` writes its outputs: floats as float32
    (byte-stream split), zstd, delta-encoded timestamps; atomically (temporary file, then
    rename)."""
    table = pa.Table.from_pandas(frame, preserve_index=False)
    columns = [
        table.column(f.name).cast(pa.float32())
        if pa.types.is_float64(f.type)
        else table.column(f.name)
        for f in table.schema
    ]
    table = pa.Table.from_arrays(columns, names=table.column_names).replace_schema_metadata(
        table.schema.metadata
    )
    floats = [f.name for f in table.schema if pa.types.is_floating(f.type)]
    times = [f.name for f in table.schema if pa.types.is_timestamp(f.type)]
    tmp = path.with_name(path.name + ".tmp")
    try:
        pq.write_table(
            table,
            tmp,
            compression="zstd",
            use_dictionary=[f.name for f in table.schema if f.name not in floats + times],
            use_byte_stream_split=floats or False,
            column_encoding={name: "DELTA_BINARY_PACKED" for name in times} or None,
        )
        os.replace(tmp, path)
    except OSError as exc:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise ConfigError(
            f"log export --out {path.parent}: cannot write {path.name} ({exc})"
        ) from None
    return path


@contextlib.contextmanager
def _snapshot(lg: RunLog) -> Iterator[None]:
    """One read transaction: every table read inside sees the same committed state, even
    while a writer commits (WAL keeps the reader's snapshot until it ends)."""
    con = lg._con  # the reader's own read-only connection
    con.execute("BEGIN")
    try:
        yield
    finally:
        with contextlib.suppress(sqlite3.Error):
            con.execute("COMMIT")


def _channel_order(lg: RunLog) -> list[str]:
    return [r[0] for r in lg._con.execute("SELECT name FROM channels ORDER BY channel_id")]


def measurement_frame(
    wide: pd.DataFrame, *, channel_order: Sequence[str], cycle_times: pd.Series
) -> pd.DataFrame:
    """The log's wide measurements in the ``estimate`` input format (see the module
    docstring); ``cycle_times`` marks ``control_sample`` on the second before each."""
    present = set(wide.columns)
    order = [c for c in channel_order if c in present]
    order += sorted(present - set(order))
    by_kind = [[c for c in order if c.partition(".")[0] == kind] for kind in _KINDS]
    rest = [c for c in order if c.partition(".")[0] not in _KINDS]
    frame = wide.reindex(columns=[c for block in by_kind for c in block])
    index = pd.DatetimeIndex(wide.index)
    decided = pd.DatetimeIndex(cycle_times) - pd.Timedelta(seconds=1)
    frame.insert(0, "timestamp", index)
    frame["control_sample"] = index.isin(decided)
    for c in rest:
        frame[c] = wide[c]
    return frame.reset_index(drop=True)


def coefficient_frame(est: pd.DataFrame) -> pd.DataFrame:
    """The log's estimates in ``simulate``'s long form (without ``true``): per time, the
    ``p`` block before the ``q`` block, output by output, injection by injection."""
    cols = ["timestamp", "name", "kind", "bus", "wrt_bus", "coef", "half_width"]
    if not len(est):
        return pd.DataFrame(
            {c: pd.Series(dtype=est[c].dtype if c in est else object) for c in cols}
        )
    out = est.sort_values(["timestamp", "kind", "bus", "wrt_bus"], kind="stable").reset_index(
        drop=True
    )
    labels = zip(out["kind"], out["bus"], out["wrt_bus"], strict=True)
    out.insert(1, "name", [f"K{k}[{b},{w}]" for k, b, w in labels])
    return out[cols]


def _scalar(value: Any) -> bool:
    return value is None or isinstance(value, bool | int | float | str | np.generic)


def _names(n: int, names: Sequence[str]) -> list[str]:
    """The labels of an array of ``n`` values: ``names`` if there are as many, else indices."""
    return list(names) if len(names) == n else [str(k) for k in range(n)]


def cycle_frame(
    cycles: pd.DataFrame, *, plants: Sequence[str], outputs: Sequence[str]
) -> pd.DataFrame:
    """The log's cycles with their detail flattened (see the module docstring)."""
    rows: list[dict[str, Any]] = []
    for ts, cycle, duration, status, detail in zip(
        cycles["timestamp"],
        cycles["cycle"],
        cycles["duration_ms"],
        cycles["status"],
        cycles["detail"],
        strict=True,
    ):
        row: dict[str, Any] = {
            "timestamp": ts,
            "cycle": int(cycle),
            "duration_ms": duration,
            "status": status,
        }
        for key, value in (detail or {}).items():
            if key in row:
                continue
            if _scalar(value):
                row[key] = value
                continue
            if isinstance(value, np.ndarray | list | tuple):
                arr = np.asarray(value, dtype=object).ravel()
                try:
                    num = np.asarray([np.nan if v is None else v for v in arr], dtype=float)
                except (TypeError, ValueError):
                    continue  # not numbers: not a column
                per_output = key in ("margin_upper_pu", "slack_pu")
                labels = _names(arr.size, outputs if per_output else plants)
                for label, v in zip(labels, num.tolist(), strict=True):
                    row[f"{key}.{label}"] = v
                if per_output:
                    finite = num[np.isfinite(num)]
                    stem = key.removesuffix("_pu")
                    row[f"{stem}_max_pu"] = float(finite.max()) if finite.size else math.nan
            # dicts and other nested values have no flat column
        rows.append(row)
    base = ["timestamp", "cycle", "duration_ms", "status"]
    frame = pd.DataFrame(rows) if rows else pd.DataFrame(columns=base)

    def rank(col: str) -> int:  # the table's columns, the detail's scalars, then its arrays
        return 0 if col in base else 2 if "." in col or col.endswith("_max_pu") else 1

    frame = frame[sorted(frame.columns, key=rank)]
    if "timestamp" in frame and len(frame):
        frame["timestamp"] = pd.DatetimeIndex(frame["timestamp"])
    return frame


def event_frame(ev: pd.DataFrame) -> pd.DataFrame:
    """The log's events with ``data`` as strict JSON text (arrays as lists, NaN and
    infinities as ``null``; ``None`` where there was no data)."""
    out = ev.copy()
    out["data"] = [
        None if d is None else json.dumps(_plain(d), allow_nan=False, sort_keys=True)
        for d in ev["data"]
    ]
    return out


def _plain(obj: Any) -> Any:
    """``obj`` with numpy values as Python ones, timestamps as ISO text, non-finite floats
    as ``None``."""
    if isinstance(obj, dict):
        return {str(k): _plain(v) for k, v in obj.items()}
    if isinstance(obj, np.ndarray | list | tuple):
        return [_plain(v) for v in (obj.tolist() if isinstance(obj, np.ndarray) else obj)]
    if isinstance(obj, np.generic):
        obj = obj.item()
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, pd.Timestamp):
        return obj.isoformat()
    if obj is None or isinstance(obj, bool | int | str):
        return obj
    return str(obj)


def _prepare_out(out: Path) -> None:
    if out.exists() and not out.is_dir():
        raise ConfigError(f"log export --out {out}: is a file; allowed: a directory")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ConfigError(
            f"log export --out {out}: cannot create the directory ({exc.strerror or exc})"
        ) from None
    if not os.access(out, os.W_OK | os.X_OK):
        raise ConfigError(f"log export --out {out}: the directory is not writable")


def export_log(log_path: Path, out: Path) -> list[Exported]:
    """Write the Parquet files of :data:`EXPORT_FILES` of the run log ``log_path`` into
    the directory ``out`` (created); return what was written.

    Parameters
    ----------
    log_path : path
        The SQLite run log of ``voltsense run`` (read-only; it may be being written).
    out : path
        The directory to write into.

    Raises
    ------
    ConfigError
        If ``log_path`` does not exist or ``out`` cannot be written.
    VoltsenseError
        If ``log_path`` is not a voltsense run log.
    """
    log_path, out = Path(log_path), Path(out)
    if not log_path.is_file():
        raise ConfigError(f"log export: {log_path}: no such file")
    _prepare_out(out)
    try:
        lg = RunLog(log_path, readonly=True)
    except sqlite3.Error as exc:
        raise VoltsenseError(f"log {log_path}: cannot read it ({exc})") from None
    try:
        with _snapshot(lg):
            order = _channel_order(lg)
            wide = lg.measurements()
            est = lg.estimates()
            sp = lg.setpoints()
            cyc = lg.cycles()
            ev = lg.events()
            cp = lg.checkpoint("loop")
    except sqlite3.Error as exc:
        raise VoltsenseError(f"log {log_path}: cannot read it ({exc})") from None
    finally:
        lg.close()
    state = cp.state if cp is not None else {}
    plants = [str(p) for p in state.get("plants", [])]
    outputs = [str(o).split(".", 1)[-1] for o in state.get("outputs", [])]
    frames = {
        "measurements.parquet": measurement_frame(
            wide, channel_order=order, cycle_times=cyc["timestamp"]
        ),
        "coefficients.parquet": coefficient_frame(est),
        "setpoints.parquet": sp,
        "cycles.parquet": cycle_frame(cyc, plants=plants, outputs=outputs),
        "events.parquet": event_frame(ev),
    }
    return [
        Exported(write_parquet(frame, out / name), len(frame)) for name, frame in frames.items()
    ]
