"""The MA(1) prewhitener: the invertible root, and block-by-block equals all at once."""

from __future__ import annotations

import numpy as np
import pytest

from voltsense.estimation.prewhiten import Prewhitener, lag1_autocorrelation, ma1_theta


def test_theta_is_the_invertible_root_of_rho1():
    for theta in (-0.8, -0.5, -0.2, 0.0, 0.3):
        rho = theta / (1 + theta**2)
        assert ma1_theta(rho) == pytest.approx(theta, abs=1e-12)
    assert ma1_theta(-0.5) == -0.9  # the unit root is clipped
    assert ma1_theta(float("nan")) == 0.0


def test_differenced_white_noise_is_whitened():
    rng = np.random.default_rng(0)
    n = np.diff(rng.normal(size=(20001, 2)), axis=0)  # MA(1) with theta = -1
    contiguous = np.ones(n.shape[0], dtype=bool)
    rho = lag1_autocorrelation(n, contiguous)
    assert rho == pytest.approx(-0.5, abs=0.02)
    w = Prewhitener(ma1_theta(-0.45), 1, 1)
    _, g = w.apply(n[:, :1], n[:, 1:], contiguous)
    assert abs(lag1_autocorrelation(g, contiguous)) < abs(rho) / 2


def test_blocks_continue_the_chain_and_breaks_restart_it():
    rng = np.random.default_rng(1)
    h, g = rng.normal(size=(100, 3)), rng.normal(size=(100, 2))
    c = np.ones(100, dtype=bool)
    c[[0, 40]] = False
    whole = Prewhitener(-0.6, 3, 2).apply(h, g, c)
    pieces = Prewhitener(-0.6, 3, 2)
    a = pieces.apply(h[:25], g[:25], c[:25])
    b = Prewhitener.from_state(pieces.state(), 3, 2).apply(h[25:], g[25:], c[25:])
    np.testing.assert_allclose(np.vstack([a[0], b[0]]), whole[0], rtol=1e-12)
    np.testing.assert_allclose(np.vstack([a[1], b[1]]), whole[1], rtol=1e-12)
    np.testing.assert_array_equal(whole[0][40], h[40])  # restarted at the break
