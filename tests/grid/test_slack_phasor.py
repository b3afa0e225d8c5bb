"""The slack phasor without the exponential at a zero angle (issue 13) is the same number."""

from __future__ import annotations

import numpy as np

from voltsense.grid.powerflow import solve_batch
from voltsense.networks import desl_microgrid


def test_zero_angle_phasor_equals_the_exponential_form() -> None:
    vm0 = np.random.default_rng(0).uniform(0.9, 1.1, 1000)
    exp_form = np.asarray(vm0 * np.exp(1j * np.deg2rad(0.0)), complex)
    assert vm0.astype(complex).tobytes() == exp_form.tobytes()


def test_a_small_angle_takes_the_exponential_and_rotates_every_bus() -> None:
    net = desl_microgrid()
    p = np.zeros((3, net.n_bus))
    p[:, 5] = -20.0
    kwargs = {"vm_slack_pu": 1.0, "s_base_mva": net.s_base_mva}
    flat = solve_batch(net.ybus, net._factorised(), p, p * 0.1, va_slack_degree=0.0, **kwargs)
    turned = solve_batch(net.ybus, net._factorised(), p, p * 0.1, va_slack_degree=5.0, **kwargs)
    np.testing.assert_allclose(turned.vm_pu, flat.vm_pu, atol=1e-12)
    np.testing.assert_allclose(turned.va_degree, flat.va_degree + 5.0, atol=1e-9)
