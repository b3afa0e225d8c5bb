"""Run an online estimator over a measurement series and keep one snapshot per period.

The control loop reads the coefficients every period (30 s by default); offline, the
same snapshots describe how the estimates and their intervals evolve.
:func:`track_coefficients` feeds the estimator block by block (one block per period)
and records coefficients, half-widths and noise variances at the end of each period
that contained at least one sample; periods without samples (gaps) are not reported.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import pandas as pd
from numpy.typing import ArrayLike, NDArray

from voltsense._options import reject_unknown
from voltsense.errors import ConfigError, InputDataError
from voltsense.estimation.online import OnlineEstimator
from voltsense.estimation.regressors import FeatureLayout

__all__ = ["CoefficientSeries", "OnlineEstimator", "track_coefficients"]


#: Long-form ``kind`` of each feature block: ∂|v_i|/∂p_j, ∂|v_i|/∂q_j, ∂|v_i|/∂|v_0|.
KIND_P, KIND_Q, KIND_VM = "p", "q", "vm"


@dataclass(frozen=True, eq=False)
class CoefficientSeries:
    """Snapshots of an online estimate, one per period.

    Attributes
    ----------
    timestamp : pandas.DatetimeIndex, shape (K,)
        End of each reported period (UTC).
    coef, half_width : numpy.ndarray, shape (K, n_features, n_outputs)
        Coefficients and interval half-widths at those times.
    noise_variance : numpy.ndarray, shape (K, n_outputs)
        Noise variance of each output [pu²].
    n_samples : numpy.ndarray of int, shape (K,)
        Updates in each period.
    layout : FeatureLayout
        Names of features and outputs.
    confidence : float
        Confidence of the intervals.
    covariance : numpy.ndarray, shape (K, n_features, n_features), optional
        The estimate's covariance up to ``σ²_i`` at each snapshot
        (:attr:`RecursiveLeastSquares.estimate_covariance`).
    """

    timestamp: pd.DatetimeIndex
    coef: NDArray[np.float64]
    half_width: NDArray[np.float64]
    noise_variance: NDArray[np.float64]
    n_samples: NDArray[np.int64]
    layout: FeatureLayout
    confidence: float
    covariance: NDArray[np.float64] | None = None

    def to_frame(self) -> pd.DataFrame:
        """Long form: ``timestamp, bus, wrt_bus, kind, coef, half_width``.

        ``kind`` is ``"p"`` (pu/kW), ``"q"`` (pu/kvar) or ``"vm"`` (pu/pu, the slack
        voltage); ``bus`` is the output bus ``i`` and ``wrt_bus`` the bus ``j`` of
        ``∂|v_i|/∂x_j``.
        """
        lay = self.layout
        wrt = [*lay.p_buses, *lay.q_buses] + ([lay.slack_bus] if lay.slack_bus else [])
        kinds = (
            [KIND_P] * len(lay.p_buses)
            + [KIND_Q] * len(lay.q_buses)
            + ([KIND_VM] if lay.slack_bus else [])
        )
        k, n, m = self.coef.shape  # rows ordered (period, feature, output)
        times = (
            self.timestamp if self.timestamp.tz is not None else self.timestamp.tz_localize("UTC")
        )
        frame = pd.DataFrame(
            {
                "timestamp": times.tz_convert("UTC").repeat(n * m),
                "bus": np.tile(np.asarray(lay.output_buses, dtype=object), k * n),
                "wrt_bus": np.tile(np.repeat(np.asarray(wrt, dtype=object), m), k),
                "kind": np.tile(np.repeat(np.asarray(kinds, dtype=object), m), k),
                "coef": self.coef.reshape(-1),
                "half_width": self.half_width.reshape(-1),
            }
        )
        for col in ("bus", "wrt_bus", "kind"):
            frame[col] = frame[col].astype("string")
        return frame


def track_coefficients(
    estimator: OnlineEstimator,
    H: ArrayLike,
    Gamma: ArrayLike,
    sample_times: pd.DatetimeIndex,
    *,
    layout: FeatureLayout,
    every: pd.Timedelta | str = "30s",
    confidence: float = 0.99,
    progress: Callable[[int], None] | None = None,
    contiguous: ArrayLike | None = None,
    **unknown: Any,
) -> CoefficientSeries:
    """Update ``estimator`` with ``(H, Gamma)`` and snapshot it at every period end.

    Parameters
    ----------
    estimator : OnlineEstimator
        Updated in place (:class:`~voltsense.estimation.rls.RecursiveLeastSquares`, or
        :class:`~voltsense.estimation.bias_compensation.BiasCompensatedLS`).
    H : array_like, shape (M, n_features)
    Gamma : array_like, shape (M, n_outputs)
    sample_times : pandas.DatetimeIndex, shape (M,)
        Time of each row (the later endpoint of its difference), increasing.
    layout : FeatureLayout
        Names of features and outputs (must match the estimator's sizes).
    every : pandas.Timedelta or str, default "30s"
        Reporting period; periods are aligned to multiples of ``every`` since the epoch
        and a row at time ``t`` belongs to the period ending at ``ceil(t / every)``.
    confidence : float, default 0.99
        Confidence of the half-widths.
    progress : callable, optional
        Called with the number of rows processed after each period.
    contiguous : array_like of bool, shape (M,), optional
        Passed to :meth:`RecursiveLeastSquares.update` (the difference chain's continuity).

    Returns
    -------
    CoefficientSeries
    """
    if unknown:
        reject_unknown(
            "track_coefficients",
            unknown,
            ["layout", "every", "confidence", "progress", "contiguous"],
        )
    period = pd.Timedelta(every)
    if period <= pd.Timedelta(0):
        raise ConfigError(f"track_coefficients: every={every!r} must be positive")
    h = np.asarray(H, dtype=float)
    g = np.asarray(Gamma, dtype=float)
    times = pd.DatetimeIndex(sample_times)
    if times.tz is None:
        times = times.tz_localize("UTC")
    if h.shape[0] != g.shape[0] or h.shape[0] != len(times):
        raise InputDataError(
            f"track_coefficients: H {h.shape}, Gamma {g.shape} and {len(times)} times disagree"
        )
    if (layout.n_features, layout.n_outputs) != (estimator.n_features, estimator.n_outputs):
        raise InputDataError(
            f"track_coefficients: layout has {layout.n_features} features × "
            f"{layout.n_outputs} outputs, the estimator {estimator.n_features} × "
            f"{estimator.n_outputs}"
        )
    chain = None if contiguous is None else np.asarray(contiguous, dtype=bool).reshape(-1)
    if chain is not None and chain.shape[0] != h.shape[0]:
        raise InputDataError(
            f"track_coefficients: {chain.shape[0]} contiguous flags for {h.shape[0]} rows"
        )
    ends = times.ceil(period)
    codes = ends.asi8
    if codes.size and np.any(np.diff(codes) < 0):
        raise InputDataError("track_coefficients: sample_times must be increasing")
    starts = (
        np.flatnonzero(np.r_[True, codes[1:] != codes[:-1]]) if codes.size else np.array([], int)
    )
    bounds = np.r_[starts, codes.size]
    n_rep = starts.size
    coef = np.empty((n_rep, estimator.n_features, estimator.n_outputs))
    hw = np.empty_like(coef)
    s2 = np.empty((n_rep, estimator.n_outputs))
    cov = np.empty((n_rep, estimator.n_features, estimator.n_features))
    counts = np.zeros(n_rep, dtype=np.int64)
    for k in range(n_rep):
        a, b = int(bounds[k]), int(bounds[k + 1])
        before = estimator.n_updates
        estimator.update(h[a:b], g[a:b], contiguous=None if chain is None else chain[a:b])
        counts[k] = estimator.n_updates - before
        coef[k] = estimator.coef
        hw[k] = estimator.half_width(confidence)
        s2[k] = estimator.noise_variance
        cov[k] = estimator.estimate_covariance
        if progress is not None:
            progress(b - a)
    return CoefficientSeries(
        timestamp=pd.DatetimeIndex(ends[starts] if n_rep else ends[:0], name="timestamp"),
        coef=coef,
        half_width=hw,
        noise_variance=s2,
        n_samples=counts,
        layout=layout,
        confidence=float(confidence),
        covariance=cov,
    )
