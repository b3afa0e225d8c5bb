"""Coefficients that the data cannot tell apart, and the combination they do determine.

A load at a constant power factor moves its P and Q together (``Δq = tanφ·Δp``), so the data
determine only ``Kp + tanφ·Kq`` of that bus, not ``Kp`` and ``Kq`` separately: their estimates
are strongly anti-correlated (−0.99 for the default day's loads L1 and L2) and each alone has
an interval 5–7 times wider than the combination's. An estimate in such a direction can sit
several of its own standard errors away from the truth while the combination is right.

:func:`collinear_injections` finds those buses from the estimate's covariance (shared by all
outputs), and :func:`combination_estimates` gives the well-determined combination with its
interval: the eigenvector of the smallest variance of the bus's 2×2 (Kp, Kq) covariance block,
scaled to weight 1 on Kp. :func:`sign_bounded` reports the separate ``Kp`` and ``Kq`` of such a
bus as what the combination and the physical signs allow, not as the estimator's guess in the
direction no data excite.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from voltsense.errors import ConfigError, InputDataError
from voltsense.estimation.intervals import z_score
from voltsense.estimation.regressors import FeatureLayout

__all__ = [
    "DEFAULT_CORRELATION_LIMIT",
    "CollinearPair",
    "collinear_injections",
    "combination_estimates",
    "sign_bounded",
]

FloatArray = NDArray[np.float64]

DEFAULT_CORRELATION_LIMIT = 0.95
"""``|corr(K̂p, K̂q)|`` at or above which a bus's pair is reported as not identifiable
separately (each interval then at least ``1/sqrt(1 − 0.95²) ≈ 3.2`` times the width it would
have if the other coefficient were known)."""


@dataclass(frozen=True)
class CollinearPair:
    """A bus whose ``Kp`` and ``Kq`` are not identifiable separately.

    Attributes
    ----------
    wrt_bus : str
        The injection bus.
    p_feature, q_feature : int
        Feature indices of its ``Δp`` and ``Δq``.
    correlation : float
        Correlation of the two estimates (the same for every output).
    q_weight : float
        ``t`` of the identifiable combination ``Kp + t·Kq`` (``≈ tanφ`` of the load).
    """

    wrt_bus: str
    p_feature: int
    q_feature: int
    correlation: float
    q_weight: float


def collinear_injections(
    covariance: ArrayLike,
    layout: FeatureLayout,
    *,
    correlation_limit: float = DEFAULT_CORRELATION_LIMIT,
) -> tuple[CollinearPair, ...]:
    """Buses of ``layout`` whose ``(Kp, Kq)`` estimates correlate beyond the limit.

    Parameters
    ----------
    covariance : array_like, shape (n_features, n_features)
        Covariance of the estimate up to the noise factor (e.g.
        :attr:`RecursiveLeastSquares.estimate_covariance`).
    layout : FeatureLayout
    correlation_limit : float, default 0.95
    """
    c = np.asarray(covariance, dtype=float)
    n = layout.n_features
    if c.shape != (n, n):
        raise InputDataError(f"collinear_injections: covariance {c.shape}, layout has {n}")
    n_p = len(layout.p_buses)
    out = []
    for k, bus in enumerate(layout.q_buses):
        if bus not in layout.p_buses:
            continue
        i, j = layout.p_buses.index(bus), n_p + k
        block = c[np.ix_([i, j], [i, j])]
        denom = float(np.sqrt(block[0, 0] * block[1, 1]))
        if not (denom > 0 and np.all(np.isfinite(block))):
            continue
        rho = float(block[0, 1] / denom)
        if abs(rho) < correlation_limit:
            continue
        _, u = np.linalg.eigh(0.5 * (block + block.T))
        best = u[:, 0]
        if abs(best[0]) < 1e-12:
            continue
        out.append(CollinearPair(bus, i, j, rho, float(best[1] / best[0])))
    return tuple(out)


def combination_estimates(
    coef: ArrayLike,
    covariance: ArrayLike,
    noise_variance: ArrayLike,
    pairs: tuple[CollinearPair, ...],
    *,
    confidence: float,
    model_error: float = 0.0,
) -> tuple[FloatArray, FloatArray]:
    """``Kp + t·Kq`` of each pair for every output, and its half-width.

    Parameters
    ----------
    model_error : float, default 0
        The estimator's relative model error ``ε`` (its ``model_error``): each coefficient's
        own ``(ε·K)²`` is added to the combination's variance as it is to the coefficient's
        (``z·sqrt(σ² wᵀCw + ε² Σ_j (w_j K_j)²)``), so that the combination is as wide as the
        coefficients it is made of allow (docs/estimation.md, "Calibration: choosing the
        interval defaults").

    Returns
    -------
    coef, half_width : (n_pairs, n_outputs)
    """
    x = np.asarray(coef, dtype=float)
    c = np.asarray(covariance, dtype=float)
    s2 = np.maximum(np.asarray(noise_variance, dtype=float), 0.0)
    z = z_score(confidence)
    eps = float(model_error)
    if not (math.isfinite(eps) and 0.0 <= eps < 1.0):
        raise ConfigError(f"combination_estimates: model_error={model_error!r} must lie in [0, 1)")
    values = np.empty((len(pairs), x.shape[1]))
    widths = np.empty_like(values)
    for k, pair in enumerate(pairs):
        w = np.zeros(x.shape[0])
        w[pair.p_feature] = 1.0
        w[pair.q_feature] = pair.q_weight
        values[k] = w @ x
        variance = max(float(w @ c @ w), 0.0) * s2
        if eps > 0.0:
            variance = variance + eps**2 * np.sum((w[:, None] * x) ** 2, axis=0)
        widths[k] = z * np.sqrt(variance)
    return values, widths


def sign_bounded(
    coef: ArrayLike,
    half_width: ArrayLike,
    combination_coef: ArrayLike,
    combination_half_width: ArrayLike,
    pairs: tuple[CollinearPair, ...],
) -> tuple[FloatArray, FloatArray, int]:
    """The separate ``Kp`` and ``Kq`` of each collinear pair, bounded by the identified
    combination and the physical signs.

    In a radial feeder an injection raises the voltage, so ``Kp ≥ 0`` and ``Kq ≥ 0`` (the
    prior the robust controller applies to its intervals too). With the combination
    ``Kp + t·Kq ≤ c⁺`` (``c⁺`` the upper end of its interval, ``t > 0``) that bounds the pair
    to ``Kp ∈ [0, c⁺]`` and ``Kq ∈ [0, c⁺/t]``, returned as midpoint and half-width. The
    estimator's own separate values carry no information in the direction the data do not
    excite but the sensors' noise, and their intervals there are too narrow
    (docs/estimation.md, "Coefficients that cannot be identified separately").

    Parameters
    ----------
    coef, half_width : array_like, shape (n_features, n_outputs)
        The estimates and half-widths in the power basis (the loop's readout).
    combination_coef, combination_half_width : array_like, shape (n_pairs, n_outputs)
        :func:`combination_estimates` of ``pairs``.
    pairs : tuple of CollinearPair

    Returns
    -------
    coef, half_width : ndarray, shape (n_features, n_outputs)
        Copies, with the pairs' entries replaced where ``t > 0`` and ``c⁺ > 0``.
    n_conflicts : int
        Entries left as the estimator had them because the combination's whole interval
        lies below zero (the data contradict the signs).
    """
    x = np.array(coef, dtype=float)
    w = np.array(half_width, dtype=float)
    c = np.asarray(combination_coef, dtype=float)
    cw = np.asarray(combination_half_width, dtype=float)
    n_out = x.shape[1] if x.ndim == 2 else -1
    if x.shape != w.shape or n_out < 0 or not (c.shape == cw.shape == (len(pairs), n_out)):
        raise InputDataError(
            f"sign_bounded: coef {x.shape} and half_width {w.shape} must be one 2-d shape, "
            f"the combinations {c.shape} and {cw.shape} ({len(pairs)}, {n_out})"
        )
    conflicts = 0
    for k, pair in enumerate(pairs):
        t = pair.q_weight
        if not (math.isfinite(t) and t > 0.0):
            continue
        upper = c[k] + cw[k]
        ok = np.isfinite(upper) & (upper > 0.0)
        conflicts += int(np.count_nonzero(np.isfinite(upper) & ~ok))
        half = np.where(ok, 0.5 * upper, np.nan)
        x[pair.p_feature] = np.where(ok, half, x[pair.p_feature])
        w[pair.p_feature] = np.where(ok, half, w[pair.p_feature])
        x[pair.q_feature] = np.where(ok, half / t, x[pair.q_feature])
        w[pair.q_feature] = np.where(ok, half / t, w[pair.q_feature])
    return x, w, conflicts
