"""Closed-loop identification: a setpoint computed from a noisy sample correlates the actuation
with that sample's noise; bridging the sample removes the bias (docs/estimation.md)."""

from __future__ import annotations

import numpy as np

from voltsense.estimation import build_regressors, least_squares


def _closed_loop(seed: int, n_cycles: int = 4000, period: int = 10):
    """``v = K p + noise``; every ``period`` s a controller steers v towards 1.0 pu from the
    last noisy sample (a proportional step), and the setpoint takes effect a second later."""
    rng = np.random.default_rng(seed)
    k, sigma = 2e-3, 5e-4  # [pu/kW], [pu]
    n = n_cycles * period
    p = np.empty(n)
    v_meas = np.empty(n)
    control = np.zeros(n, dtype=bool)
    p_now = 10.0
    for c in range(n_cycles):
        for t in range(c * period, (c + 1) * period):
            p[t] = p_now
            v_meas[t] = 0.98 + k * p_now + sigma * rng.normal()
        last = (c + 1) * period - 1
        control[last] = True
        # the decision uses v_meas[last]; a random disturbance keeps the loop excited
        p_now = p_now - 0.5 * (v_meas[last] - 1.0) / k + rng.normal(0.0, 0.3)
    return k, v_meas, p, control


def _slope(v, p, bridge):
    reg = build_regressors(
        v[:, None], p[:, None], np.zeros((p.size, 0)), slack_regressor=False, bridge=bridge
    )
    return float(least_squares(reg.H, reg.Gamma).coef[0, 0]), reg


def test_closed_loop_bias_appears_with_plain_differences_and_vanishes_when_bridged():
    k, v, p, control = _closed_loop(seed=3)
    plain, _ = _slope(v, p, None)
    bridged, reg = _slope(v, p, control)
    assert plain > 1.15 * k  # the controller's steps carry the noise of the sample it used
    assert abs(bridged / k - 1.0) < 0.05
    # bridged pairs span two seconds and continue the chain
    assert reg.n_bridged == int(control.sum())
    assert np.all(reg.index - reg.start_index <= 2)
    assert reg.contiguous[1:].all()
