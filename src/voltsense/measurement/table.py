"""Read a user's measurement table (CSV or Parquet) into clean, time-indexed arrays.

The table has a ``timestamp`` column (ISO 8601; time-zone aware, or taken as UTC when
naive) and measurement columns ``vm_pu.<bus>``, ``p_kw.<bus>`` (generator sign) and
``q_kvar.<bus>``; ``p_mw.<bus>`` and ``q_mvar.<bus>`` (pandapower's units) are read too,
converted to kW and kvar with a note; other columns are ignored (and listed). Bad data never
stops the reading, it is counted and skipped:

* rows whose timestamp cannot be parsed are dropped;
* rows repeating an earlier timestamp (``duplicate``) are dropped, the first kept;
* rows whose timestamp is earlier than one already seen (``out of order``) are
  dropped: the file is taken as a log in arrival order, not re-sorted;
* cells that are not numbers (``unparsable``), empty/NaN cells, infinite values and
  voltages outside ``vm_range_pu`` become NaN (the estimator then skips the
  differences that touch them);
* gaps (a step longer than 1.5 × the median step) are counted with the missing time.

Only a missing file, a missing ``timestamp`` column, no ``vm_pu`` column, a column
given twice or a table with fewer than two usable rows is an error.
"""

from __future__ import annotations

import csv
import gzip
import logging
import re
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from numpy.typing import NDArray

from voltsense._options import reject_unknown
from voltsense.errors import InputDataError

__all__ = ["KINDS", "MeasurementTable", "TableReport", "read_measurement_table"]

logger = logging.getLogger(__name__)

#: Measurement column prefixes, ``<kind>.<bus>``.
KINDS = ("vm_pu", "p_kw", "q_kvar")
#: Columns in pandapower's units, read as ``KINDS`` times a factor (``p_mw.B03`` -> kW).
SCALED_KINDS = {"p_mw": ("p_kw", 1000.0), "q_mvar": ("q_kvar", 1000.0)}
_TZ_SUFFIX = re.compile(r"(?:Z|[+-]\d{2}:?\d{2})$", re.IGNORECASE)


@dataclass(frozen=True)
class TableReport:
    """What reading the table found and skipped (counts of rows or cells).

    Attributes
    ----------
    source : str
        File name.
    rows_read : int
        Data rows in the file.
    unparsable_timestamps, duplicate_timestamps, out_of_order : int
        Rows dropped for each reason.
    naive_timestamps : int
        Kept rows whose timestamp had no time zone (taken as UTC).
    unparsable_cells, nan_cells, out_of_range_cells : int
        Measurement cells of kept rows set to (or found) NaN for each reason.
    rows_with_missing : int
        Kept rows with at least one NaN measurement.
    gaps : int
        Steps longer than 1.5 × the sampling period.
    gap_seconds : float
        Time missing in those gaps [s].
    sampling_period_s : float
        Median time step [s].
    rows_usable : int
        Rows kept.
    ignored_columns : tuple of str
        Columns that are neither ``timestamp`` nor a measurement.
    """

    source: str
    rows_read: int
    unparsable_timestamps: int
    duplicate_timestamps: int
    out_of_order: int
    naive_timestamps: int
    unparsable_cells: int
    nan_cells: int
    out_of_range_cells: int
    rows_with_missing: int
    gaps: int
    gap_seconds: float
    sampling_period_s: float
    rows_usable: int
    ignored_columns: tuple[str, ...] = field(default=())

    def as_dict(self) -> dict[str, Any]:
        """Plain JSON-able dictionary."""
        d = asdict(self)
        d["ignored_columns"] = list(self.ignored_columns)
        return d

    def lines(self) -> list[str]:
        """Human-readable summary lines (only the non-zero problems)."""
        out = [
            f"{self.source}: {self.rows_read} rows read, {self.rows_usable} kept, "
            f"sampling period {self.sampling_period_s:g} s"
        ]
        for label, value in (
            ("rows with an unparsable timestamp (dropped)", self.unparsable_timestamps),
            ("rows with a duplicate timestamp (dropped)", self.duplicate_timestamps),
            ("rows out of order (dropped)", self.out_of_order),
            ("timestamps without time zone (taken as UTC)", self.naive_timestamps),
            ("unparsable cells (skipped)", self.unparsable_cells),
            ("empty/NaN cells (skipped)", self.nan_cells),
            ("infinite or out-of-range cells (skipped)", self.out_of_range_cells),
            ("rows with a missing value", self.rows_with_missing),
        ):
            if value:
                out.append(f"  {label}: {value}")
        if self.gaps:
            out.append(f"  gaps: {self.gaps} ({self.gap_seconds:g} s missing)")
        if self.ignored_columns:
            out.append(f"  ignored columns: {', '.join(self.ignored_columns)}")
        return out


@dataclass(frozen=True, eq=False)
class MeasurementTable:
    """A cleaned measurement table.

    Attributes
    ----------
    timestamp : pandas.DatetimeIndex
        Strictly increasing, tz-aware UTC.
    vm_pu : pandas.DataFrame
        Voltage magnitudes [pu]; index ``timestamp``, one column per bus (file order).
    p_kw : pandas.DataFrame
        Active-power injections, generator sign [kW].
    q_kvar : pandas.DataFrame
        Reactive-power injections, generator sign [kvar].
    report : TableReport
        Counts of what was skipped.
    """

    timestamp: pd.DatetimeIndex
    vm_pu: pd.DataFrame
    p_kw: pd.DataFrame
    q_kvar: pd.DataFrame
    report: TableReport
    control_sample: NDArray[np.bool_] | None = None

    @property
    def injection_buses(self) -> list[str]:
        """Buses with a ``p_kw`` or ``q_kvar`` column, in file order."""
        seen: list[str] = []
        for b in [*self.p_kw.columns, *self.q_kvar.columns]:
            if b not in seen:
                seen.append(b)
        return seen


def _header(path: Path, fmt: str) -> list[str]:
    if fmt == "parquet":
        import pyarrow.parquet as pq

        return [str(c) for c in pq.read_schema(path).names]
    opener: Any = gzip.open if path.suffix == ".gz" else open
    with opener(path, "rt", newline="", encoding="utf-8-sig") as fh:
        row = next(csv.reader(fh), [])
    return [c.strip() for c in row]


def _parse_timestamps(raw: pd.Series) -> tuple[pd.DatetimeIndex, np.ndarray]:
    """Timestamps as UTC (NaT where unparsable) and a mask of those without a time zone."""
    if isinstance(raw.dtype, pd.DatetimeTZDtype):
        return pd.DatetimeIndex(raw.dt.tz_convert("UTC")), np.zeros(len(raw), dtype=bool)
    if np.issubdtype(raw.dtype, np.datetime64):
        return pd.DatetimeIndex(raw).tz_localize("UTC"), raw.notna().to_numpy()
    if pd.api.types.is_numeric_dtype(raw.dtype):
        raise InputDataError(
            "column 'timestamp' holds numbers; it must hold ISO 8601 date-times "
            "(e.g. 2022-07-18T12:00:00Z)"
        )
    text = raw.astype("string").str.strip()
    parsed = pd.to_datetime(text, utc=True, errors="coerce", format="ISO8601")
    if len(text) and parsed.isna().all() and pd.to_numeric(text, errors="coerce").notna().all():
        raise InputDataError(
            "column 'timestamp' holds numbers (epoch seconds?); it must hold ISO 8601 "
            "date-times (e.g. 2022-07-18T12:00:00Z)"
        )
    has_tz = text.str.contains(_TZ_SUFFIX).to_numpy(dtype=bool, na_value=False)
    return pd.DatetimeIndex(parsed), parsed.notna().to_numpy() & ~has_tz


def read_measurement_table(
    path: str | Path,
    *,
    vm_range_pu: tuple[float, float] = (0.0, 2.0),
    **unknown: Any,
) -> MeasurementTable:
    """Read and clean a CSV or Parquet measurement table.

    Parameters
    ----------
    path : str or Path
        ``.parquet``/``.pq`` is read as Parquet, anything else as CSV (``.gz`` allowed).
    vm_range_pu : (float, float), default (0, 2)
        Voltages outside this open interval [pu] are treated as garbage (NaN).

    Returns
    -------
    MeasurementTable

    Raises
    ------
    InputDataError
        Missing file, unreadable file, no ``timestamp`` or ``vm_pu`` column, a column
        given twice, an empty bus name, or fewer than two usable rows.
    """
    if unknown:
        reject_unknown("read_measurement_table", unknown, ["vm_range_pu"])
    path = Path(path)
    src = str(path)
    if not path.is_file():
        raise InputDataError(f"{src}: no such file")
    fmt = "parquet" if path.suffix.lower() in (".parquet", ".pq") else "csv"
    try:
        header = _header(path, fmt)
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        raise InputDataError(f"{src}: cannot read the header ({exc})") from exc
    dups = sorted({c for c in header if header.count(c) > 1})
    if dups:
        raise InputDataError(f"{src}: column(s) given more than once: {', '.join(dups)}")
    if "timestamp" not in header:
        raise InputDataError(
            f"{src}: no 'timestamp' column; columns found: {', '.join(header) or '(none)'}"
        )
    columns: dict[str, list[tuple[str, str]]] = {k: [] for k in KINDS}
    ignored: list[str] = []
    problems: list[str] = []
    scale: dict[str, float] = {}
    converted: list[str] = []
    for col in header:
        if col in ("timestamp", "control_sample"):
            continue
        kind, dot, bus = col.partition(".")
        if kind in SCALED_KINDS and dot:
            # pandapower habits: p_mw / q_mvar columns are read as kW / kvar (x 1000).
            kind, factor = SCALED_KINDS[kind]
            scale[col] = factor
            converted.append(col)
        if kind in KINDS and dot:
            if not bus.strip():
                problems.append(f"column {col!r} has an empty bus name")
            elif any(b == bus.strip() for _, b in columns[kind]):
                problems.append(f"bus {bus.strip()!r} has both {kind}.<bus> and a MW/Mvar column")
            else:
                columns[kind].append((col, bus.strip()))
        else:
            ignored.append(col)
    if converted:
        logger.warning(
            "%s: %s read in MW/Mvar and converted to kW/kvar (x 1000), generator sign as every "
            "p_kw column (pandapower's res_bus p_mw uses the load sign: negate it)",
            src,
            ", ".join(converted[:6]) + (" ..." if len(converted) > 6 else ""),
        )
    if not columns["vm_pu"]:
        problems.append(
            "no 'vm_pu.<bus>' column (expected columns like vm_pu.B01, p_kw.B03, q_kvar.B03)"
        )
    if problems:
        raise InputDataError(f"{src}: " + "; ".join(problems))
    if ignored:
        logger.warning("%s: ignoring columns %s", src, ", ".join(ignored))

    try:
        if fmt == "parquet":
            frame = pd.read_parquet(path)
        else:
            # Numeric columns parse at C speed; a column with any non-number comes back as
            # text and is coerced cell by cell below (so that garbage is counted).
            frame = pd.read_csv(
                path, dtype={"timestamp": str}, skipinitialspace=True, encoding="utf-8-sig"
            )
            frame.columns = [str(c).strip() for c in frame.columns]
    except Exception as exc:  # pandas/pyarrow raise many types; all mean "unreadable"
        raise InputDataError(f"{src}: cannot read the table ({type(exc).__name__}: {exc})") from exc
    rows_read = len(frame)

    try:
        ts, naive_mask = _parse_timestamps(frame["timestamp"])
    except InputDataError as exc:
        raise InputDataError(f"{src}: {exc}") from exc
    ok_ts = np.asarray(ts.notna())
    n_bad_ts = int((~ok_ts).sum())
    ts_ns = np.asarray(ts.asi8)
    dup = np.asarray(pd.Series(np.where(ok_ts, ts_ns, np.iinfo(np.int64).min)).duplicated()) & ok_ts
    cand = ok_ts & ~dup
    # Out of order: earlier than the latest timestamp among the rows kept before it.
    prev_max = np.maximum.accumulate(np.where(cand, ts_ns, np.iinfo(np.int64).min))
    prev_max = np.concatenate([[np.iinfo(np.int64).min], prev_max[:-1]])
    late = cand & (ts_ns < prev_max)
    keep = cand & ~late
    n_dup, n_late = int(dup.sum()), int(late.sum())
    naive = int((keep & naive_mask).sum())

    kept = frame.loc[keep]
    index = pd.DatetimeIndex(ts[keep], name="timestamp")
    lo, hi = (float(vm_range_pu[0]), float(vm_range_pu[1]))
    n_unparsable = n_nan = n_range = 0
    blocks: dict[str, pd.DataFrame] = {}
    for kind in KINDS:
        data = {}
        for col, bus in columns[kind]:
            raw = kept[col]
            missing = raw.isna().to_numpy()
            if pd.api.types.is_numeric_dtype(raw.dtype) and not pd.api.types.is_bool_dtype(
                raw.dtype
            ):
                values = raw.to_numpy(dtype=float, na_value=np.nan)
            else:
                text = raw.astype("string").str.strip()
                missing |= (text == "").to_numpy(dtype=bool, na_value=True)
                values = pd.to_numeric(text, errors="coerce").to_numpy(dtype=float, na_value=np.nan)
            bad = np.isnan(values) & ~missing
            rng = ~np.isfinite(values) & ~np.isnan(values)
            if kind == "vm_pu":
                with np.errstate(invalid="ignore"):
                    rng |= np.isfinite(values) & ((values <= lo) | (values >= hi))
            values[rng] = np.nan
            if col in scale:
                values = values * scale[col]
            n_unparsable += int(bad.sum())
            n_nan += int(missing.sum())
            n_range += int(rng.sum())
            data[bus] = values
        blocks[kind] = pd.DataFrame(data, index=index, dtype=float)
    if index.size < 2:
        raise InputDataError(
            f"{src}: fewer than two usable rows ({rows_read} read; {n_bad_ts} unparsable "
            f"timestamps, {n_dup} duplicates, {n_late} out of order)"
        )
    all_vals = np.concatenate([b.to_numpy() for b in blocks.values()], axis=1)
    rows_missing = int(np.isnan(all_vals).any(axis=1).sum())
    step = np.diff(index.asi8) / 1e9
    period = float(np.median(step))
    gap = step > 1.5 * period
    report = TableReport(
        source=src,
        rows_read=rows_read,
        unparsable_timestamps=n_bad_ts,
        duplicate_timestamps=n_dup,
        out_of_order=n_late,
        naive_timestamps=naive,
        unparsable_cells=n_unparsable,
        nan_cells=n_nan,
        out_of_range_cells=n_range,
        rows_with_missing=rows_missing,
        gaps=int(gap.sum()),
        gap_seconds=float(np.sum(step[gap] - period)),
        sampling_period_s=period,
        rows_usable=int(index.size),
        ignored_columns=tuple(ignored),
    )
    for line in report.lines()[1:]:
        logger.info("%s:%s", src, line)
    control = None
    if "control_sample" in header:
        # The rows a controller decided on (written by simulate and record): bridged in the
        # difference chain (docs/estimation.md, "Closed-loop identification").
        flags = pd.to_numeric(kept["control_sample"], errors="coerce")
        control = flags.fillna(0).to_numpy(dtype=float) != 0
    return MeasurementTable(
        timestamp=index,
        vm_pu=blocks["vm_pu"],
        p_kw=blocks["p_kw"],
        q_kvar=blocks["q_kvar"],
        report=report,
        control_sample=control,
    )
