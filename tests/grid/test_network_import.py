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
