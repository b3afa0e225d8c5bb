"""Injections decoupled from the voltage-transducer noise: the cancellation, the way back to
powers, and the model error on the power-basis intervals."""

from __future__ import annotations

import numpy as np
import pytest

from voltsense.estimation import FeatureLayout
from voltsense.estimation.decoupling import decoupling_for
from voltsense.estimation.intervals import z_score
from voltsense.estimation.pipeline import measurement_regressors

KP_PU_PER_KW = 0.5e-3


def _plant_held_still(seed: int) -> tuple[np.ndarray, np.ndarray, float]:
    """A plant near 20 kW, probed 3 kW down for 30 s every 10 min, seen by one PMU.

    The PMU computes P from its own voltage phasor: ``p_meas = p (1 + ε_V + ε_I)`` and
    ``|v|_meas = |v| (1 + ε_V)`` (class 0.2 / 0.5 white noise), so ``ε_V`` is in both the
    output and the regressor.
    """
    rng = np.random.default_rng(seed)
    n = 20_000
    p = 20.0 + np.linspace(0.0, 2.0, n)
    p[(np.arange(n) % 600) < 30] -= 3.0
    v = 1.02 + KP_PU_PER_KW * p + np.cumsum(rng.normal(0.0, 2e-5, n))
    eps_v = rng.normal(0.0, 4.7e-4, n)
    eps_i = rng.normal(0.0, 1.2e-3, n)
    return v * (1 + eps_v), p * (1 + eps_v + eps_i), float(np.mean(p) / np.mean(v))


def _fit_kp(vm: np.ndarray, p_kw: np.ndarray, level_iota: float, decouple: bool) -> float:
    """Batch LS of the defaults' regressors, mapped back to powers [pu/kW]."""
    n = len(vm)
    reg, dec, _ = measurement_regressors(
        vm[:, None],
        p_kw[:, None],
        np.zeros((n, 0)),
        output_buses=["A"],
        injection_buses=["A"],
        q_buses=[],
        slack_bus=None,
        vm_slack_pu=None,
        timestamps=np.arange(n, dtype=float),
        max_step_s=1.5,
        decouple=decouple,
    )
    assert dec.active is decouple
    x = np.linalg.lstsq(reg.H, reg.Gamma, rcond=None)[0]
    coef, _, _ = dec.to_power(
        x,
        np.linalg.inv(reg.H.T @ reg.H),
        np.ones(1),
        level_iota=np.array([level_iota]),
        vm_level_pu=np.array([np.mean(vm)]),
        confidence=0.99,
    )
    return float(coef[0, 0])


def test_decoupling_removes_the_shared_voltage_noise_bias() -> None:
    """On a plant that hardly moves, the power basis puts the shared noise into Kp (1.3-1.5x
    its true value here); divided by the bus voltage, the estimate is near the truth."""
    power, decoupled = [], []
    for seed in range(8):
        vm, p, level = _plant_held_still(seed)
        power.append(_fit_kp(vm, p, level, decouple=False) / KP_PU_PER_KW)
        decoupled.append(_fit_kp(vm, p, level, decouple=True) / KP_PU_PER_KW)
    assert np.median(power) > 1.25
    assert 0.9 < np.median(decoupled) < 1.1
    assert all(abs(d - 1) < abs(w - 1) for d, w in zip(decoupled, power, strict=True))


def test_to_power_inverts_the_decoupled_basis_exactly_to_first_order() -> None:
    """Rows made from known power coefficients through ``Δx_j = v_j Δι_j + ι_j Δv_o(j)``:
    the fit in the decoupled basis, mapped back, is those coefficients."""
    rng = np.random.default_rng(3)
    layout = FeatureLayout(
        output_buses=("A", "B", "C"), p_buses=("A", "B"), q_buses=("A",), slack_bus="S"
    )
    dec = decoupling_for(layout)
    assert dec.feature_output == (0, 1, 0, -1)
    x_true = rng.uniform(0.2e-3, 1.5e-3, (4, 3))  # features x outputs [pu/kW, pu/kvar, pu/pu]
    x_true[3] = rng.uniform(0.95, 1.05, 3)
    v = np.array([1.03, 1.035, 1.02])
    iota = np.array([20.0, 15.0, -4.0, 0.0]) / np.array([1.03, 1.035, 1.03, 1.0])
    # Δv = X^T Δx and Δx_j = v_o(j) Δι_j + ι_j Δv_o(j): solve for Δx and Δv given Δι
    n_rows = 200
    d_iota = rng.normal(0.0, 1.0, (n_rows, 4))
    fo = np.array(dec.feature_output)
    m = np.zeros((4, 4))  # Δx = d + M Δx with M = diag(ι) S X^T, S picks the feature's output
    sel = np.zeros((4, 3))
    for j, o in enumerate(fo):
        if o >= 0:
            sel[j, o] = 1.0
    scale = np.where(fo >= 0, v[np.maximum(fo, 0)], 1.0)
    m = (iota * (fo >= 0))[:, None] * (sel @ x_true.T)
    dx = np.linalg.solve(np.eye(4) - m, (scale * d_iota).T).T
    dv = dx @ x_true
    x_iota = np.linalg.lstsq(d_iota, dv, rcond=None)[0]
    coef, hw, cov = dec.to_power(
        x_iota, np.eye(4), np.ones(3), level_iota=iota, vm_level_pu=v, confidence=0.99
    )
    np.testing.assert_allclose(coef, x_true, rtol=1e-10)
    assert hw.shape == (4, 3) and np.all(hw > 0)
    np.testing.assert_allclose(cov, cov.T)


@pytest.mark.parametrize("eps", [0.0, 0.03])
def test_to_power_adds_the_model_error_in_quadrature(eps: float) -> None:
    """The decoupled readout's half-widths carry the same model error as the estimator's own
    ``half_width``: ``z·sqrt(σ² c_jj + (ε X_ij)²)`` on the power-basis coefficient."""
    layout = FeatureLayout(output_buses=("A",), p_buses=("A",), q_buses=(), slack_bus=None)
    dec = decoupling_for(layout)
    x_iota = np.array([[0.8e-3]])
    cov_iota = np.array([[4e-3]])
    s2 = np.array([1e-8])
    coef, hw, cov = dec.to_power(
        x_iota,
        cov_iota,
        s2,
        level_iota=np.array([19.4]),
        vm_level_pu=np.array([1.03]),
        confidence=0.99,
        model_error=eps,
    )
    z = z_score(0.99)
    expected = z * np.sqrt(cov[0, 0] * s2[0] + (eps * coef[0, 0]) ** 2)
    np.testing.assert_allclose(hw[0, 0], expected, rtol=1e-12)
