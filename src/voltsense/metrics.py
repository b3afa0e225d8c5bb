"""Estimation metrics of the paper's Table I, as docs/method.md defines them.

* ``RMSE = ‖X_true − X̂‖₂ / ‖X_true‖₂`` over time (a relative error);
* ``PICP = (1/M) Σ 1[X_true ∈ [lower, upper]]`` (coverage probability);
* ``PINAW = (1/(M·R)) Σ (upper − lower)``, ``R = max |X_true|`` over the series
  (for the symmetric interval ``X̂ ± ΔK`` the width is ``2ΔK``);
* ``CWC = PINAW·(1 + η e^{−ν(PICP − α)})``, ``η = 1`` if ``PICP < α`` else 0
  (Khosravi et al. 2013; the paper prints η's cases the other way round).

All are pure functions over arrays that reduce over ``axis`` (default 0, time), so a
``(T,)`` series gives a float and a ``(T, n)`` stack gives ``n`` values. Samples where
any input is NaN are ignored (the count ``M`` is that of the remaining samples); a
series with no valid sample gives NaN. PICP and PINAW are plain fractions (×100 for
percent).
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from voltsense._options import reject_unknown
from voltsense.errors import InputDataError

__all__ = ["cwc", "picp", "pinaw", "rmse"]

FloatOrArray = float | NDArray[np.float64]


def _arrays(where: str, *arrays: ArrayLike) -> list[NDArray[np.float64]]:
    out = [np.asarray(a, dtype=float) for a in arrays]
    shapes = {a.shape for a in out}
    if len(shapes) != 1:
        raise InputDataError(
            f"{where}: inputs must have the same shape, got {', '.join(str(a.shape) for a in out)}"
        )
    if out[0].ndim == 0:
        raise InputDataError(f"{where}: inputs must be arrays over time, got scalars")
    return out


def _result(x: NDArray[np.float64]) -> FloatOrArray:
    return float(x) if np.ndim(x) == 0 else x


def rmse(x_true: ArrayLike, x_est: ArrayLike, *, axis: int = 0, **unknown: Any) -> FloatOrArray:
    """Relative root-mean-square error ``‖X_true − X̂‖₂ / ‖X_true‖₂``.

    Parameters
    ----------
    x_true : array_like, shape (T, ...)
        True coefficient series.
    x_est : array_like, shape (T, ...)
        Estimated series.
    axis : int, default 0
        Time axis reduced over.

    Returns
    -------
    float or numpy.ndarray
        Dimensionless; NaN where ``‖X_true‖₂ = 0`` or no sample is valid.
    """
    if unknown:
        reject_unknown("rmse", unknown, ["axis"])
    t, e = _arrays("rmse", x_true, x_est)
    ok = np.isfinite(t) & np.isfinite(e)
    num = np.sqrt(np.sum(np.where(ok, (t - e) ** 2, 0.0), axis=axis))
    den = np.sqrt(np.sum(np.where(ok, t**2, 0.0), axis=axis))
    with np.errstate(invalid="ignore", divide="ignore"):
        out = np.where(den > 0, num / np.where(den > 0, den, 1.0), np.nan)
    return _result(out)


def picp(
    x_true: ArrayLike, lower: ArrayLike, upper: ArrayLike, *, axis: int = 0, **unknown: Any
) -> FloatOrArray:
    """Prediction interval coverage probability ``(1/M) Σ 1[lower ≤ X_true ≤ upper]``.

    Parameters
    ----------
    x_true : array_like, shape (T, ...)
        True values.
    lower, upper : array_like, shape (T, ...)
        Interval bounds (``X̂ − ΔK``, ``X̂ + ΔK``); bounds are inclusive.
    axis : int, default 0
        Time axis reduced over.

    Returns
    -------
    float or numpy.ndarray
        Fraction in [0, 1]; NaN when no sample is valid.
    """
    if unknown:
        reject_unknown("picp", unknown, ["axis"])
    t, lo, hi = _arrays("picp", x_true, lower, upper)
    ok = np.isfinite(t) & np.isfinite(lo) & np.isfinite(hi)
    inside = ok & (t >= lo) & (t <= hi)
    m = np.sum(ok, axis=axis)
    with np.errstate(invalid="ignore", divide="ignore"):
        out = np.where(m > 0, np.sum(inside, axis=axis) / np.where(m > 0, m, 1), np.nan)
    return _result(out)


def pinaw(
    lower: ArrayLike, upper: ArrayLike, x_true: ArrayLike, *, axis: int = 0, **unknown: Any
) -> FloatOrArray:
    """Prediction interval normalised average width ``(1/(M·R)) Σ (upper − lower)``.

    Parameters
    ----------
    lower, upper : array_like, shape (T, ...)
        Interval bounds.
    x_true : array_like, shape (T, ...)
        True values; ``R = max |x_true|`` over the valid samples of the series.
    axis : int, default 0
        Time axis reduced over.

    Returns
    -------
    float or numpy.ndarray
        Dimensionless; NaN when ``R = 0`` or no sample is valid.
    """
    if unknown:
        reject_unknown("pinaw", unknown, ["axis"])
    lo, hi, t = _arrays("pinaw", lower, upper, x_true)
    ok = np.isfinite(t) & np.isfinite(lo) & np.isfinite(hi)
    m = np.sum(ok, axis=axis)
    r = np.max(np.where(ok, np.abs(t), 0.0), axis=axis)
    width = np.sum(np.where(ok, hi - lo, 0.0), axis=axis)
    good = (m > 0) & (r > 0)
    with np.errstate(invalid="ignore", divide="ignore"):
        out = np.where(good, width / np.where(good, m * r, 1.0), np.nan)
    return _result(out)


def cwc(
    picp: ArrayLike,
    pinaw: ArrayLike,
    *,
    alpha: float = 0.99,
    nu: float = 50.0,
    **unknown: Any,
) -> FloatOrArray:
    """Coverage width-based criterion ``PINAW·(1 + η e^{−ν(PICP − α)})``.

    Parameters
    ----------
    picp : float or array_like
        Coverage probability (fraction).
    pinaw : float or array_like
        Normalised average width.
    alpha : float, default 0.99
        Nominal confidence ``α``.
    nu : float, default 50
        Penalty steepness ``ν``.

    Returns
    -------
    float or numpy.ndarray
        ``PINAW`` when ``PICP ≥ α`` (``η = 0``), ``PINAW (1 + e^{−ν(PICP − α)})``
        otherwise; NaN propagates.
    """
    if unknown:
        reject_unknown("cwc", unknown, ["alpha", "nu"])
    c = np.asarray(picp, dtype=float)
    w = np.asarray(pinaw, dtype=float)
    eta = np.where(c < alpha, 1.0, 0.0)
    with np.errstate(over="ignore"):
        out = w * (1.0 + eta * np.exp(-nu * (c - alpha)))
    out = np.where(np.isnan(c), np.nan, out)
    return _result(out)
