"""Confidence intervals of estimated coefficients: ``ΔK = z·sqrt(σ²_i · P_jj)``.

The estimators share one covariance factor ``P`` (features × features) between all
outputs, scaled per output by the noise variance ``σ²_i``; the half-width of the
two-sided interval at confidence ``α`` is ``z_α · sqrt(σ²_i P_jj)`` with ``z_α`` the
standard normal quantile of ``(1 + α)/2`` (docs/method.md).
"""

from __future__ import annotations

from functools import lru_cache
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.special import ndtri  # norm.ppf without importing scipy.stats (~1 s)

from voltsense._options import reject_unknown
from voltsense.errors import ConfigError

__all__ = ["half_width", "z_score"]


@lru_cache(maxsize=64)
def _z(confidence: float) -> float:
    return float(ndtri(0.5 + 0.5 * confidence))


def z_score(confidence: float) -> float:
    """Two-sided standard normal quantile of a confidence level.

    Parameters
    ----------
    confidence : float
        Probability ``α`` in (0, 1) that the interval covers the true value.

    Returns
    -------
    float
        ``z`` such that ``P(|N(0, 1)| ≤ z) = α`` (0.99 → 2.5758).

    Raises
    ------
    ConfigError
        If ``confidence`` is not strictly between 0 and 1.
    """
    c = float(confidence)
    if not 0.0 < c < 1.0:
        raise ConfigError(f"confidence={confidence!r} must be strictly between 0 and 1")
    return _z(c)


def half_width(
    covariance_diagonal: ArrayLike,
    noise_variance: ArrayLike,
    *,
    confidence: float = 0.99,
    **unknown: Any,
) -> NDArray[np.float64]:
    """Half-widths ``z·sqrt(σ²_i P_jj)`` of the coefficient intervals.

    Parameters
    ----------
    covariance_diagonal : array_like, shape (n_features,)
        Diagonal ``P_jj`` of the shared covariance factor [1/feature unit²].
    noise_variance : array_like, shape (n_outputs,)
        Noise variance ``σ²_i`` of each output [output unit²].
    confidence : float, default 0.99
        Two-sided confidence level ``α``.

    Returns
    -------
    numpy.ndarray, shape (n_features, n_outputs)
        Half-widths in the units of the coefficients (output unit / feature unit).
    """
    if unknown:
        reject_unknown("half_width", unknown, ["confidence"])
    z = z_score(confidence)
    p = np.asarray(covariance_diagonal, dtype=float)
    s2 = np.asarray(noise_variance, dtype=float)
    return z * np.sqrt(np.multiply.outer(np.maximum(p, 0.0), np.maximum(s2, 0.0)))
