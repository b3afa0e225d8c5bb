"""The pandapower net's own loads, sgens and storage in the scenario (issue 14)."""

from __future__ import annotations

import json
import logging
import shutil
from pathlib import Path

import numpy as np
import pytest

from voltsense import ConfigError
from voltsense.scenario import build_series, load_scenario

CASES = sorted((Path(__file__).resolve().parents[1] / "data" / "profiles").glob("*/expected.json"))
FOUR_BUS = CASES[0].parent if CASES else None


def _series(scenario, day=None):
    return build_series(scenario, day or scenario.time.date)


@pytest.mark.parametrize("expected_file", CASES, ids=[c.parent.name for c in CASES])
def test_reference_case(expected_file: Path) -> None:
    case = json.loads(expected_file.read_text())
    folder = expected_file.parent
    scenario = load_scenario(folder / case["scenario"])
    plants = [
        {k: getattr(p, k) for k in ("name", "bus", "kwp", "s_kva", "controllable")}
        for p in scenario.pv
    ]
    assert plants == case["plants"]
    series = _series(scenario)
    tol = case["tolerance_kw"]
    names = series.bus_names
    for row in case["at_samples"]:
        for kind in ("p_kw", "q_kvar"):
            for bus, value in row[kind].items():
                got = getattr(series, kind)[row["second"], names.index(bus)]
                assert got == pytest.approx(value, abs=tol), (row["second"], kind, bus)
    mid = case["between_samples_without_variability"]
    smooth = _series(scenario.with_overrides(["grid.profile_variability=0"]))
    for bus, value in mid["p_kw"].items():
        got = smooth.p_kw[mid["second"], names.index(bus)]
        assert got == pytest.approx(value, abs=tol)


def test_fluctuation_is_pinned_at_samples_and_moves_between() -> None:
    scenario = load_scenario(FOUR_BUS / "scenario.toml")
    noisy = _series(scenario).p_kw[:, 1]  # N1: load L1 and the constant storage (-2 kW)
    smooth = _series(scenario.with_overrides(["grid.profile_variability=0"])).p_kw[:, 1]
    samples = np.arange(0, 86400, 900)
    np.testing.assert_allclose(noisy[samples], smooth[samples], atol=1e-9)
    mid = samples[:-1] + 450  # half-way: the fluctuation's full strength
    rel = (noisy[mid] - smooth[mid]) / (smooth[mid] + 2.0)  # relative to L1 alone
    assert 0.5 * 0.03 < np.std(rel) < 1.5 * 0.03  # grid.profile_variability (0.03)
    assert np.max(np.abs(np.diff(noisy))) > 1e-3  # it moves second by second


def test_choices_drop_or_keep_each_kind() -> None:
    base = load_scenario(FOUR_BUS / "scenario.toml", overrides=["grid.profile_variability=0"])
    s = base.time.date
    full = build_series(base, s).p_kw
    no_loads = build_series(base.with_overrides(["grid.loads=ignore"]), s).p_kw
    no_storage = build_series(base.with_overrides(["grid.storage=ignore"]), s).p_kw
    # L1 (N1), L2 (N2) gone; the CHP (N2) and storage (N1) stay
    np.testing.assert_allclose(no_loads[:, 1], -2.0)
    np.testing.assert_allclose(no_storage[:, 1] - full[:, 1], 2.0)
    ignore = base.with_overrides(["grid.sgens=ignore"])
    assert ignore.pv == ()  # S1 is no plant any more
    # the only difference at N2 is the CHP (3 kW x its multiplier: 1 before noon, 0.5 after)
    diff = full[:, 2] - build_series(ignore, s).p_kw[:, 2]
    assert diff[0] == pytest.approx(3.0) and diff[13 * 3600] == pytest.approx(1.5)
    injection = load_scenario(
        FOUR_BUS / "scenario.toml",
        overrides=["grid.sgens=injection", "grid.profile_variability=0"],
    )
    assert injection.pv == ()  # S1 is no plant: it injects its p_mw (no profile column)
    np.testing.assert_allclose(build_series(injection, s).p_kw[:, 3], 20.0)


def test_a_pv_entry_named_like_an_sgen_replaces_it(tmp_path: Path) -> None:
    for f in ("net.json", "profiles.csv"):
        shutil.copy(FOUR_BUS / f, tmp_path / f)
    (tmp_path / "mine.toml").write_text(
        (FOUR_BUS / "scenario.toml").read_text()
        + '\n[[pv]]\nname = "S1"\nbus = "N3"\nkwp = 25.0\ns_kva = 26.0\ncontrollable = true\n'
    )
    scenario = load_scenario(tmp_path / "mine.toml")
    assert [(p.name, p.kwp, p.controllable) for p in scenario.pv] == [("S1", 25.0, True)]
    assert "N3" in scenario.measurement.injection_buses
    # sgen_controllable makes the net's plants controllable without a [[pv]] entry
    all_ctrl = load_scenario(FOUR_BUS / "scenario.toml", overrides=["grid.sgen_controllable=true"])
    assert [p.controllable for p in all_ctrl.pv] == [True]


def test_extends_with_another_network_resets_the_parents_buses(caplog) -> None:
    with caplog.at_level(logging.WARNING):
        scenario = load_scenario(FOUR_BUS / "scenario.toml")
    warnings = [r.getMessage() for r in caplog.records if "reset" in r.getMessage()]
    assert len(warnings) == 1
    for key in ("pv", "load", "prosumer", "measurement.pmu_buses"):
        assert key in warnings[0]
    assert scenario.load == () and scenario.prosumer == ()
    assert scenario.measurement.pmu_buses == ("N0", "N1", "N2", "N3")  # [] = every bus
    assert scenario.measurement.injection_buses == ("N3",)  # the plant S1


def test_bad_buses_list_the_allowed_ones_once(tmp_path: Path) -> None:
    shutil.copy(FOUR_BUS / "net.json", tmp_path / "net.json")
    (tmp_path / "bad.toml").write_text(
        'extends = "desl-2022-07-18"\n[grid]\nnetwork = "net.json"\n'
        "[measurement]\npmu_buses = ['B01', 'B03', 'B05']\n"
        "[[pv]]\nname = 'P'\nbus = 'B11'\nkwp = 5.0\ns_kva = 5.0\n"
    )
    with pytest.raises(ConfigError) as info:
        load_scenario(tmp_path / "bad.toml")
    problems = info.value.problems
    assert len(problems) == 4
    assert sum("allowed: N0, N1, N2, N3" in p for p in problems) == 1
    assert all("unknown bus" in p for p in problems)


def test_simbench_profiles_need_a_simbench_net() -> None:
    with pytest.raises(ConfigError) as info:
        load_scenario(FOUR_BUS / "scenario.toml", overrides=["grid.profiles=simbench"])
    assert "grid.profiles: 'simbench' needs a SimBench net" in str(info.value)
    assert "allowed: 'constant', 'simbench'" in str(info.value)
    with pytest.raises(ConfigError, match=r"grid.profiles: 'nowhere.csv' is not"):
        load_scenario(FOUR_BUS / "scenario.toml", overrides=["grid.profiles=nowhere.csv"])


def test_builtin_scenarios_are_unchanged_by_the_nets_elements() -> None:
    """CIGRE's benchmark loads are replaced by its [[load]] entries (grid.loads = ignore)."""
    cigre = load_scenario("cigre-lv-residential", overrides=["time.duration_s=60"])
    assert cigre.grid.loads == "ignore"
    with_net = cigre.with_overrides(["grid.loads=network"])
    a = build_series(cigre, cigre.time.date).p_kw
    b = build_series(with_net, cigre.time.date).p_kw
    assert np.all(b.sum(axis=1) < a.sum(axis=1) - 100.0)  # the benchmark's ~190 kW more load


def test_set_grid_network_resets_like_extends(caplog) -> None:
    net = str(FOUR_BUS / "net.json")
    with caplog.at_level(logging.WARNING):
        scenario = load_scenario(
            "desl-2022-07-18", overrides=[f"grid.network={net}", "grid.profiles=constant"]
        )
    assert [p.name for p in scenario.pv] == ["S1"]
    assert any("are reset: pv, load, prosumer" in r.getMessage() for r in caplog.records)
    # keys the same --set items give are kept (and checked)
    with pytest.raises(ConfigError, match=r"measurement.pmu_buses\[0\]: unknown bus 'B01'"):
        load_scenario(
            "desl-2022-07-18", overrides=[f"grid.network={net}", "measurement.pmu_buses=B01"]
        )


def test_a_profile_file_in_kw(tmp_path: Path) -> None:
    """p_kw.<table>.<name> columns: kW in pandapower's sign; q follows at the same pf."""
    import pandas as pd

    for f in ("net.json", "scenario.toml"):
        shutil.copy(FOUR_BUS / f, tmp_path / f)
    stamps = pd.date_range("2022-07-17", "2022-07-19", freq="1h", tz="UTC")
    pd.DataFrame(
        {
            "timestamp": stamps.strftime("%Y-%m-%dT%H:%M:%SZ"),
            "p_kw.load.L1": 2.0,  # L1: 0.010 MW x scaling 0.5 = 5 kW in the net
            "p_kw.load.1": 8.0,  # L2 by its index
            "q_kvar.load.1": 1.0,
        }
    ).to_csv(tmp_path / "profiles.csv", index=False)
    scenario = load_scenario(tmp_path / "scenario.toml", overrides=["grid.profile_variability=0"])
    series = build_series(scenario, scenario.time.date)
    assert series.p_kw[3600, 1] == pytest.approx(-2.0 - 2.0)  # L1 consumes 2 kW, ST 2 kW
    assert series.q_kvar[3600, 1] == pytest.approx(-2.0 * 0.3)  # L1 keeps its pf
    assert series.p_kw[3600, 2] == pytest.approx(-8.0 + 3.0)  # L2, and the CHP (no column)
    assert series.q_kvar[3600, 2] == pytest.approx(-1.0)


def test_set_addresses_the_nets_plants_even_with_dots_in_names(tmp_path: Path) -> None:
    scenario = load_scenario(
        FOUR_BUS / "scenario.toml", overrides=["pv.S1.controllable=true", "pv.S1.kwp=18"]
    )
    assert [(p.name, p.kwp, p.controllable) for p in scenario.pv] == [("S1", 18.0, True)]
    assert scenario.network_plants == ("S1",)
    # again through with_overrides: made again from the net, the --set items applied again
    again = scenario.with_overrides(["pv.0.surface_tilt=30"])
    assert [(p.kwp, p.controllable, p.surface_tilt) for p in again.pv] == [(20.0, False, 30.0)]
    # SimBench-style names hold dots
    import pandapower as pp

    net = pp.from_json(str(FOUR_BUS / "net.json"))
    net.sgen.loc[net.sgen.name == "S1", "name"] = "LV1.101 SGen 1"
    pp.to_json(net, str(tmp_path / "net.json"))
    shutil.copy(FOUR_BUS / "profiles.csv", tmp_path / "profiles.csv")
    shutil.copy(FOUR_BUS / "scenario.toml", tmp_path / "scenario.toml")
    dotted = load_scenario(
        tmp_path / "scenario.toml", overrides=["pv.LV1.101 SGen 1.controllable=true"]
    )
    assert [(p.name, p.controllable) for p in dotted.pv] == [("LV1.101 SGen 1", True)]
