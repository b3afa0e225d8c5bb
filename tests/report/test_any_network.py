"""The report on a network that is not DESL: 121 buses, the net's own loads, two plants."""

from __future__ import annotations

from pathlib import Path

import pandapower as pp
import pytest

from voltsense.grid.catalog import load_network
from voltsense.report.figures import MAX_LABELLED_BUSES, report_coefficients
from voltsense.report.html import HEADERS
from voltsense.scenario.new import feeder_ends, new_scenario
from voltsense.simulation.engine import prepare, simulate

WINDOW = ["time.start_s=43200", "time.duration_s=600"]


def _feeder(path: Path) -> Path:
    """A 0.4 kV substation bus with four radial feeders of 30 buses, 3 kW load on each."""
    net = pp.create_empty_network(name="feeder121", sn_mva=1.0)
    mv = pp.create_bus(net, vn_kv=20.0, name="MV")
    lv = pp.create_bus(net, vn_kv=0.4, name="LV0")
    pp.create_ext_grid(net, bus=mv, vm_pu=1.03)
    pp.create_transformer(net, mv, lv, std_type="0.63 MVA 20/0.4 kV", name="T1")
    for f in range(4):
        prev = lv
        for k in range(1, 30 if f else 29):
            bus = pp.create_bus(net, vn_kv=0.4, name=f"F{f}-{k:02d}")
            pp.create_line(net, prev, bus, length_km=0.03, std_type="NAYY 4x150 SE")
            pp.create_load(net, bus, p_mw=0.003, q_mvar=0.001, name=f"L{f}-{k:02d}")
            prev = bus
    pp.to_json(net, str(path))
    return path


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory):
    folder = tmp_path_factory.mktemp("any-network")
    path = _feeder(folder / "feeder121.json")
    network = load_network(str(path))
    assert network.n_bus >= 100
    ends = feeder_ends(network)
    scenario = new_scenario(path, pv=[f"{ends[0]}=60:pq", f"{ends[1]}=50"], pmu=network.bus_names)
    result = simulate(prepare(scenario, overrides=WINDOW), "robust")
    return result, ends, folder


def test_the_plants_own_coefficients_are_reported(run) -> None:
    result, ends, folder = run
    names = report_coefficients(result)
    assert f"Kp[{ends[0]},{ends[0]}]" in names and f"Kp[{ends[1]},{ends[1]}]" in names
    assert f"Kq[{ends[0]},{ends[0]}]" in names  # the four-quadrant plant
    # the P-only plant's bus has a load whose Q moves: that Q is a regressor, so its Kq is
    # estimated and reported too (leaving it out biased the plant's Kp)
    assert f"Kq[{ends[1]},{ends[1]}]" in names
    files = {p.name for p in result.save(folder / "out", outputs="light")}
    assert "coefficients.png" in files
    html = (folder / "out" / "report.html").read_text()
    assert "Estimation (paper Table II form)" in html and f"Kp[{ends[0]},{ends[0]}]" in html
    assert "paper RMSE" not in html  # the paper's values only beside the paper's coefficients
    for raw in ("seconds_above_max", "violation_pu_s", "curtailed_kwh", "cycle_ms_p99"):
        assert f"<th>{raw}</th>" not in html and HEADERS[raw] in html
    assert "pu/MW" not in html


def test_the_voltage_legend_stays_short_with_121_buses(run) -> None:
    result, _, _ = run
    assert len(result.pmu_buses) > 100
    fig = result.plot_voltages()
    texts = [t.get_text() for t in fig.axes[0].get_legend().get_texts()]
    assert len(texts) <= MAX_LABELLED_BUSES // 2 + 2
    assert "with control (all buses)" in texts
    assert "local time (Europe/Zurich" in fig.axes[0].get_xlabel()
    assert result.plot_voltages(tz="UTC").axes[0].get_xlabel() == "time (UTC)"


def test_result_repr_and_summary_are_short(run) -> None:
    result, _, _ = run
    text = repr(result)
    assert len(text) < 300 and "feeder121" in text and "robust" in text
    summary = result.summary()
    assert summary.loc["curtailed_kwh", "without control"] == 0.0
    assert summary.loc["max_pu", "without control"] >= summary.loc["max_pu", "with control"]
    fig = result.plot_coefficients()
    assert len(fig.axes) == len(report_coefficients(result))
