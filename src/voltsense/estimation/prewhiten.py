"""Whitening of the MA(1) residuals that first differences create.

The voltage model is regressed in first differences (docs/method.md). White sensor noise
``n_t`` then enters every residual as ``n_t − n_{t−1}``: consecutive residuals are
correlated (lag-1 autocorrelation near −0.5; about −0.45 on the default day). Ordinary
(recursive) least squares on such rows is still consistent, but its covariance
``σ² (HᵀH)⁻¹`` is wrong: too wide where the regressors move smoothly (their noise
telescopes) and too narrow where they are noise themselves.

The textbook remedy is generalised least squares: filter both sides with the inverse of the
residuals' MA(1) polynomial, ``y*_t = y_t − θ y*_{t−1}`` (and the same for every regressor),
so that the filtered residuals are white and the usual covariance is right. ``θ`` is the
invertible root of ``ρ₁ = θ / (1 + θ²)``, with ``ρ₁`` the lag-1 autocorrelation of the seed's
LS residuals. The filter restarts wherever the difference chain breaks (a gap or a dropped
pair). :class:`Prewhitener` keeps the last filtered row between blocks, so the loop can feed
it one control period at a time and get the same rows as filtering the whole day at once.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Mapping
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from voltsense._ar1 import ar1_filter
from voltsense.errors import ConfigError, InputDataError

__all__ = ["THETA_LIMIT", "Prewhitener", "lag1_autocorrelation", "ma1_theta"]

FloatArray = NDArray[np.float64]

THETA_LIMIT = 0.9
"""``|θ|`` is clipped here: ``θ → −1`` would integrate the differences back to levels."""


def lag1_autocorrelation(residuals: ArrayLike, contiguous: ArrayLike) -> float:
    """Pooled lag-1 autocorrelation of residual rows (M, n_outputs) along the chain.

    Only pairs of rows ``(k−1, k)`` with ``contiguous[k]`` count; each output is
    normalised by its own variance. NaN when fewer than 10 such pairs exist.
    """
    e = np.asarray(residuals, dtype=float)
    if e.ndim == 1:
        e = e[:, None]
    c = np.asarray(contiguous, dtype=bool).reshape(-1)
    if c.shape[0] != e.shape[0]:
        raise InputDataError(f"lag1_autocorrelation: {c.shape[0]} flags for {e.shape[0]} rows")
    pairs = np.flatnonzero(c[1:]) + 1
    if pairs.size < 10:
        return math.nan
    scale = np.sqrt(np.mean(e * e, axis=0))
    scale = np.where(scale > 0, scale, 1.0)
    z = e / scale
    return float(np.mean(z[pairs] * z[pairs - 1]))


def ma1_theta(rho1: float, *, limit: float = THETA_LIMIT) -> float:
    """Invertible MA(1) coefficient ``θ`` of lag-1 autocorrelation ``ρ₁``, clipped to
    ``±limit``.

    ``ρ₁ = θ / (1 + θ²)``; for ``|ρ₁| ≥ 0.5`` the root is at the clip limit (NaN: 0).
    """
    if not math.isfinite(rho1) or abs(rho1) < 1e-12:
        return 0.0
    r = max(min(rho1, 0.5), -0.5)
    theta = (1.0 - math.sqrt(max(1.0 - 4.0 * r * r, 0.0))) / (2.0 * r)
    return max(min(theta, limit), -limit)


class Prewhitener:
    """The filter ``y*_t = y_t − θ y*_{t−1}`` on regressor and output rows, restartable.

    Parameters
    ----------
    theta : float
        MA(1) coefficient of the residuals, ``|θ| ≤ THETA_LIMIT`` (0: no filtering).
    n_features, n_outputs : int
        Row lengths of ``H`` and ``Gamma``.
    limit : float, default THETA_LIMIT
        Largest ``|θ|`` accepted, below 1 (the bias-compensated estimator filters closer to
        the unit root, :mod:`voltsense.estimation.bias_compensation`).
    """

    def __init__(
        self, theta: float, n_features: int, n_outputs: int, *, limit: float = THETA_LIMIT
    ) -> None:
        th = float(theta)
        if not (0.0 <= limit < 1.0):
            raise ConfigError(f"Prewhitener: limit={limit!r} must lie in [0, 1)")
        if not (math.isfinite(th) and abs(th) <= limit):
            raise ConfigError(f"Prewhitener: theta={theta!r} must lie in [-{limit:g}, {limit:g}]")
        self.theta = th
        self.limit = float(limit)
        self.n_features = int(n_features)
        self.n_outputs = int(n_outputs)
        self._last: FloatArray | None = None  # last filtered [h*, γ*] row, None: restart

    def reset(self) -> None:
        """Break the chain: the next row starts a new filter."""
        self._last = None

    def apply(
        self, H: ArrayLike, Gamma: ArrayLike, contiguous: ArrayLike
    ) -> tuple[FloatArray, FloatArray]:
        """Filter rows in order; ``contiguous[k]`` False restarts the filter at row ``k``.

        The first row continues the previous call's chain when ``contiguous[0]`` is True.
        """
        h = np.asarray(H, dtype=float)
        g = np.asarray(Gamma, dtype=float)
        c = np.asarray(contiguous, dtype=bool).reshape(-1)
        if h.ndim != 2 or g.ndim != 2 or not (h.shape[0] == g.shape[0] == c.shape[0]):
            raise InputDataError(
                f"Prewhitener.apply: H {h.shape}, Gamma {g.shape}, contiguous {c.shape}"
            )
        x = np.concatenate([h, g], axis=1)
        if x.shape[0] == 0:
            return h.copy(), g.copy()
        if self.theta == 0.0:
            self._last = x[-1].copy()
            return h.copy(), g.copy()
        out = np.empty_like(x)
        starts = np.flatnonzero(~c)
        bounds = np.r_[0, starts[starts > 0], x.shape[0]]
        for s, e in itertools.pairwise(bounds.tolist()):
            prev = self._last if (c[s] and self._last is not None) else None
            out[s:e] = ar1_filter(x[s:e], -self.theta, prev)
            self._last = out[e - 1].copy()
        n = self.n_features
        return out[:, :n], out[:, n:]

    def state(self) -> dict[str, Any]:
        """JSON-able state (``theta`` and the last filtered row)."""
        return {"theta": self.theta, "last": None if self._last is None else self._last.tolist()}

    @classmethod
    def from_state(
        cls,
        state: Mapping[str, Any],
        n_features: int,
        n_outputs: int,
        *,
        limit: float = THETA_LIMIT,
    ) -> Prewhitener:
        """Rebuild from :meth:`state` (``limit`` as the constructor's)."""
        new = cls(float(state["theta"]), n_features, n_outputs, limit=limit)
        last = state.get("last")
        if last is not None:
            arr = np.asarray(last, dtype=float)
            if arr.shape != (n_features + n_outputs,):
                raise ConfigError(f"Prewhitener state: last row has shape {arr.shape}")
            new._last = arr
        return new
