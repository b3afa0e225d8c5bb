"""The noise deadband of the regressors: what it zeroes, and the bias it removes."""

from __future__ import annotations

import numpy as np
import pytest

from voltsense.estimation import build_regressors, least_squares


def test_deadband_zeroes_small_changes_and_keeps_steps():
    p = np.array([[10.0], [10.01], [11.0], [11.0005]])
    v = np.array([[1.0], [1.0], [1.001], [1.001]])
    reg = build_regressors(
        v, p, np.zeros_like(p), slack_regressor=False, deadband_rel=0.002, deadband_kw=0.0
    )
    # 0.01 kW < 0.002·10.01 kW is noise; 0.99 kW is a step; 0.0005 kW is noise.
    np.testing.assert_allclose(reg.H[:, 0], [0.0, 0.99, 0.0])
    reg_off = build_regressors(v, p, np.zeros_like(p), slack_regressor=False)
    np.testing.assert_allclose(reg_off.H[:, 0], [0.01, 0.99, 0.0005])


def test_unknown_deadband_keyword_is_rejected():
    with pytest.raises(Exception, match="deadband"):
        build_regressors(
            np.ones((3, 1)), np.ones((3, 1)), np.ones((3, 1)), slack_regressor=False, dead_band=0.1
        )


def test_deadband_removes_the_shared_voltage_noise_bias():
    """A PMU computes P from the same noisy voltage it reports: P·(1+ε_v)(1+ε_i).

    With a smooth PV ramp the 1-s change of P is that noise, and least squares finds a
    coefficient of about |v|/|p|·σ_v²/(σ_v²+σ_i²) instead of the true one. The deadband
    keeps only the genuine steps.
    """
    rng = np.random.default_rng(7)
    n = 200_000
    k_true = 1.7e-3  # pu/kW
    p = np.linspace(5.0, 20.0, n)  # a clear-sky ramp [kW]
    for at in rng.choice(n, 40, replace=False):  # a few genuine 0.5-kW steps
        p[at:] += rng.choice([-0.5, 0.5])
    load = np.cumsum(rng.normal(0, 0.05, n))  # another injection, measured exactly
    v = 1.0 + k_true * p + 0.3e-3 * load
    sigma_v, sigma_i = 1.5e-4, 3.7e-4
    eps_v = rng.normal(0, sigma_v, n)
    eps_i = rng.normal(0, sigma_i, n)
    v_meas = v * (1 + eps_v)
    p_meas = p * (1 + eps_v) * (1 + eps_i)
    x = np.column_stack([p_meas, load])

    def estimate(**deadband):
        reg = build_regressors(
            v_meas[:, None], x, np.zeros((n, 0)), slack_regressor=False, **deadband
        )
        return least_squares(reg.H, reg.Gamma).coef[0, 0]

    biased = estimate()
    fixed = estimate(deadband_rel=0.002, deadband_kw=0.002)
    assert biased > 2 * k_true  # the problem is real: several times the true value
    assert abs(fixed - k_true) < 0.12 * k_true  # the deadband fixes it (3 sigma of LS)
