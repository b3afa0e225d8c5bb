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


def test_deadband_zeroes_slack_noise_and_keeps_a_tap_step():
    vs = np.array([1.02, 1.0203, 1.0101, 1.0099])
    p = np.zeros((4, 1))
    v = np.ones((4, 1))
    reg = build_regressors(v, p, p, vm_slack_pu=vs, deadband_rel=0.002)
    # 3e-4 pu < 0.002·1.0203 pu is sensor noise; the -0.0102 pu tap step stays.
    np.testing.assert_allclose(reg.H[:, -1], [0.0, -0.0102, 0.0], atol=1e-12)
    off = build_regressors(v, p, p, vm_slack_pu=vs)
    np.testing.assert_allclose(off.H[:, -1], [3e-4, -0.0102, -2e-4], atol=1e-12)


def test_slack_deadband_keeps_a_tap_step_out_of_the_power_coefficient():
    """Regressed on every noisy sample, the slack coefficient is attenuated to a fraction
    of its true ~1 (the upstream grid's 1-s moves are smaller than the PMU's noise). A tap
    step that shares its row with a power step then leaves its residual on the power
    coefficient. Seen on a closed-loop day (seed 101, clear, slack 1.02 pu): the plant's Kp
    went from +0.46 to -1.6 pu/MW at one such row. Zeroing the slack change below the
    noise deadband keeps only the taps, which identify the coefficient without bias."""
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
        seeded = seed_from_previous_period(reg.H[:n_seed], reg.Gamma[:n_seed]).estimator
        before = seeded.coef[:, 0].copy()
        seeded.update(reg.H[n_seed:], reg.Gamma[n_seed:])
        return before, seeded.coef[:, 0]

    raw_before, raw_after = estimate()
    before, after = estimate(deadband_rel=0.002)
    assert raw_before[1] < 0.5 * k_v0  # attenuated: the problem is real
    assert abs(raw_after[0] - k_p) > 2 * k_p  # the tap lands on the power coefficient
    assert abs(before[1] - k_v0) < 0.05 and abs(after[1] - k_v0) < 0.05
    assert abs(after[0] - k_p) < 0.25 * k_p  # one noisy row's worth of error, no more


def test_a_seed_without_tap_starts_the_slack_coefficient_at_one():
    """After the deadband a seed period without a tap step has an all-zero slack column:
    LS's ridge would start the coefficient at 0, the physics says |v_i|/|v_0| ~ 1."""
    from voltsense.errors import ConfigError
    from voltsense.estimation.decoupling import decoupling_for
    from voltsense.estimation.pipeline import seed_estimator

    rng = np.random.default_rng(3)
    n = 5_000
    p = np.cumsum(rng.choice([0.0, 2.0, -2.0], size=n, p=[0.99, 0.005, 0.005]))
    vs = 1.02 + rng.normal(0, 2e-4, n)  # sensor noise only: no tap
    v = 1.0 + 0.5e-3 * p + rng.normal(0, 2e-4, n)
    names = {"output_buses": ["B2"], "injection_buses": ["B2"], "slack_bus": "B1"}
    reg = build_regressors(v[:, None], p[:, None], np.zeros((n, 0)), vm_slack_pu=vs,
                           deadband_rel=0.002, **names)  # fmt: skip
    assert not reg.H[:, -1].any()
    seeded = seed_estimator(reg, decoupling_for(reg.layout, enabled=False)).two_stage
    assert seeded is not None
    assert seeded.estimator.coef[-1, 0] == 1.0
    assert seeded.seed.coef[-1, 0] == 0.0  # the LS itself is left as it is
    vs_tap = vs.copy()
    vs_tap[n // 2 :] += 0.01
    v_tap = v + np.where(np.arange(n) >= n // 2, 0.0098, 0.0)
    reg = build_regressors(v_tap[:, None], p[:, None], np.zeros((n, 0)), vm_slack_pu=vs_tap,
                           deadband_rel=0.002, **names)  # fmt: skip
    seeded = seed_estimator(reg, decoupling_for(reg.layout, enabled=False)).two_stage
    assert seeded is not None
    assert abs(seeded.estimator.coef[-1, 0] - 0.98) < 0.05  # a tap: LS's own value
    with pytest.raises(ConfigError, match="prior_coef"):
        seed_from_previous_period(reg.H, reg.Gamma, prior_coef=np.ones(3))
