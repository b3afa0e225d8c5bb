"""Calibration of coefficient intervals: standardised errors against the truth.

An interval ``x̂ ± z_α σ`` is calibrated when the standardised error
``(x̂ − x_true) / σ`` has unit spread over time and noise draws. Its RMS per coefficient and
day says how far from that an estimator is: near 1 calibrated, below 1 intervals too wide,
above 1 too narrow (or biased: the mean says which). PICP alone cannot tell a calibrated
interval from one three times too wide: both cover 99 % and more.

``σ`` is recovered from the reported half-width, ``σ = half_width / z_α``, so any table of
estimates, half-widths and true values works: ``simulate``'s ``coefficients.parquet``
(``timestamp, name, kind, bus, wrt_bus, coef, half_width, true``) or a ``voltsense estimate``
table joined with the truth.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pandas as pd

from voltsense._options import reject_unknown
from voltsense.errors import InputDataError
from voltsense.estimation.intervals import z_score

__all__ = ["standardized_errors"]

_SYMBOL = {"p": "Kp", "q": "Kq", "vm": "Kv"}


def _names(frame: pd.DataFrame) -> pd.Series:
    if "name" in frame.columns:
        return frame["name"].astype(str)
    missing = {"kind", "bus", "wrt_bus"} - set(frame.columns)
    if missing:
        raise InputDataError(
            "standardized_errors: need a 'name' column or 'kind', 'bus', 'wrt_bus'; missing "
            + ", ".join(sorted(missing))
        )
    sym = frame["kind"].astype(str).map(_SYMBOL).fillna("K")
    return sym + "[" + frame["bus"].astype(str) + "," + frame["wrt_bus"].astype(str) + "]"


def standardized_errors(
    coefficients: pd.DataFrame, confidence: float = 0.99, **unknown: Any
) -> pd.DataFrame:
    """Standardised errors ``(coef − true) / σ`` summarised per coefficient.

    Parameters
    ----------
    coefficients : pandas.DataFrame
        Long form with columns ``coef``, ``half_width`` and ``true`` (same units), and
        ``name`` (``Kp[B09,B03]``) or ``kind``, ``bus``, ``wrt_bus``; one row per
        coefficient and snapshot.
    confidence : float, default 0.99
        Confidence the half-widths were computed at (``σ = half_width / z``).

    Returns
    -------
    pandas.DataFrame
        Indexed by coefficient name (in order of first appearance), columns:

        * ``rms``: RMS of the standardised error (1 = calibrated);
        * ``mean``: its mean (bias in units of ``σ``);
        * ``outside``: share of snapshots with ``|error| > z`` (1 − PICP);
        * ``n``: snapshots counted.

        Snapshots with a NaN value or a half-width that is not positive are not counted;
        a coefficient with none left has NaN statistics and ``n = 0``.

    Raises
    ------
    InputDataError
        A needed column is missing.
    ConfigError
        ``confidence`` outside (0, 1), or an unknown keyword.
    """
    if unknown:
        reject_unknown("standardized_errors", unknown, ["confidence"])
    z = z_score(confidence)
    missing = {"coef", "half_width", "true"} - set(coefficients.columns)
    if missing:
        raise InputDataError("standardized_errors: missing column(s) " + ", ".join(sorted(missing)))
    names = _names(coefficients)
    coef = coefficients["coef"].to_numpy(dtype=float)
    width = coefficients["half_width"].to_numpy(dtype=float)
    true = coefficients["true"].to_numpy(dtype=float)
    with np.errstate(divide="ignore", invalid="ignore"):
        err = (coef - true) / (width / z)
    ok = np.isfinite(err) & (width > 0)
    frame = pd.DataFrame({"name": names.to_numpy(), "e": np.where(ok, err, np.nan)})
    order = pd.unique(frame["name"])
    grouped = frame.groupby("name", sort=False)["e"]
    out = pd.DataFrame(
        {
            "rms": grouped.apply(
                lambda e: float(np.sqrt(np.nanmean(e * e))) if e.notna().any() else np.nan
            ),
            "mean": grouped.apply(lambda e: float(np.nanmean(e)) if e.notna().any() else np.nan),
            "outside": grouped.apply(
                lambda e: float(np.mean(np.abs(e.dropna()) > z)) if e.notna().any() else np.nan
            ),
            "n": grouped.count().astype(np.int64),
        }
    )
    out.index.name = "coefficient"
    return out.loc[order]
