"""docs/your-grid.md as a test: a SimBench grid, a new scenario, SimBench profiles, a report.

SimBench ``1-LV-rural1--0-sw`` saved as pandapower JSON; a scenario for it with two
controllable PV plants at feeder ends (``voltsense.scenario.new``); ``simulate --controller
all`` on a summer day with the net's SimBench profiles; then ``--outputs light``. A night
window keeps it short: the plants produce nothing, so the no-control voltages are those of
the net's own loads, which pandapower ``runpp`` solves independently.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from voltsense.cli.main import main
from voltsense.grid.catalog import load_network
from voltsense.scenario.new import feeder_ends, write_new_scenario

simbench = pytest.importorskip("simbench")
pp = pytest.importorskip("pandapower")

GRID = "1-LV-rural1--0-sw"
WINDOW = ["--set", "time.start_s=0", "--set", "time.duration_s=900"]
#: --outputs light of one run on the default day is 2.8-2.9 MB (docs/sweep.md).
LIGHT_LIMIT_BYTES = 3_000_000


@pytest.fixture(scope="module")
def grid(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    folder = tmp_path_factory.mktemp("your-grid")
    net = simbench.get_simbench_net(GRID)
    path = folder / "rural1.json"
    pp.to_json(net, str(path))
    ends = feeder_ends(load_network(str(path)))
    toml = write_new_scenario(
        folder / "rural1.toml",
        path,
        pv=[f"{ends[-1]}=30:pq", f"{ends[-2]}=25"],
        profiles="simbench",
        date="2016-07-18",
    )
    return path, toml


def test_new_scenario_is_complete_and_uses_the_nets_elements(grid) -> None:
    _, toml = grid
    text = toml.read_text()
    assert 'profiles = "simbench"' in text and "date = 2016-07-18" in text
    from voltsense.scenario import load_scenario

    scenario = load_scenario(toml)
    plants = [p for p in scenario.pv if p.controllable]
    assert [p.q_control for p in plants] == [True, False]
    sgens = [p for p in scenario.pv if not p.controllable]
    assert len(sgens) == 4  # the net's PV sgens, uncontrollable
    pmu = scenario.measurement.pmu_buses
    assert pmu[0] == scenario.slack_bus and all(p.bus in pmu for p in plants)
    # the estimator's tuned defaults are left to the software (not pinned in the file)
    assert "\n# drift = " in text and "\ndrift = " not in text
    assert "\n# probe_share = " in text
    from voltsense.estimation.defaults import DEFAULTS

    assert scenario.estimation.drift == DEFAULTS.drift


def test_simulate_all_matches_pandapower_at_night_and_reports_the_plants(grid, tmp_path) -> None:
    net_path, toml = grid
    out = tmp_path / "all"
    code = main(
        [
            "simulate",
            "--scenario",
            str(toml),
            "--controller",
            "all",
            "--workers",
            "1",
            *WINDOW,
            "--out",
            str(out),
            "--quiet",
        ]
    )
    assert code == 0
    day = pd.read_parquet(out / "day.parquet")
    # 00:00 UTC is 02:00 in Europe/Zurich, a SimBench sample: the loads are exactly
    # p_mw x the profile there (the 1-s fluctuation is pinned to 0 at the samples).
    net = pp.from_json(str(net_path))
    profiles = net.profiles["load"]
    row = profiles.index[profiles["time"] == "18.07.2016 02:00"][0]
    for idx, load in net.load.iterrows():
        net.load.at[idx, "p_mw"] = load.p_mw * profiles.at[row, f"{load.profile}_pload"]
        net.load.at[idx, "q_mvar"] = load.q_mvar * profiles.at[row, f"{load.profile}_qload"]
    net.sgen["p_mw"] = 0.0  # night
    net.ext_grid["vm_pu"] = float(day["vm_slack_pu"].iloc[0])
    pp.runpp(net, tolerance_mva=1e-12)
    ours = day.iloc[0]
    for bus_idx, name in net.bus["name"].items():
        col = f"vm_no_control_pu.{name}"
        if col in ours:
            assert ours[col] == pytest.approx(net.res_bus.at[bus_idx, "vm_pu"], abs=1e-6), name

    html = (out / "report.html").read_text()
    comparison = pd.read_csv(out / "comparison.csv")
    assert list(comparison["controller"]) == ["robust", "nonrobust", "oracle", "local", "none"]
    assert "Estimation (paper Table II form)" in html
    assert (out / "coefficients.png").stat().st_size > 10_000
    robust = pd.read_parquet(out / "robust" / "coefficients.parquet")
    assert np.isfinite(robust["coef"]).all()
    ends = feeder_ends(load_network(str(net_path)))
    for bus in (ends[-1], ends[-2]):
        assert f"Kp[{bus},{bus}]" in html
    assert f"Kq[{ends[-1]},{ends[-1]}]" in html  # the four-quadrant plant


def test_outputs_light_stays_small(grid, tmp_path) -> None:
    _, toml = grid
    out = tmp_path / "light"
    code = main(
        [
            "simulate",
            "--scenario",
            str(toml),
            "--outputs",
            "light",
            *WINDOW,
            "--out",
            str(out),
            "--quiet",
        ]
    )
    assert code == 0
    names = {p.name for p in out.iterdir()}
    assert "timeseries.parquet" not in names and "measurements.parquet" not in names
    assert {"metrics.json", "report.html", "coefficients.parquet"} <= names
    size = sum(p.stat().st_size for p in out.rglob("*") if p.is_file())
    assert size < LIGHT_LIMIT_BYTES


def test_scenario_new_command_line(grid, tmp_path, capsys) -> None:
    """``voltsense scenario new`` through the real command line."""
    from voltsense.cli.main import main

    net_path, _ = grid
    ends = feeder_ends(load_network(str(net_path)))
    out = tmp_path / "cli.toml"
    code = main(
        [
            "scenario",
            "new",
            "--network",
            str(net_path),
            "--pv",
            f"{ends[0]}=20",
            "--pmu",
            "auto",
            "--date",
            "2016-01-05",
            "--out",
            str(out),
        ]
    )
    assert code == 0 and out.exists()
    said = capsys.readouterr().out
    assert "1 controllable" in said and "'simbench'" in said and "2016-01-05" in said
    code = main(
        [
            "scenario",
            "new",
            "--network",
            str(net_path),
            "--pv",
            "nowhere=5",
            "--out",
            str(tmp_path / "bad.toml"),
        ]
    )
    assert code == 1
    assert "unknown bus 'nowhere'" in capsys.readouterr().err
