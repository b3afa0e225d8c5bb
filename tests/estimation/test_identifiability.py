"""The collinearity detector: a constant-power-factor load's Kp and Kq are reported as one
identifiable combination ``Kp + tanφ·Kq``; a bus whose P and Q move independently is not."""

from __future__ import annotations

import numpy as np
import pytest

from voltsense.errors import ConfigError, InputDataError
from voltsense.estimation import FeatureLayout, least_squares
from voltsense.estimation.identifiability import collinear_injections, combination_estimates


def test_constant_power_factor_load_is_flagged_with_its_tan_phi():
    rng = np.random.default_rng(4)
    n = 5000
    tan_phi = 0.33
    dp_load = rng.normal(0, 1.0, n)
    dp_pv = rng.normal(0, 1.0, n)
    dq_pv = rng.normal(0, 0.5, n)  # a four-quadrant plant: Q independent of P
    h = np.column_stack([dp_load, dp_pv, tan_phi * dp_load + rng.normal(0, 0.01, n), dq_pv])
    kp = np.array([[1.0e-3, 2.0e-3]])
    kq = np.array([[0.4e-3, 0.6e-3]])
    layout = FeatureLayout(output_buses=("X",), p_buses=("L", "PV"), q_buses=("L", "PV"))
    x = layout.join(kp, kq)
    g = h @ x + rng.normal(0, 1e-4, (n, 1))
    ls = least_squares(h, g)
    pairs = collinear_injections(ls.covariance, layout)
    assert [p.wrt_bus for p in pairs] == ["L"]
    assert abs(pairs[0].correlation) > 0.95
    assert abs(pairs[0].q_weight - tan_phi) < 0.02
    value, width = combination_estimates(
        ls.coef, ls.covariance, ls.noise_variance, pairs, confidence=0.99
    )
    true = kp[0, 0] + pairs[0].q_weight * kq[0, 0]
    assert abs(value[0, 0] - true) <= width[0, 0]
    # the combination is pinned down far better than Kp alone
    kp_width = 2.5758 * np.sqrt(ls.covariance[0, 0] * ls.noise_variance[0])
    assert width[0, 0] < 0.2 * kp_width


def test_combination_model_error_adds_each_coefficients_relative_error() -> None:
    layout = FeatureLayout(output_buses=("X", "Y"), p_buses=("L",), q_buses=("L",))
    pairs = collinear_injections(np.array([[1.0, -0.999], [-0.999, 1.0]]), layout)
    assert len(pairs) == 1
    t = pairs[0].q_weight
    coef = np.array([[2.0e-3, -1.0e-3], [0.5e-3, 0.25e-3]])  # rows: Kp[L], Kq[L]
    zero_cov = np.zeros((2, 2))
    _, plain = combination_estimates(coef, zero_cov, np.ones(2), pairs, confidence=0.99)
    np.testing.assert_array_equal(plain, 0.0)
    value, width = combination_estimates(
        coef, zero_cov, np.ones(2), pairs, confidence=0.99, model_error=0.1
    )
    np.testing.assert_allclose(value[0], coef[0] + t * coef[1])
    expected = 2.5758293035489 * 0.1 * np.hypot(coef[0], t * coef[1])
    np.testing.assert_allclose(width[0], expected, rtol=1e-12)
    # with a covariance too, the two add in quadrature
    cov = np.array([[4e-8, 0.0], [0.0, 1e-8]])
    _, both = combination_estimates(coef, cov, np.ones(2), pairs, confidence=0.99, model_error=0.1)
    stat = 2.5758293035489 * np.sqrt(cov[0, 0] + t**2 * cov[1, 1])
    np.testing.assert_allclose(both[0], np.hypot(stat, expected), rtol=1e-12)


@pytest.mark.parametrize("bad", [-0.1, 1.0, float("nan")])
def test_combination_model_error_out_of_range_is_a_config_error(bad: float) -> None:
    layout = FeatureLayout(output_buses=("X",), p_buses=("L",), q_buses=("L",))
    pairs = collinear_injections(np.array([[1.0, -0.999], [-0.999, 1.0]]), layout)
    with pytest.raises(ConfigError, match="model_error"):
        combination_estimates(
            np.ones((2, 1)), np.eye(2), np.ones(1), pairs, confidence=0.99, model_error=bad
        )


def test_sign_bounded_reports_the_segment_the_combination_and_the_signs_allow():
    """Kp + t·Kq ≤ c⁺ with Kp, Kq ≥ 0: Kp in [0, c⁺], Kq in [0, c⁺/t], as midpoint ± half."""
    from voltsense.estimation.identifiability import CollinearPair, sign_bounded

    t = 0.331
    pairs = (CollinearPair("L", 0, 2, -0.99, t), CollinearPair("C", 1, 3, -0.99, -0.5))
    # features: p_L, p_C, q_L, q_C; outputs: two buses. The estimator's own separate values
    # for L are off in the unexcited direction (Kq of the wrong sign), as on the default day.
    coef = np.array([[0.215, 0.3], [0.1, 0.1], [-0.198, 0.05], [0.2, 0.2]])
    hw = np.full_like(coef, 0.15)
    combo = np.array([[0.150, -0.05], [0.0, 0.0]])
    combo_hw = np.array([[0.02, 0.01], [0.01, 0.01]])
    x, w, conflicts = sign_bounded(coef, hw, combo, combo_hw, pairs)
    upper = 0.170
    assert x[0, 0] == pytest.approx(upper / 2) and w[0, 0] == pytest.approx(upper / 2)
    assert x[2, 0] == pytest.approx(upper / (2 * t)) and w[2, 0] == pytest.approx(upper / (2 * t))
    # the interval holds every (Kp, Kq) >= 0 on the combination's band, e.g. the truth
    kp_true, kq_true = 0.117, 0.051
    assert abs(x[0, 0] - kp_true) <= w[0, 0] and abs(x[2, 0] - kq_true) <= w[2, 0]
    # the second output: the combination's interval lies below zero, against the signs
    assert conflicts == 1
    assert x[0, 1] == coef[0, 1] and w[2, 1] == hw[2, 1]
    # a pair with t <= 0 (a capacitive load) is not bounded: its segment would be unbounded
    assert np.array_equal(x[[1, 3]], coef[[1, 3]]) and np.array_equal(w[[1, 3]], hw[[1, 3]])
    assert np.array_equal(coef[0], [0.215, 0.3])  # the inputs are not modified
    with pytest.raises(InputDataError, match="sign_bounded"):
        sign_bounded(coef, hw[:2], combo, combo_hw, pairs)
