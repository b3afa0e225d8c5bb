"""The noise deadband of the regressors: what it zeroes, and the bias it removes."""

from __future__ import annotations

import numpy as np
import pytest

from voltsense.estimation import build_regressors, least_squares
from voltsense.estimation.two_stage import seed_from_previous_period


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


def test_a_pair_with_an_upstream_step_is_dropped_and_the_noise_kept():
    vs = np.array([1.02, 1.0203, 1.0101, 1.0099, 1.0100])
    p = np.array([[0.0], [0.0], [2.0], [2.0], [2.0]])
    v = np.ones((5, 1))
    reg = build_regressors(v, p, np.zeros_like(p), vm_slack_pu=vs, deadband_rel=0.002)
    # the -0.0102 pu tap (above 0.002 * 1.0203 pu) goes, with the power step in its row;
    # the slack's 3e-4 and 2e-4 pu changes are sensor noise and stay
    assert reg.n_dropped_slack_step == 1 and reg.n_samples == 3
    np.testing.assert_allclose(reg.H[:, -1], [3e-4, -2e-4, 1e-4], atol=1e-12)
    np.testing.assert_array_equal(reg.contiguous, [False, False, True])  # the chain breaks
    off = build_regressors(v, p, np.zeros_like(p), vm_slack_pu=vs)
    assert off.n_dropped_slack_step == 0 and off.n_samples == 4
    no_slack = build_regressors(v, p, np.zeros_like(p), slack_regressor=False, deadband_rel=0.002)
    assert no_slack.n_dropped_slack_step == 0 and no_slack.n_samples == 4


def test_an_upstream_step_stays_out_of_the_power_coefficient():
    """Regressed on every noisy sample, the slack coefficient is attenuated to a fraction
    of its true ~1 (the upstream grid's 1-s moves are smaller than the PMU's noise). A tap
    step that shares its row with a power step then leaves its residual on the power
    coefficient. Seen on a closed-loop day (seed 101, clear, slack 1.02 pu): the plant's Kp
    went from +0.33 to -0.51 pu/MW at one such row, and stayed negative all day. Dropping
    the pairs with an upstream step keeps it out."""
    rng = np.random.default_rng(11)
    n, n_seed, shared = 30_000, 10_000, 25_000
    k_p, k_v0 = 0.5e-3, 1.0  # pu/kW, pu/pu
    vs = 1.02 + np.cumsum(rng.normal(0, 4e-5, n))  # the upstream grid's wander
    p = np.zeros(n)
    for at in rng.choice(np.arange(100, n_seed), 20, replace=False):
        p[at:] += rng.choice([-2.0, 2.0])  # the seed's power steps
    for at in rng.choice(np.arange(100, n_seed), 3, replace=False):
        vs[at:] += 0.01  # the seed's tap steps
    vs[shared:] -= 0.01  # a tap step ...
    p[shared:] += 2.0  # ... in the same second as a power step
    v = k_v0 * vs + k_p * p
    v_meas = v + rng.normal(0, 2e-4, n)
    vs_meas = vs + rng.normal(0, 2e-4, n)

    def estimate(**deadband):
        reg = build_regressors(
            v_meas[:, None], p[:, None], np.zeros((n, 0)), vm_slack_pu=vs_meas, **deadband
        )
        cut = int(np.searchsorted(reg.index, n_seed))
        seeded = seed_from_previous_period(reg.H[:cut], reg.Gamma[:cut]).estimator
        before = seeded.coef[:, 0].copy()
        seeded.update(reg.H[cut:], reg.Gamma[cut:], contiguous=reg.contiguous[cut:])
        return reg, before, seeded.coef[:, 0]

    reg, raw_before, raw_after = estimate()
    assert raw_before[1] < 0.5 * k_v0  # attenuated by the noise: the problem is real
    assert abs(raw_after[0] - k_p) > 2 * k_p  # and the tap lands on the power coefficient
    reg, before, after = estimate(deadband_rel=0.002)
    assert reg.n_dropped_slack_step == 4
    assert abs(before[0] - k_p) < 0.2 * k_p  # the seed's 20 steps: ~6 % standard error
    assert abs(after[0] - before[0]) < 0.05 * k_p  # the tap did not move it
