"""Line currents and loading from solved voltages against pandapower's ``res_line``."""

from __future__ import annotations

import numpy as np
import pandapower as pp
import pandas as pd
import pytest

from voltsense.errors import ConfigError
from voltsense.grid import Network
from voltsense.grid.library import cigre_lv_residential_pandapower, desl_pandapower
from voltsense.grid.loading import SUMMARY_COLUMNS, LineModel, line_loading_summary


def _solved(net):  # pandapower's own solution, mapped onto the voltsense bus order
    pp.runpp(net, calculate_voltage_angles=True, tolerance_mva=1e-10)
    network = Network.from_pandapower(net)
    order = {pos: pp_bus for pp_bus, pos in network.pandapower_bus.items()}
    buses = [order[k] for k in range(network.n_bus)]
    vm = net.res_bus.loc[buses, "vm_pu"].to_numpy()[None, :]
    va = net.res_bus.loc[buses, "va_degree"].to_numpy()[None, :]
    return network, vm, va


@pytest.mark.parametrize("build", [desl_pandapower, cigre_lv_residential_pandapower])
def test_currents_and_loading_match_pandapower(build):
    net = build()
    net.line["df"] = 1.0
    # load the lines so that their currents say something
    if len(net.load):
        net.load["scaling"] = 3.0
    else:
        slack = set(net.ext_grid.bus)
        for bus in net.bus.index:
            if bus not in slack:
                pp.create_load(net, bus, p_mw=0.008, q_mvar=0.003)
    network, vm, va = _solved(net)
    model = LineModel(network.lines, network.bus_names, network.vn_kv)
    i_f, i_t = model.currents_a(vm, va)
    lines = net.line[net.line.in_service.astype(bool)]
    res = net.res_line.loc[lines.index]
    assert res["loading_percent"].max() > 10.0  # a case that says something
    np.testing.assert_allclose(i_f[0], res["i_from_ka"].to_numpy() * 1e3, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(i_t[0], res["i_to_ka"].to_numpy() * 1e3, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(
        model.loading_percent(vm, va)[0],
        res["loading_percent"].to_numpy(),
        rtol=1e-6,
    )


def test_summary_sorts_counts_and_skips_nan():
    lines = pd.DataFrame(
        {
            "name": ["a", "b"],
            "from_bus": ["S", "S"],
            "to_bus": ["X", "Y"],
            "r_ohm": [0.1, 0.1],
            "x_ohm": [0.01, 0.01],
            "b_s": [0.0, 0.0],
            "max_i_a": [100.0, np.nan],
        }
    )
    model = LineModel(lines, ["S", "X", "Y"], [0.4, 0.4, 0.4])
    index = pd.date_range("2022-07-18", periods=4, freq="s", tz="UTC")
    loading = np.array([[50.0, np.nan], [120.0, np.nan], [np.nan, np.nan], [101.0, np.nan]])
    frame = line_loading_summary(model, loading, index)
    assert tuple(frame.columns) == SUMMARY_COLUMNS
    assert list(frame["line"]) == ["a", "b"]
    assert frame.loc[0, "max_loading_percent"] == 120.0
    assert frame.loc[0, "seconds_over_100"] == 2
    assert frame.loc[0, "mean_loading_percent"] == pytest.approx((50 + 120 + 101) / 3)
    assert frame.loc[0, "time_of_max"] == index[1]
    assert np.isnan(frame.loc[1, "max_loading_percent"]) and pd.isna(frame.loc[1, "time_of_max"])
    # no ampacity: NaN loading, whatever the current
    assert np.isnan(model.loading_percent(np.ones((1, 3)), np.zeros((1, 3)))[0, 1])


def test_unknown_bus_is_named():
    lines = pd.DataFrame(
        {
            "name": ["a"],
            "from_bus": ["S"],
            "to_bus": ["Q"],
            "r_ohm": [1.0],
            "x_ohm": [0.0],
            "b_s": [0.0],
            "max_i_a": [1.0],
        }
    )
    with pytest.raises(ConfigError, match="Q"):
        LineModel(lines, ["S", "X"], [0.4, 0.4])
