"""Offline (batch) regularised least squares: the seed of the two-stage estimator.

``X̂ = (HᵀH + λI)⁻¹ HᵀΓ`` and ``P = (HᵀH + λI)⁻¹`` (docs/method.md; the paper
prints the solution without the inverse). The solution is computed from a QR
factorisation of the column-equilibrated, ridge-augmented design matrix, never from
an explicit inverse of the normal equations: features in different units (kW, kvar
and a slack voltage in pu) differ by several orders of magnitude.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.linalg import solve_triangular

from voltsense._options import reject_unknown
from voltsense.errors import ConfigError, InputDataError
from voltsense.estimation.intervals import half_width as _half_width

__all__ = ["LeastSquaresResult", "least_squares"]

logger = logging.getLogger(__name__)

#: A diagonal of R smaller than this times the largest one marks a rank-deficient design.
_RANK_RTOL = 1e-10


@dataclass(frozen=True, eq=False)
class LeastSquaresResult:
    """Solution of the batch least-squares problem ``Γ ≈ H X``.

    Attributes
    ----------
    coef : numpy.ndarray, shape (n_features, n_outputs)
        Estimated coefficients ``X̂`` (output unit / feature unit).
    covariance : numpy.ndarray, shape (n_features, n_features)
        ``(HᵀH + λI)⁻¹``: the covariance factor shared by all outputs; the covariance
        of output ``i``'s coefficients is ``noise_variance[i] * covariance``.
    noise_variance : numpy.ndarray, shape (n_outputs,)
        ``σ²_i = ‖Γ_i − H X̂_i‖² / (M − n)``; NaN when ``M ≤ n``.
    n_samples : int
        Number of rows ``M`` used (rows with non-finite values are dropped).
    n_dropped : int
        Rows dropped because they held NaN or infinite values.
    regularization : numpy.ndarray, shape (n_features,)
        The ridge ``λ`` applied to each feature.
    """

    coef: NDArray[np.float64]
    covariance: NDArray[np.float64]
    noise_variance: NDArray[np.float64]
    n_samples: int
    n_dropped: int
    regularization: NDArray[np.float64]

    @property
    def n_features(self) -> int:
        """Number of features (rows of ``coef``)."""
        return int(self.coef.shape[0])

    @property
    def n_outputs(self) -> int:
        """Number of outputs (columns of ``coef``)."""
        return int(self.coef.shape[1])

    def half_width(self, confidence: float = 0.99) -> NDArray[np.float64]:
        """Interval half-widths ``z·sqrt(σ²_i P_jj)``, shape (n_features, n_outputs)."""
        return _half_width(np.diag(self.covariance), self.noise_variance, confidence=confidence)


def least_squares(
    H: ArrayLike,
    Gamma: ArrayLike,
    *,
    regularization: float | ArrayLike = 0.0,
    feature_names: Sequence[str] | None = None,
    **unknown: Any,
) -> LeastSquaresResult:
    """Regularised batch least squares ``X̂ = (HᵀH + λI)⁻¹ HᵀΓ``.

    Parameters
    ----------
    H : array_like, shape (M, n_features)
        Regressor rows ``h`` (for voltage sensitivities: ``[Δp_kw, Δq_kvar, Δvm_slack_pu]``).
    Gamma : array_like, shape (M, n_outputs) or (M,)
        Outputs ``γ`` (voltage changes [pu]); a 1-D array is one output.
    regularization : float or array_like of shape (n_features,), default 0
        Ridge ``λ ≥ 0`` in the units of ``HᵀH`` (feature unit²); an array gives one
        ``λ`` per feature (a diagonal ridge).
    feature_names : sequence of str, optional
        Names used in error messages.

    Returns
    -------
    LeastSquaresResult

    Raises
    ------
    InputDataError
        Shapes disagree, or ``HᵀH + λI`` is singular (some features have no
        independent excitation and ``λ = 0``): the message names them.
    ConfigError
        Negative regularization or an unknown keyword.

    Notes
    -----
    Rows holding NaN or infinite values are dropped (counted in ``n_dropped`` and
    logged). The noise variance uses ``M − n`` degrees of freedom also when ``λ > 0``.
    """
    if unknown:
        reject_unknown("least_squares", unknown, ["regularization", "feature_names"])
    h = np.asarray(H, dtype=float)
    g = np.asarray(Gamma, dtype=float)
    if g.ndim == 1:
        g = g[:, None]
    if h.ndim != 2 or g.ndim != 2 or h.shape[0] != g.shape[0]:
        raise InputDataError(
            f"least_squares: H must be (M, n_features) and Gamma (M, n_outputs) with the same M; "
            f"got H {h.shape} and Gamma {np.shape(Gamma)}"
        )
    n = h.shape[1]
    names = list(feature_names) if feature_names is not None else [f"#{j}" for j in range(n)]
    if len(names) != n:
        raise InputDataError(f"least_squares: {len(names)} feature names for {n} features")
    lam = np.broadcast_to(np.asarray(regularization, dtype=float), (n,)).copy()
    if np.any(~np.isfinite(lam)) or np.any(lam < 0):
        raise ConfigError(f"least_squares: regularization must be finite and >= 0, got {lam}")

    finite = np.isfinite(h).all(axis=1) & np.isfinite(g).all(axis=1)
    n_dropped = int(h.shape[0] - finite.sum())
    if n_dropped:
        logger.info("least_squares: dropped %d of %d rows with NaN/inf", n_dropped, h.shape[0])
        h = h[finite]
        g = g[finite]
    m = h.shape[0]

    # Column equilibration: H = Hs D, HᵀH + Λ = D (HsᵀHs + Λ D⁻²) D.
    scale = np.sqrt(np.einsum("ij,ij->j", h, h))
    scale[scale == 0.0] = 1.0
    hs = h / scale
    lam_s = lam / scale**2
    a = np.vstack([hs, np.diag(np.sqrt(lam_s))]) if np.any(lam_s > 0) else hs
    b = np.vstack([g, np.zeros((a.shape[0] - m, g.shape[1]))])
    if a.shape[0] < n:
        raise InputDataError(
            f"least_squares: {m} usable rows for {n} features and no regularization; "
            "need at least as many rows as features"
        )
    q, r = np.linalg.qr(a, mode="reduced")
    d = np.abs(np.diag(r))
    weak = d <= _RANK_RTOL * max(float(d.max(initial=0.0)), 1e-300)
    if np.any(weak):
        # Identify the features without independent excitation from the scaled Gram matrix.
        gram = a.T @ a
        w, v = np.linalg.eigh(gram)
        null = v[:, w <= _RANK_RTOL * max(float(w.max(initial=0.0)), 1e-300)]
        involved = [names[j] for j in range(n) if np.any(np.abs(null[j]) > 1e-6)] or [
            names[j] for j in np.flatnonzero(weak)
        ]
        raise InputDataError(
            f"least_squares: H^T H + λI is singular ({m} rows): no independent excitation of "
            f"{', '.join(involved)}; add excitation, drop those features or use regularization > 0"
        )
    coef_s = solve_triangular(r, q.T @ b)
    r_inv = solve_triangular(r, np.eye(n))
    cov_s = r_inv @ r_inv.T
    cov = cov_s / np.outer(scale, scale)
    cov = 0.5 * (cov + cov.T)
    coef = coef_s / scale[:, None]
    resid = g - h @ coef
    dof = m - n
    noise = np.einsum("ij,ij->j", resid, resid) / dof if dof > 0 else np.full(g.shape[1], np.nan)
    return LeastSquaresResult(
        coef=coef,
        covariance=cov,
        noise_variance=noise,
        n_samples=m,
        n_dropped=n_dropped,
        regularization=lam,
    )
