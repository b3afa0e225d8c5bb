"""Probing tells apart two plants the controller moves together (issue 9).

Seen on a closed-loop day (seed 16, clear sky, slack 1.02 pu): in the afternoon the two PV
plants ramp down together under the clear sky and the controller curtails them together, so
PV2's power regressor correlated with PV1's at 0.89. Its own coefficient was then learnt in
a direction excited mostly by the sensors' noise: Kp[B09,B09] drifted from 0.46 to 0.77
pu/MW against a true 0.46, far outside its interval. Independent probes of each plant
(``control.probe_share``) keep that direction excited.
"""

from __future__ import annotations

import numpy as np

from voltsense.estimation import build_regressors
from voltsense.estimation.defaults import DEFAULTS
from voltsense.estimation.two_stage import seed_from_previous_period

K = np.array([0.3e-3, 0.5e-3])  # pu/kW: the output's coefficients of plant 1 and plant 2
N, N_SEED, PERIOD = 40_000, 8_000, 30


def _day(probe_share: float, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """True powers of the two plants [kW]: independent steps in the seed; after it, common
    steps every period in a fixed ratio (one controller, one voltage), plus probes."""
    p = np.zeros((N, 2))
    for start in range(PERIOD, N, PERIOD):
        if start < N_SEED:
            p[start:] += rng.normal(0.0, 1.0, 2)
        else:
            p[start:] += rng.normal(0.0, 1.0) * np.array([1.0, 0.8])
    p += np.array([15.0, 12.0])
    for start in range(N_SEED, N - PERIOD, PERIOD):
        for j in range(2):
            if rng.random() < probe_share:
                p[start : start + PERIOD, j] -= 0.05 * 20.0  # 5 % of a 20-kW forecast MPP
    return p, p @ K


def _estimate(probe_share: float) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(5)
    p, v = _day(probe_share, rng)
    p_meas = p + rng.normal(0.0, 0.025, p.shape)  # class 0.5 on 15 kW: σ ≈ 0.025 kW
    v_meas = 1.0 + v + rng.normal(0.0, 1e-4, N)
    reg = build_regressors(
        v_meas[:, None],
        p_meas,
        np.zeros((N, 0)),
        slack_regressor=False,
        deadband_rel=DEFAULTS.deadband_rel,
        deadband_kw=DEFAULTS.deadband_kw,
    )
    cut = int(np.searchsorted(reg.index, N_SEED))
    est = seed_from_previous_period(
        reg.H[:cut],
        reg.Gamma[:cut],
        tau_min=DEFAULTS.tau_min,
        tau_max=DEFAULTS.tau_max,
        drift=DEFAULTS.drift,
    ).estimator
    est.update(reg.H[cut:], reg.Gamma[cut:], contiguous=reg.contiguous[cut:])
    return est.coef[:, 0], est.half_width(0.99)[:, 0]


def test_plants_moved_together_drift_apart_without_probes_and_stay_with_them() -> None:
    coef, hw = _estimate(0.0)
    err = np.abs(coef - K)
    assert err[1] > 0.3 * K[1] and err[1] > 2 * hw[1]  # far outside its interval
    coef, hw = _estimate(DEFAULTS.probe_share)
    err = np.abs(coef - K)
    assert np.all(err < 0.1 * K) and np.all(err < hw)
