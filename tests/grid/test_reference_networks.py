"""Power flow against pandapower's runpp on built-in and third-party pandapower networks."""

from __future__ import annotations

import warnings

import numpy as np
import pandapower.networks as pn
import pytest

from tests.grid.helpers import pandapower_reference
from voltsense.grid.network import Network
from voltsense.networks import (
    cigre_lv_residential,
    cigre_lv_residential_pandapower,
    desl_microgrid,
    desl_pandapower,
)

TOL_VM = 1e-8
TOL_VA = 1e-6  # degrees


@pytest.mark.parametrize(
    ("build", "build_pp", "scale_kw"),
    [
        (desl_microgrid, desl_pandapower, 30.0),
        (cigre_lv_residential, cigre_lv_residential_pandapower, 40.0),
    ],
)
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_builtin_networks_match_runpp(build, build_pp, scale_kw, seed):
    network = build()
    rng = np.random.default_rng(seed)
    p = rng.uniform(-scale_kw, scale_kw, network.n_bus)
    q = rng.uniform(-scale_kw / 3, scale_kw / 3, network.n_bus)
    vm_slack = rng.uniform(0.97, 1.03)
    vm_ref, va_ref = pandapower_reference(build_pp(), network, p, q, vm_slack)
    result = network.power_flow(p + network.p_kw, q + network.q_kvar, vm_slack_pu=vm_slack)
    assert result.converged
    assert np.max(np.abs(result.vm_pu - vm_ref)) <= TOL_VM
    assert np.max(np.abs(result.va_degree - va_ref)) <= TOL_VA


def _kerber():
    return pn.create_kerber_dorfnetz()


def _cigre_mv_with_open_switches():
    return pn.create_cigre_network_mv(with_der="pv_wind")


def _cigre_mv_tapped():
    net = pn.create_cigre_network_mv(with_der=False)
    net.trafo["tap_changer_type"] = "Ratio"
    net.trafo["tap_side"] = "hv"
    net.trafo["tap_neutral"] = 0
    net.trafo["tap_step_percent"] = 2.5
    net.trafo["tap_step_degree"] = 0.0
    net.trafo.loc[0, "tap_pos"] = 2
    net.trafo.loc[1, "tap_pos"] = -3
    net.trafo["pfe_kw"] = 12.0
    net.trafo["i0_percent"] = 0.3
    return net


def _lv_phase_shifter():
    net = pn.create_synthetic_voltage_control_lv_network()
    net.trafo["tap_changer_type"] = "Ideal"
    net.trafo["tap_side"] = "lv"
    net.trafo["tap_neutral"] = 0
    net.trafo["tap_step_percent"] = np.nan
    net.trafo["tap_step_degree"] = 1.5
    net.trafo["tap_pos"] = 3
    net.trafo["shift_degree"] = 150.0
    return net


def _case33bw_with_shunt_and_oos():
    import pandapower as pp

    net = pn.case33bw()
    pp.create_shunt(net, bus=17, q_mvar=-0.2, p_mw=0.01)
    net.line.loc[5, "in_service"] = True
    net.load.loc[3, "in_service"] = False
    return net


@pytest.mark.parametrize(
    "make_net",
    [
        _kerber,
        _cigre_mv_with_open_switches,
        _cigre_mv_tapped,
        _lv_phase_shifter,
        _case33bw_with_shunt_and_oos,
        pn.four_loads_with_branches_out,
        pn.panda_four_load_branch,
    ],
)
def test_third_party_networks_match_runpp(make_net):
    net = make_net()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        network = Network.from_pandapower(net)
    vm_ref, va_ref = pandapower_reference(
        net,
        network,
        np.zeros(network.n_bus),
        np.zeros(network.n_bus),
        float(net.ext_grid.vm_pu.iloc[0]),
    )
    result = network.power_flow(network.p_kw, network.q_kvar)
    assert result.converged
    assert np.max(np.abs(result.vm_pu - vm_ref)) <= TOL_VM
    assert np.max(np.abs(result.va_degree - va_ref)) <= TOL_VA


def test_batch_equals_single_snapshots():
    network = desl_microgrid()
    rng = np.random.default_rng(5)
    p = rng.uniform(-20, 20, (7, network.n_bus))
    q = rng.uniform(-5, 5, (7, network.n_bus))
    vm0 = rng.uniform(0.98, 1.03, 7)
    batch = network.power_flow(p, q, vm_slack_pu=vm0)
    assert batch.vm_pu.shape == (7, network.n_bus)
    for t in range(7):
        one = network.power_flow(p[t], q[t], vm_slack_pu=vm0[t])
        np.testing.assert_allclose(one.vm_pu, batch.vm_pu[t], atol=1e-12)
        np.testing.assert_allclose(one.va_degree, batch.va_degree[t], atol=1e-10)


def test_power_balance_and_physics_check():
    network = desl_microgrid()
    rng = np.random.default_rng(9)
    p = rng.uniform(-20, 20, (50, network.n_bus))
    q = rng.uniform(-5, 5, (50, network.n_bus))
    result = network.power_flow(p, q)
    # Losses are the sum of all injections (slack included) and are never negative.
    assert np.all(result.losses_kw > 0)
    assert np.all(result.max_mismatch_kva < 1e-6)
    # The input injections of non-slack buses are returned unchanged.
    np.testing.assert_array_equal(result.p_kw[:, 1:], p[:, 1:])
