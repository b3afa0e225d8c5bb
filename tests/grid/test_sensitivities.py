"""Model-based coefficients against central finite differences of the power flow."""

from __future__ import annotations

import numpy as np
import pytest

from voltsense.networks import cigre_lv_residential, desl_microgrid

H_KW = 1e-3


def _finite_differences(network, p, q, vm0):
    n = network.n_bus
    kp = np.zeros((n, n))
    kq = np.zeros((n, n))
    for j in range(1, n):
        for target, array in ((kp, p), (kq, q)):
            up = array.copy()
            down = array.copy()
            up[j] += H_KW
            down[j] -= H_KW
            if array is p:
                v_up = network.power_flow(up, q, vm_slack_pu=vm0, tolerance_pu=1e-14).vm_pu
                v_dn = network.power_flow(down, q, vm_slack_pu=vm0, tolerance_pu=1e-14).vm_pu
            else:
                v_up = network.power_flow(p, up, vm_slack_pu=vm0, tolerance_pu=1e-14).vm_pu
                v_dn = network.power_flow(p, down, vm_slack_pu=vm0, tolerance_pu=1e-14).vm_pu
            target[:, j] = (v_up - v_dn) / (2 * H_KW)
    v0_up = network.power_flow(p, q, vm_slack_pu=vm0 + 1e-6, tolerance_pu=1e-14).vm_pu
    v0_dn = network.power_flow(p, q, vm_slack_pu=vm0 - 1e-6, tolerance_pu=1e-14).vm_pu
    return kp, kq, (v0_up - v0_dn) / 2e-6


@pytest.mark.parametrize("build", [desl_microgrid, cigre_lv_residential])
def test_sensitivities_match_finite_differences(build):
    network = build()
    rng = np.random.default_rng(3)
    p = network.p_kw + rng.uniform(-25, 25, network.n_bus)
    q = network.q_kvar + rng.uniform(-8, 8, network.n_bus)
    vm0 = 1.02
    result = network.power_flow(p, q, vm_slack_pu=vm0, tolerance_pu=1e-14)
    sens = network.sensitivities(result)
    kp_fd, kq_fd, kv0_fd = _finite_differences(network, p, q, vm0)
    for analytic, numeric in ((sens.kp_pu_per_kw, kp_fd), (sens.kq_pu_per_kvar, kq_fd)):
        scale = np.max(np.abs(numeric))
        assert np.max(np.abs(analytic - numeric)) / scale <= 1e-5
        big = np.abs(numeric) > 1e-3 * scale
        assert np.max(np.abs(analytic[big] - numeric[big]) / np.abs(numeric[big])) <= 1e-5
    np.testing.assert_allclose(sens.kv0_pu_per_pu, kv0_fd, rtol=1e-5)
    assert np.all(sens.kp_pu_per_kw[0] == 0) and np.all(sens.kp_pu_per_kw[:, 0] == 0)


def test_batched_sensitivities_match_single_and_have_physical_signs():
    network = desl_microgrid()
    rng = np.random.default_rng(4)
    p = rng.uniform(-15, 15, (5, network.n_bus))
    q = rng.uniform(-5, 5, (5, network.n_bus))
    batch = network.sensitivities(network.power_flow(p, q))
    assert batch.kp_pu_per_kw.shape == (5, 14, 14)
    for t in range(5):
        one = network.sensitivities(network.power_flow(p[t], q[t]))
        np.testing.assert_allclose(one.kp_pu_per_kw, batch.kp_pu_per_kw[t], rtol=1e-12, atol=1e-18)
    # Injecting active power raises every voltage of a resistive LV feeder.
    assert np.all(batch.kp_pu_per_kw[:, 1:, 1:] > 0)
    # The farthest bus reacts most to its own injection: Kp[B11,B11] > Kp[B11,B03].
    i11, i03 = network.index("B11"), network.index("B03")
    assert np.all(batch.kp_pu_per_kw[:, i11, i11] > batch.kp_pu_per_kw[:, i11, i03])
