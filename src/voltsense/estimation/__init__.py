"""Estimation of voltage sensitivity coefficients from measurements (docs/method.md).

* :func:`build_regressors`: first differences ``γ = Δ|v|``, ``h = [Δp, Δq, Δ|v_0|]``
  with gaps and NaN skipped, never interpolated;
* :func:`least_squares`: the offline regularised LS seed;
* :class:`RecursiveLeastSquares`: RLS-F / RLS-SF online, one covariance shared by all
  outputs, calibrated intervals ``z·sqrt(σ²_i P_jj)``;
* :func:`seed_from_previous_period`: LS on a previous period → RLS;
* :class:`BiasCompensatedLS`: errors-in-variables least squares, the noise estimated from
  the rows (``voltsense estimate``'s default);
* :func:`track_coefficients`: run an estimator over a series, one snapshot per period;
* :func:`standardized_errors`: calibration of intervals against the truth;
* :class:`FeatureLayout`: split ``X`` into ``kp_pu_per_kw``, ``kq_pu_per_kvar``,
  ``kv0_pu_per_pu`` oriented ``[i, j] = ∂|v_i|/∂p_j``.
"""

from __future__ import annotations

from voltsense.estimation.bias_compensation import BiasCompensatedLS
from voltsense.estimation.calibration import standardized_errors
from voltsense.estimation.intervals import half_width, z_score
from voltsense.estimation.least_squares import LeastSquaresResult, least_squares
from voltsense.estimation.regressors import (
    CoefficientBlocks,
    FeatureLayout,
    Regressors,
    build_regressors,
)
from voltsense.estimation.rls import (
    DEFAULT_FORGETTING,
    DEFAULT_TAU_MAX,
    DEFAULT_TAU_MIN,
    Method,
    RecursiveLeastSquares,
)
from voltsense.estimation.series import CoefficientSeries, track_coefficients
from voltsense.estimation.two_stage import (
    TwoStageSeed,
    feature_scale_from,
    seed_from_previous_period,
)

__all__ = [
    "DEFAULT_FORGETTING",
    "DEFAULT_TAU_MAX",
    "DEFAULT_TAU_MIN",
    "BiasCompensatedLS",
    "CoefficientBlocks",
    "CoefficientSeries",
    "FeatureLayout",
    "LeastSquaresResult",
    "Method",
    "RecursiveLeastSquares",
    "Regressors",
    "TwoStageSeed",
    "build_regressors",
    "feature_scale_from",
    "half_width",
    "least_squares",
    "seed_from_previous_period",
    "standardized_errors",
    "track_coefficients",
    "z_score",
]
