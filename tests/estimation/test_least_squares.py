"""Batch least squares against the closed form and numpy's lstsq."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from voltsense.errors import ConfigError, InputDataError
from voltsense.estimation import least_squares
from voltsense.estimation.intervals import half_width, z_score


def _data(seed: int, m: int = 400, n: int = 5, k: int = 3, scales: np.ndarray | None = None):
    rng = np.random.default_rng(seed)
    s = np.ones(n) if scales is None else scales
    h = rng.normal(size=(m, n)) * s
    x = rng.normal(size=(n, k)) / s[:, None]
    g = h @ x + 0.01 * rng.normal(size=(m, k))
    return h, g, x


@settings(max_examples=30, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    n=st.integers(1, 8),
    k=st.integers(1, 4),
    lam=st.sampled_from([0.0, 1e-3, 1.0, 50.0]),
)
def test_matches_closed_form(seed: int, n: int, k: int, lam: float) -> None:
    h, g, _ = _data(seed, m=60, n=n, k=k)
    res = least_squares(h, g, regularization=lam)
    a = h.T @ h + lam * np.eye(n)
    np.testing.assert_allclose(res.coef, np.linalg.solve(a, h.T @ g), rtol=1e-8, atol=1e-12)
    np.testing.assert_allclose(res.covariance, np.linalg.inv(a), rtol=1e-8, atol=1e-14)
    rss = ((g - h @ res.coef) ** 2).sum(axis=0)
    np.testing.assert_allclose(res.noise_variance, rss / (60 - n), rtol=1e-10)
    assert res.n_samples == 60 and res.n_dropped == 0


def test_badly_scaled_columns_match_lstsq() -> None:
    """kW-sized and pu-sized (1e-4) regressors side by side: QR on scaled columns."""
    scales = np.array([5.0, 0.5, 1e-4, 2e-5, 30.0])
    h, g, _x = _data(1, scales=scales)
    res = least_squares(h, g)
    ref = np.linalg.lstsq(h, g, rcond=None)[0]
    np.testing.assert_allclose(res.coef, ref, rtol=1e-9)
    # The covariance is the inverse of the Gram matrix: P (HᵀH) = I.
    np.testing.assert_allclose(res.covariance @ (h.T @ h), np.eye(5), atol=1e-8)
    assert np.allclose(res.covariance, res.covariance.T, rtol=0, atol=0)


def test_per_feature_regularization() -> None:
    h, g, _ = _data(2)
    lam = np.array([0.0, 1.0, 2.0, 3.0, 4.0])
    res = least_squares(h, g, regularization=lam)
    a = h.T @ h + np.diag(lam)
    np.testing.assert_allclose(res.coef, np.linalg.solve(a, h.T @ g), rtol=1e-9)
    np.testing.assert_array_equal(res.regularization, lam)


def test_one_output_as_1d() -> None:
    h, g, _ = _data(3, k=1)
    res = least_squares(h, g[:, 0])
    assert res.coef.shape == (5, 1) and res.noise_variance.shape == (1,)


def test_nan_rows_are_dropped_and_counted() -> None:
    h, g, _ = _data(4)
    h2, g2 = h.copy(), g.copy()
    h2[10, 2] = np.nan
    g2[20, 0] = np.inf
    res = least_squares(h2, g2)
    keep = np.ones(len(h), bool)
    keep[[10, 20]] = False
    ref = least_squares(h[keep], g[keep])
    assert res.n_dropped == 2 and res.n_samples == len(h) - 2
    np.testing.assert_allclose(res.coef, ref.coef, rtol=1e-12)


def test_singular_design_names_the_features() -> None:
    h, g, _ = _data(5, n=3)
    h[:, 2] = 2.0 * h[:, 0]  # collinear with the first
    with pytest.raises(InputDataError, match=r"p_kw\.B03.*q_kvar\.B03|q_kvar\.B03"):
        least_squares(h, g, feature_names=["p_kw.B03", "p_kw.B05", "q_kvar.B03"])
    h[:, 2] = 0.0  # no excitation at all
    with pytest.raises(InputDataError, match=r"q_kvar\.B03"):
        least_squares(h, g, feature_names=["p_kw.B03", "p_kw.B05", "q_kvar.B03"])
    # A ridge makes it solvable, the unexcited coefficient shrinks to zero.
    res = least_squares(h, g, regularization=1e-6)
    assert abs(res.coef[2]).max() < 1e-12


def test_too_few_rows() -> None:
    h, g, _ = _data(6, m=3, n=5)
    with pytest.raises(InputDataError, match="at least as many rows"):
        least_squares(h, g)
    res = least_squares(h, g, regularization=1.0)
    assert np.all(np.isnan(res.noise_variance))


def test_bad_options_and_shapes() -> None:
    h, g, _ = _data(7)
    with pytest.raises(ConfigError, match="unknown option 'ridge'"):
        least_squares(h, g, ridge=1.0)  # type: ignore[call-arg]
    with pytest.raises(ConfigError, match="regularization"):
        least_squares(h, g, regularization=-1.0)
    with pytest.raises(InputDataError, match="same M"):
        least_squares(h, g[:-1])


def test_half_width_is_z_sigma_sqrt_pjj() -> None:
    h, g, _ = _data(8)
    res = least_squares(h, g)
    hw = res.half_width(0.95)
    ref = 1.959963984540054 * np.sqrt(np.outer(np.diag(res.covariance), res.noise_variance))
    np.testing.assert_allclose(hw, ref, rtol=1e-12)
    assert z_score(0.99) == pytest.approx(2.5758293035489)
    with pytest.raises(ConfigError, match="confidence"):
        z_score(1.0)
    with pytest.raises(ConfigError, match="unknown option"):
        half_width([1.0], [1.0], level=0.9)  # type: ignore[call-arg]
