"""Bad inputs and non-converging snapshots."""

from __future__ import annotations

import numpy as np
import pytest

from voltsense import InputDataError, PowerFlowDivergence
from voltsense.networks import desl_microgrid


@pytest.fixture(scope="module")
def network():
    return desl_microgrid()


def test_nan_positions_are_named(network):
    p = np.zeros((4, network.n_bus))
    p[2, 5] = np.nan
    p[3, 1] = np.inf
    with pytest.raises(
        InputDataError, match=r"p_kw has NaN or infinite entries at \(2, 5\), \(3, 1\)"
    ):
        network.power_flow(p, np.zeros_like(p))


def test_wrong_shapes_are_refused(network):
    with pytest.raises(InputDataError, match="n_bus=14"):
        network.power_flow(np.zeros(13), np.zeros(13))
    with pytest.raises(InputDataError, match="same shape"):
        network.power_flow(np.zeros((2, 14)), np.zeros((3, 14)))
    with pytest.raises(InputDataError, match="vm_slack_pu"):
        network.power_flow(np.zeros((2, 14)), np.zeros((2, 14)), vm_slack_pu=np.ones(3))
    with pytest.raises(InputDataError, match="vm_slack_pu"):
        network.power_flow(np.zeros(14), np.zeros(14), vm_slack_pu=-1.0)


def test_unknown_keyword_is_rejected(network):
    with pytest.raises(TypeError, match="vm_slack"):
        network.power_flow(np.zeros(14), np.zeros(14), vm_slack=1.0)


def test_collapse_is_flagged_per_snapshot_and_strict_raises(network):
    p = np.zeros((3, network.n_bus))
    p[1, network.index("B11")] = -5000.0  # 5 MW at the end of a 44 A cable: no solution
    result = network.power_flow(p, np.zeros_like(p))
    np.testing.assert_array_equal(result.converged, [True, False, True])
    assert np.isnan(result.vm_pu[1]).all()
    assert np.isfinite(result.vm_pu[[0, 2]]).all()
    with pytest.raises(PowerFlowDivergence) as info:
        network.power_flow(p, np.zeros_like(p), strict=True)
    assert info.value.snapshots == [1]
    sens = network.sensitivities(result)
    assert np.isnan(sens.kp_pu_per_kw[1]).all() and np.isfinite(sens.kp_pu_per_kw[0]).all()


def test_newton_finishes_what_the_fixed_point_cannot(network):
    # 125 kW at B11 is close to the nose of the PV curve (about 136 kW for this path): the
    # fixed point needs ~40 iterations. Capped at 5, Newton-Raphson must take over and agree.
    p = np.zeros(network.n_bus)
    p[network.index("B11")] = -125.0
    reference = network.power_flow(p, np.zeros_like(p))
    assert reference.converged and reference.iterations > 30
    result = network.power_flow(p, np.zeros_like(p), max_iterations=5)
    assert result.converged
    assert result.max_mismatch_kva < 1e-6
    np.testing.assert_allclose(result.vm_pu, reference.vm_pu, atol=1e-9)
