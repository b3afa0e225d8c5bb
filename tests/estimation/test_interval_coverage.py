"""Calibration of the intervals on data that follow the linear model with Gaussian noise.

docs/method.md: the 99 % interval must cover the true coefficient about 99 % of the
time. Each example runs independent replications (11 features × 6 outputs, features
in very different units) and pools the coverage of every coefficient.
"""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.signal import lfilter

from voltsense.estimation import (
    RecursiveLeastSquares,
    least_squares,
    seed_from_previous_period,
)
from voltsense.estimation.intervals import z_score
from voltsense.estimation.prewhiten import lag1_autocorrelation
from voltsense.metrics import picp

N, K = 11, 6
Z99 = z_score(0.99)


def _replication(rng: np.random.Generator, m0: int, m1: int, sigma: float):
    scales = 10.0 ** rng.uniform(-4, 1, size=N)  # pu-sized to kW-sized regressors
    x = rng.normal(size=(N, K)) * 1e-3 / scales[:, None]
    h = rng.normal(size=(m0 + m1, N)) * scales
    g = h @ x + sigma * rng.normal(size=(m0 + m1, K))
    return h, g, x


@settings(max_examples=3, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), sigma=st.sampled_from([1e-5, 1e-3]))
def test_rls_f_mu1_intervals_are_calibrated_with_ideal_width(seed: int, sigma: float) -> None:
    rng = np.random.default_rng(seed)
    inside, width_ratio = [], []
    for _ in range(30):
        h, g, x = _replication(rng, 60, 300, sigma)
        ls = least_squares(h[:60], g[:60])
        est = RecursiveLeastSquares(
            N,
            K,
            method="f",
            forgetting=1.0,
            initial_coef=ls.coef,
            initial_covariance=ls.covariance,
            initial_noise_variance=ls.noise_variance,
        )
        est.update(h[60:], g[60:])
        hw = est.half_width(0.99)
        inside.append(np.abs(est.coef - x) <= hw)
        ideal = Z99 * sigma * np.sqrt(np.diag(np.linalg.inv(h.T @ h)))
        width_ratio.append(hw / ideal[:, None])
    coverage = np.mean(inside)
    assert 0.975 <= coverage <= 1.0
    # Width: z σ̂ sqrt(P_jj) with P = (HᵀH)⁻¹ exactly, so the ratio is σ̂/σ.
    assert 0.95 <= np.mean(width_ratio) <= 1.05


@settings(max_examples=2, deadline=None)
@given(seed=st.integers(0, 2**32 - 1))
def test_rls_sf_intervals_cover_with_near_ideal_width(seed: int) -> None:
    """RLS-SF forgets: its intervals must match the actual spread of its estimates.

    The half-width comes from the estimate's exact covariance (Joseph recursion through the
    estimator's own gains), so the standardised errors ``(X̂ − X)/(ΔK/z)`` over many noise
    draws have an RMS near 1; the forgetting factor ``P`` alone would make them about
    ``1/sqrt(2)`` (intervals too wide in every excited direction).
    """
    rng = np.random.default_rng(seed)
    sigma = 1e-4
    inside, z_err, naive = [], [], []
    for _ in range(30):
        h, g, x = _replication(rng, 300, 900, sigma)
        est = seed_from_previous_period(h[:300], g[:300], method="sf").estimator
        est.update(h[300:], g[300:])
        hw = est.half_width(0.99)
        inside.append(np.abs(est.coef - x) <= hw)
        z_err.append((est.coef - x) / (hw / Z99))
        p_hw = Z99 * np.sqrt(np.multiply.outer(np.diag(est.covariance), est.noise_variance))
        naive.append((est.coef - x) / (p_hw / Z99))
    assert 0.975 <= np.mean(inside) <= 1.0
    rms = float(np.sqrt(np.mean(np.square(z_err))))
    assert 0.85 <= rms <= 1.15
    assert float(np.sqrt(np.mean(np.square(naive)))) < 0.8 * rms


def test_coverage_over_time_with_picp() -> None:
    """PICP over a tracked series of a static model, pooled over replications."""
    rng = np.random.default_rng(99)
    sigma = 1e-4
    covered = []
    for _ in range(10):
        h, g, x = _replication(rng, 300, 1500, sigma)
        est = seed_from_previous_period(h[:300], g[:300], method="sf").estimator
        coefs, lows, highs = [], [], []
        for a in range(300, 1800, 30):  # one snapshot per 30 samples
            est.update(h[a : a + 30], g[a : a + 30])
            c, w = est.coef, est.half_width(0.99)
            coefs.append(c)
            lows.append(c - w)
            highs.append(c + w)
        truth = np.broadcast_to(x, (len(coefs), N, K))
        covered.append(picp(truth, np.array(lows), np.array(highs)))
    assert 0.975 <= float(np.mean(covered)) <= 1.0


def test_rls_sf_tracks_a_change_rls_f_mu1_does_not() -> None:
    rng = np.random.default_rng(5)
    n, k, sigma = 4, 2, 1e-4
    x1 = rng.normal(size=(n, k)) * 1e-3
    x2 = x1 * 1.3
    h = rng.normal(size=(6000, n))
    g = np.where(np.arange(6000)[:, None] < 3000, h @ x1, h @ x2) + sigma * rng.normal(
        size=(6000, k)
    )
    sf = seed_from_previous_period(h[:1000], g[:1000], method="sf").estimator
    f1 = seed_from_previous_period(h[:1000], g[:1000], method="f", forgetting=1.0).estimator
    sf.update(h[1000:], g[1000:])
    f1.update(h[1000:], g[1000:])
    assert np.all(np.abs(sf.coef - x2) <= sf.half_width(0.99))
    assert np.abs(f1.coef - x2).max() > 0.05 * np.abs(x2).max()


def _differenced(rng: np.random.Generator, n_rows: int, kind: str):
    """Levels measured with white noise and regressed in first differences, as for the PMU
    data: the residuals are MA(1) with lag-1 autocorrelation −0.5. ``kind`` sets how the
    regressors move: ``steps`` (sparse jumps, like setpoints), ``ramps`` (persistent
    increments, like PV under a clear sky) or ``noise`` (a constant measured with noise:
    the regressor is differenced noise itself)."""
    n_feat, n_out = 6, 3
    scales = 10.0 ** rng.uniform(-2, 1, size=n_feat)
    x = rng.normal(size=(n_feat, n_out)) * 1e-3 / scales[:, None]
    shape = (n_rows + 1, n_feat)
    if kind == "steps":
        inc = rng.normal(size=shape) * scales * (rng.random(shape) < 0.2)
    elif kind == "ramps":
        inc = lfilter([1.0], [1.0, -0.95], rng.normal(size=shape), axis=0) * scales * 0.3
    else:
        inc = np.diff(rng.normal(size=(n_rows + 2, n_feat)), axis=0) * scales
    levels = np.cumsum(inc, axis=0)
    v = levels @ x + 1e-4 * rng.normal(size=(n_rows + 1, n_out))
    return np.diff(levels, axis=0), np.diff(v, axis=0), x


@settings(max_examples=2, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), kind=st.sampled_from(["steps", "ramps", "noise"]))
def test_intervals_are_calibrated_under_ma1_residuals(seed: int, kind: str) -> None:
    """With the residuals' lag-1 correlation carried exactly (``residual_correlation``), the
    standardised errors over many noise draws have an RMS near 1 whatever the regressors
    do; the white-noise formula is far off for ramps (too wide) and noise (too narrow)."""
    rng = np.random.default_rng(seed)
    z_ma1, z_white = [], []
    for _ in range(20):
        h, g, x = _differenced(rng, 1200, kind)
        chain = np.ones(h.shape[0], dtype=bool)
        chain[0] = False
        first = least_squares(h[:400], g[:400])
        rho = lag1_autocorrelation(g[:400] - h[:400] @ first.coef, chain[:400])
        assert -0.6 < rho < -0.4
        for options, out in (
            ({"residual_correlation": float(np.clip(rho, -0.5, 0.5)), "contiguous": chain[:400]},
             z_ma1),
            ({}, z_white),
        ):  # fmt: skip
            est = seed_from_previous_period(h[:400], g[:400], method="sf", **options).estimator
            est.update(h[400:], g[400:], contiguous=chain[400:])
            out.append((est.coef - x) / (est.half_width(0.99) / Z99))
    rms = float(np.sqrt(np.mean(np.square(z_ma1))))
    assert 0.85 <= rms <= 1.15, rms
    if kind != "steps":  # steps: consecutive increments are uncorrelated, both formulas agree
        white = float(np.sqrt(np.mean(np.square(z_white))))
        # (documented 0.30 for ramps and 1.24 for noise; 1.146 was seen on one draw)
        assert abs(white - 1.0) > 0.1, white
