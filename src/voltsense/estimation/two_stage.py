"""Two-stage estimation: least squares on a previous period seeds the online RLS.

The paper seeds RLS with the LS solution on the previous day's measurements
(appendix A). :func:`seed_from_previous_period` does that and also fixes the feature
scale the RLS works with (the RMS of each regressor on the seed period), so that the
RLS-SF eigenvalue bounds ``[τ_min, τ_max]`` mean the same whatever the units. For
RLS-SF the seed covariance is mapped into ``[τ_min, τ_max]`` by clipping its
eigenvalues in the scaled coordinates (docs/method.md: the bounds hold when ``P₀`` starts
inside them).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from voltsense._options import check_choice, reject_unknown
from voltsense.errors import ConfigError, InputDataError
from voltsense.estimation.least_squares import LeastSquaresResult, least_squares
from voltsense.estimation.rls import (
    DEFAULT_TAU_MAX,
    DEFAULT_TAU_MIN,
    Method,
    RecursiveLeastSquares,
)

__all__ = ["TwoStageSeed", "feature_scale_from", "seed_from_previous_period"]


@dataclass(frozen=True, eq=False)
class TwoStageSeed:
    """An RLS estimator initialised from a least-squares fit.

    Attributes
    ----------
    estimator : RecursiveLeastSquares
        Ready for online updates (mutable).
    seed : LeastSquaresResult
        The least-squares fit it started from.
    feature_scale : numpy.ndarray, shape (n_features,)
        Scale of each feature used by the estimator.
    """

    estimator: RecursiveLeastSquares
    seed: LeastSquaresResult
    feature_scale: NDArray[np.float64]


def feature_scale_from(H: ArrayLike) -> NDArray[np.float64]:
    """Root-mean-square of each regressor column (a positive scale per feature).

    Columns that are all zero (or NaN) get the median scale of the others (1 when
    there is none), so that the scale is always positive and finite.

    Parameters
    ----------
    H : array_like, shape (M, n_features)

    Returns
    -------
    numpy.ndarray, shape (n_features,)
    """
    h = np.asarray(H, dtype=float)
    if h.ndim != 2:
        raise InputDataError(f"feature_scale_from: H must be (M, n_features), got {h.shape}")
    with np.errstate(invalid="ignore"):
        rms = np.sqrt(np.nanmean(h * h, axis=0)) if h.shape[0] else np.zeros(h.shape[1])
    ok = np.isfinite(rms) & (rms > 0)
    fill = float(np.median(rms[ok])) if ok.any() else 1.0
    return np.where(ok, rms, fill)


def seed_from_previous_period(
    H: ArrayLike,
    Gamma: ArrayLike,
    *,
    method: Method = "sf",
    regularization: float | ArrayLike = 0.0,
    relative_regularization: float = 0.0,
    forgetting: float | None = None,
    tau_min: float | None = None,
    tau_max: float | None = None,
    noise_window: int = 300,
    drift: float = 0.0,
    residual_correlation: float = 0.0,
    model_error: float = 0.0,
    contiguous: ArrayLike | None = None,
    feature_scale: Literal["auto"] | ArrayLike = "auto",
    feature_names: Sequence[str] | None = None,
    **unknown: Any,
) -> TwoStageSeed:
    """Least squares on a previous period, then an RLS estimator started from it.

    Parameters
    ----------
    H : array_like, shape (M, n_features)
        Regressors of the seed period (see :func:`build_regressors`).
    Gamma : array_like, shape (M, n_outputs)
        Voltage changes of the seed period [pu].
    method : {"sf", "f"}, default "sf"
        The online estimator.
    regularization : float or array_like, default 0
        Ridge ``λ`` of the seed LS, in feature units².
    relative_regularization : float, default 0
        Extra ridge relative to each feature's energy: ``λ_j += r·M·d_j²`` with ``d`` the
        feature scale (``= r·Σ_t h_tj²`` for the RMS scale; a column without any
        excitation gets the median scale). 1e-6 keeps a collinear or unexcited seed
        solvable at negligible bias.
    forgetting, tau_min, tau_max, noise_window, drift, residual_correlation, model_error
        Passed to :class:`RecursiveLeastSquares`.
    contiguous : array_like of bool, shape (M,), optional
        Whether each seed row's noise follows the previous row's (default: all but the
        first). With ``residual_correlation`` ``ρ`` the seed's covariance is the exact
        ``(HᵀH)⁻¹ Hᵀ Ω H (HᵀH)⁻¹`` of LS under MA(1) noise (``Ω`` tridiagonal in ``ρ``).
    feature_scale : "auto" or array_like, default "auto"
        ``"auto"``: :func:`feature_scale_from` on ``H``.
    feature_names : sequence of str, optional
        For error messages.

    Returns
    -------
    TwoStageSeed

    Raises
    ------
    InputDataError
        The seed period is singular (names the features) or too short.
    ConfigError
        Bad or unknown options.
    """
    if unknown:
        reject_unknown(
            "seed_from_previous_period",
            unknown,
            [
                "method",
                "regularization",
                "relative_regularization",
                "forgetting",
                "tau_min",
                "tau_max",
                "noise_window",
                "drift",
                "residual_correlation",
                "model_error",
                "contiguous",
                "feature_scale",
                "feature_names",
            ],
        )
    check_choice("seed_from_previous_period", "method", method, ["sf", "f"])
    h = np.asarray(H, dtype=float)
    g = np.asarray(Gamma, dtype=float)
    if g.ndim == 1:
        g = g[:, None]
    rel = float(relative_regularization)
    if not rel >= 0:
        raise ConfigError(f"seed_from_previous_period: relative_regularization={rel} must be >= 0")
    if isinstance(feature_scale, str):
        check_choice("seed_from_previous_period", "feature_scale", feature_scale, ["auto"])
        d = feature_scale_from(h)
    else:
        d = np.asarray(feature_scale, dtype=float)
    lam = np.broadcast_to(np.asarray(regularization, dtype=float), (h.shape[-1],)).copy()
    if rel > 0:
        # r·Σ_t h_tj² = r·M·d_j² for the RMS scale; an all-zero column gets the median scale.
        lam = lam + rel * h.shape[0] * d**2
    ls = least_squares(h, g, regularization=lam, feature_names=feature_names)
    p_scaled = ls.covariance * np.outer(d, d)
    options: dict[str, Any] = {}
    if method == "sf":
        t_min = DEFAULT_TAU_MIN if tau_min is None else float(tau_min)
        t_max = DEFAULT_TAU_MAX if tau_max is None else float(tau_max)
        w, v = np.linalg.eigh(0.5 * (p_scaled + p_scaled.T))
        p_scaled = (v * np.clip(w, t_min, t_max)) @ v.T
        p_scaled = 0.5 * (p_scaled + p_scaled.T)
        options.update(tau_min=t_min, tau_max=t_max)
        if forgetting is not None:
            options["forgetting"] = forgetting  # rejected by the estimator, clearly
    else:
        options["forgetting"] = forgetting
        if tau_min is not None:
            options["tau_min"] = tau_min
        if tau_max is not None:
            options["tau_max"] = tau_max
    noise = ls.noise_variance
    est = RecursiveLeastSquares(
        ls.n_features,
        ls.n_outputs,
        method=method,
        initial_coef=ls.coef,
        initial_covariance=p_scaled / np.outer(d, d),
        initial_noise_variance=noise if np.all(np.isfinite(noise)) else None,
        noise_window=noise_window,
        drift=drift,
        residual_correlation=residual_correlation,
        model_error=model_error,
        feature_scale=d,
        **options,
    )
    cov = ls.covariance
    last_gain = None
    rho = float(residual_correlation)
    if rho and h.shape[0] > 1:
        c = np.ones(h.shape[0], dtype=bool) if contiguous is None else np.asarray(contiguous)
        c = c.astype(bool).copy()
        c[0] = False
        k = np.flatnonzero(c)
        r1 = h[k].T @ h[k - 1]  # Σ h_t h_{t−1}ᵀ over contiguous pairs
        cov = cov + rho * cov @ (r1 + r1.T) @ cov
        cov = 0.5 * (cov + cov.T)
        last_gain = ls.covariance @ h[-1]
    est.set_estimate_covariance(cov, last_gain=last_gain)
    return TwoStageSeed(estimator=est, seed=ls, feature_scale=d)
