"""Read weather, injection and slack series from CSV or Parquet, resampled to 1 s.

Files have a ``timestamp`` column (ISO 8601; naive times are taken as UTC) or a datetime
index (Parquet). Weather columns use pvlib's names (``ghi`` [W/m²], ``temp_air`` [°C],
``wind_speed`` [m/s]). Data are checked, not trusted: unparsable timestamps and values,
non-finite and implausible numbers are counted, logged and dropped; duplicate timestamps
keep their first row; gaps are bridged by linear interpolation in time. Data finer than 1 s
are averaged into 1-s bins first. A file that does not cover the requested window, or a
column with nothing usable in it, is an :class:`~voltsense.errors.InputDataError` naming the
file, the column and the window.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd
from numpy.typing import NDArray

from voltsense.errors import InputDataError

__all__ = ["SeriesTable", "read_series", "resample_to_index"]

log = logging.getLogger(__name__)
FloatArray = NDArray[np.float64]

#: Plausible value ranges; values outside are dropped (counted, logged) before interpolation.
PLAUSIBLE: Mapping[str, tuple[float, float]] = {
    "ghi": (-50.0, 1600.0),
    "temp_air": (-60.0, 70.0),
    "wind_speed": (0.0, 80.0),
    "vm_pu": (0.5, 1.5),
}


@dataclass(frozen=True)
class SeriesTable:
    """Columns read from one file, resampled to the requested 1-s index.

    Attributes
    ----------
    path : str
        The file.
    index : pandas.DatetimeIndex
        The requested UTC index.
    columns : dict of str to array (T,)
        One array per column found.
    dropped : dict of str to int
        Values dropped per column (unparsable, non-finite, implausible).
    """

    path: str
    index: pd.DatetimeIndex
    columns: dict[str, FloatArray]
    dropped: dict[str, int]


def _read_frame(path: Path) -> pd.DataFrame:
    try:
        if path.suffix.lower() in (".parquet", ".pq"):
            return pd.read_parquet(path)
        return pd.read_csv(path, float_precision="round_trip")
    except (OSError, ValueError) as exc:
        raise InputDataError(f"{path}: cannot read: {exc}") from None


def _timestamps(frame: pd.DataFrame, path: Path) -> pd.DatetimeIndex:
    if "timestamp" in frame.columns:
        raw = frame["timestamp"]
    elif isinstance(frame.index, pd.DatetimeIndex):
        raw = frame.index.to_series(index=frame.index)
    else:
        raise InputDataError(
            f"{path}: no 'timestamp' column and no datetime index; columns: "
            + ", ".join(map(str, frame.columns))
        )
    stamps = pd.to_datetime(raw, errors="coerce", utc=False, format="mixed")
    if getattr(stamps.dt, "tz", None) is None:
        log.info("%s: timestamps have no time zone; taken as UTC", path)
        stamps = stamps.dt.tz_localize("UTC")
    else:
        stamps = stamps.dt.tz_convert("UTC")
    return pd.DatetimeIndex(stamps)


def read_series(
    path: str | Path,
    index: pd.DatetimeIndex,
    *,
    columns: Sequence[str] | None = None,
    prefixes: Sequence[str] = (),
    required: Sequence[str] = (),
) -> SeriesTable:
    """Read numeric columns from a CSV or Parquet file onto a 1-s UTC index.

    Parameters
    ----------
    path : str or path
        The file (``.csv``, ``.parquet``).
    index : pandas.DatetimeIndex
        Target timestamps (1 s apart, UTC).
    columns : sequence of str, optional
        Columns to read when present (exact names).
    prefixes : sequence of str
        Also read every column whose name starts with one of these (``"p_kw."``).
    required : sequence of str
        Columns that must be present.

    Returns
    -------
    SeriesTable

    Raises
    ------
    InputDataError
        Unreadable file, no timestamps, missing required columns, a window not covered,
        or a column with no usable value in the window.
    """
    p = Path(path)
    frame = _read_frame(p)
    stamps = _timestamps(frame, p)
    bad_time = int(stamps.isna().sum())
    if bad_time:
        log.warning("%s: %d row(s) with unparsable timestamps dropped", p, bad_time)
    names = [
        c
        for c in frame.columns
        if c != "timestamp"
        and ((columns is not None and c in columns) or any(str(c).startswith(x) for x in prefixes))
    ]
    missing = [c for c in required if c not in frame.columns]
    if missing:
        raise InputDataError(
            f"{p}: missing column(s) {', '.join(missing)}; found: "
            + ", ".join(map(str, frame.columns))
        )
    data = pd.DataFrame(
        {c: pd.to_numeric(frame[c], errors="coerce").to_numpy(dtype=float) for c in names},
        index=stamps,
    )
    data = data[~data.index.isna()]
    data = data.sort_index(kind="stable")
    dup = data.index.duplicated(keep="first")
    if dup.any():
        log.warning(
            "%s: %d duplicate timestamp(s); the first row of each is kept", p, int(dup.sum())
        )
        data = data[~dup]
    dropped: dict[str, int] = {}
    for c in names:
        col = data[c].to_numpy(dtype=float, copy=True)
        bad = ~np.isfinite(col)
        base = str(c).split(".")[0]
        if base in PLAUSIBLE:
            lo, hi = PLAUSIBLE[base]
            with np.errstate(invalid="ignore"):
                bad |= (col < lo) | (col > hi)
        unparsable = int(bad.sum())
        if unparsable:
            log.warning(
                "%s: column %s: %d unusable value(s) (not a number, not finite or "
                "implausible) dropped",
                p,
                c,
                unparsable,
            )
        col[bad] = np.nan
        data[c] = col
        dropped[str(c)] = unparsable
    out: dict[str, FloatArray] = {}
    problems: list[str] = []
    for c in names:
        try:
            out[str(c)] = resample_to_index(data[c], index, where=f"{p}: column {c}")
        except InputDataError as exc:
            problems.append(str(exc))
    if problems:
        raise InputDataError("; ".join(problems))
    return SeriesTable(path=str(p), index=index, columns=out, dropped=dropped)


def _ns(index: pd.Index) -> NDArray[np.int64]:
    """Nanoseconds since the epoch, whatever the index's stored resolution."""
    return np.asarray(pd.DatetimeIndex(index).as_unit("ns").asi8, dtype=np.int64)


def resample_to_index(series: pd.Series, index: pd.DatetimeIndex, *, where: str) -> FloatArray:
    """Values of a time series on a 1-s index: 1-s means of finer data, linear in time.

    Raises
    ------
    InputDataError
        If the series has no valid value or does not cover ``index``.
    """
    s = series.dropna()
    if s.empty:
        raise InputDataError(f"{where}: no usable value")
    if len(s) > 1:
        step = float(np.median(np.diff(_ns(s.index)))) / 1e9
        if step < 1.0:
            s = s.resample("1s").mean().dropna()
    first, last = s.index[0], s.index[-1]
    if first > index[0] or last < index[-1]:
        raise InputDataError(
            f"{where}: covers {first} to {last}, but {index[0]} to {index[-1]} is needed"
        )
    ref = _ns(index[:1])[0]  # relative seconds: exact in float64, unlike raw nanoseconds
    x = (_ns(index) - ref) / 1e9
    xp = (_ns(s.index) - ref) / 1e9
    values = np.interp(x, xp, s.to_numpy(dtype=float))
    gaps = np.diff(xp)
    long = int(np.sum(gaps > 60.0))
    if long:
        log.info("%s: %d gap(s) longer than 60 s bridged by linear interpolation", where, long)
    return values
