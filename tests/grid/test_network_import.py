"""Importing pandapower networks: names, fusion, and refusal of what is not supported."""

from __future__ import annotations

import pickle

import numpy as np
import pandapower as pp
import pandapower.networks as pn
import pytest

from voltsense import ConfigError
from voltsense.grid.network import Network
from voltsense.networks import cigre_lv_residential, desl_microgrid


def test_desl_bus_names_and_line_table():
    network = desl_microgrid()
    assert network.bus_names == tuple(f"B{k:02d}" for k in range(1, 15))
    assert network.slack == "B01"
    lines = network.lines.set_index("name")
    assert len(lines) == 13
    row = lines.loc["B10-B11"]
    assert row.r_ohm == pytest.approx(0.099)
    assert row.x_ohm == pytest.approx(0.00424115)
    assert row.b_s == pytest.approx(1.414e-6)
    assert row.max_i_a == pytest.approx(44.0)
    assert np.all(network.vn_kv == 0.4)


def test_cigre_residential_fuses_mv_buses_and_keeps_names():
    network = cigre_lv_residential()
    assert network.bus_names[0] == "Bus 0"
    assert "Bus R0" not in network.bus_names  # fused with Bus 0 by the closed switch S1
    assert network.bus_names[1:] == tuple(f"Bus R{k}" for k in range(1, 19))
    assert not any(name.startswith(("Bus I", "Bus C")) for name in network.bus_names)


def test_duplicate_names_fall_back_to_indices():
    net = pn.panda_four_load_branch()
    net.bus["name"] = "same"
    network = Network.from_pandapower(net)
    assert network.bus_names[0] == str(int(net.ext_grid.bus.iloc[0]))
    assert len(set(network.bus_names)) == network.n_bus


def test_unsupported_elements_are_all_listed():
    with pytest.raises(ConfigError) as info:
        Network.from_pandapower(pn.example_multivoltage())
    message = str(info.value)
    for kind in ("gen", "trafo3w", "impedance", "xward"):
        assert f"element type {kind!r}" in message
    assert len(info.value.problems) >= 5


def test_several_slacks_refused():
    net = pn.panda_four_load_branch()
    pp.create_ext_grid(net, bus=3)
    with pytest.raises(ConfigError, match="exactly one in-service ext_grid"):
        Network.from_pandapower(net)


def test_open_bus_switch_isolating_buses_refused():
    net = pn.panda_four_load_branch()
    # Split bus 3 off through an open bus-bus switch and reroute its line to the new bus.
    new = pp.create_bus(net, vn_kv=0.4, name="island")
    line = net.line.index[net.line.to_bus == 5][0]
    net.line.loc[line, "to_bus"] = new
    pp.create_switch(net, bus=5, element=new, et="b", closed=False)
    with pytest.raises(ConfigError, match="not connected to the slack") as info:
        Network.from_pandapower(net)
    # The old end bus now hangs behind the open switch; the new bus carries the line.
    assert str(net.bus.at[5, "name"]) in str(info.value)


def test_voltage_dependent_load_refused():
    net = pn.panda_four_load_branch()
    net.load.loc[0, "const_z_p_percent"] = 50.0
    with pytest.raises(ConfigError, match="voltage-dependent load"):
        Network.from_pandapower(net)


def test_out_of_service_unsupported_element_is_skipped():
    net = pn.panda_four_load_branch()
    pp.create_gen(net, bus=3, p_mw=0.01, vm_pu=1.0, in_service=False)
    Network.from_pandapower(net)  # no error: the generator is out of service


def test_index_names_unknown_buses():
    network = desl_microgrid()
    assert network.index("B09") == 8
    np.testing.assert_array_equal(network.index(["B11", "B03"]), [10, 2])
    with pytest.raises(ConfigError, match="unknown bus 'B99'"):
        network.index(["B99"])


def test_network_pickles_without_its_factorisation():
    network = desl_microgrid()
    p = np.zeros(network.n_bus)
    before = network.power_flow(p, p)
    clone = pickle.loads(pickle.dumps(network))
    after = clone.power_flow(p, p)
    np.testing.assert_array_equal(before.vm_pu, after.vm_pu)


def test_the_nets_own_elements_with_scaling_names_and_fused_buses():
    """injection_elements: generator sign, scaling, out-of-service left out, fused buses."""
    from voltsense.grid.catalog import network_source
    from voltsense.grid.from_pandapower import injection_elements

    net = pp.create_empty_network()
    b = [pp.create_bus(net, vn_kv=0.4, name=f"N{k}") for k in range(4)]
    pp.create_ext_grid(net, b[0])
    pp.create_line(net, b[0], b[1], 0.1, "NAYY 4x150 SE")
    pp.create_line(net, b[1], b[2], 0.1, "NAYY 4x150 SE")
    pp.create_switch(net, b[2], b[3], et="b", closed=True)  # N3 fused into N2
    pp.create_load(net, b[1], p_mw=0.01, q_mvar=0.002, scaling=0.5, name="L")
    pp.create_load(net, b[3], p_mw=0.004, name="L")  # duplicate name: falls back to the index
    pp.create_load(net, b[2], p_mw=0.5, name="off", in_service=False)
    pp.create_sgen(net, b[3], p_mw=0.02, sn_mva=0.025, type="PV", name="S", profile="PV3")
    pp.create_storage(net, b[1], p_mw=0.003, max_e_mwh=0.01, name="B")
    network = Network.from_pandapower(net)
    el = injection_elements(
        net, pandapower_bus=network.pandapower_bus, bus_names=network.bus_names
    ).set_index("name")
    assert list(el.index) == ["load 0", "load 1", "S", "B"]
    assert el.loc["load 0", "p_kw"] == pytest.approx(-5.0)
    assert el.loc["load 0", "q_kvar"] == pytest.approx(-1.0)
    assert el.loc["load 1", "bus"] == "N2"  # on the fused bus
    assert el.loc["S", "p_kw"] == pytest.approx(20.0) and el.loc["S", "sn_kva"] == 25.0
    assert el.loc["S", "profile"] == "PV3" and el.loc["S", "type"] == "PV"
    assert el.loc["B", "p_kw"] == pytest.approx(-3.0)
    # the per-bus sums are the network's own injections
    by_bus = el.groupby("bus")["p_kw"].sum()
    for bus, value in by_bus.items():
        assert network.p_kw[network.bus_names.index(bus)] == pytest.approx(value)
    assert not len(network_source("desl-microgrid").elements)
    cigre = network_source("cigre-lv-residential").elements
    assert set(cigre["table"]) == {"load"} and len(cigre) > 0
