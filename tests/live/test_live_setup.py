"""Issue 10: ``run``'s setup from the site file alone, every bad site file named by its key,
and the MPP forecast without a twin."""

from __future__ import annotations

import datetime as dt
import re
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pytest

from voltsense.errors import ConfigError
from voltsense.estimation.online import estimator_kind
from voltsense.forecast.site import FALLBACK_TEMP_AIR_C, SiteMppForecaster
from voltsense.live.runner import Runner
from voltsense.live.setup import live_setup
from voltsense.live.site import SiteConfig, load_site
from voltsense.scenario.config import PVPlantSettings, SiteSettings

from .test_live_inprocess import WINDOW, free_ports, site_text

NOON = int(dt.datetime(2022, 7, 18, 12, 0, tzinfo=dt.UTC).timestamp())


def _site(tmp_path: Path, edit: Any = None, overrides: dict[str, Any] | None = None) -> SiteConfig:
    text = site_text(free_ports(9), tmp_path / "run.sqlite", overrides or WINDOW)
    if edit is not None:
        text = edit(text)
    path = tmp_path / "site.toml"
    path.write_text(text)
    return load_site(path)


def test_the_example_site_gives_the_scenarios_setup(tmp_path: Path) -> None:
    site = load_site(Path(__file__).resolve().parents[2] / "examples" / "site-loopback.toml")
    setup = live_setup(site)
    ls = setup.loop
    assert ls.pmu_buses == ("B01", "B03", "B05", "B07", "B09", "B11", "B13")
    assert set(ls.injection_buses) == {"B03", "B05", "B09", "B11", "B14"}
    assert "B11" not in ls.q_buses  # PV1 is P only
    assert [(p.name, p.bus, p.s_kva, p.q_control) for p in ls.plants] == [
        ("PV1", "B11", 21.0, False),
        ("PV2", "B09", 27.0, True),
    ]
    assert ls.plants[1].pf_min == 0.85 and ls.plants[0].pf_min == 0.9  # the [[pv]] default
    assert (ls.v_min_pu, ls.v_max_pu, ls.period_s, ls.window_s) == (0.96, 1.04, 30, 300)
    assert ls.layout.slack_bus == "B01"
    assert setup.seeded_from is None  # no seed: safe mode unless a checkpoint
    assert setup.bases_v["B14"] == pytest.approx(400 / np.sqrt(3))
    faster = live_setup(site, overrides=["control.period_s=10", "estimation.method=f"])
    assert faster.loop.period_s == 10 and faster.estimation.method == "f"
    # the bias-compensated estimator starts empty too, and the loop feeds it raw rows
    bc = live_setup(site, overrides=["estimation.method=bc"])
    assert estimator_kind(bc.loop.seed_state) == "bc"
    assert (bc.loop.deadband_rel, bc.loop.deadband_kw) == (0.0, 0.0)
    assert estimator_kind(setup.loop.seed_state) == "rls"


def test_a_p_only_inverter_on_a_shared_bus_keeps_the_bus_q_regressor(tmp_path: Path) -> None:
    site = _site(
        tmp_path,
        lambda t: t.replace('plant = "PV1"\n', 'plant = "PV1"\nshared_bus = true\n', 1),
    )
    assert site.inverters[0].shared_bus
    ls = live_setup(site).loop
    assert "B11" in ls.q_buses
    # and the controller starts from the plant's setpoint, not the bus's P and Q
    assert [(p.name, p.shared_bus) for p in ls.plants] == [("PV1", True), ("PV2", False)]
    assert not any(p.shared_bus for p in live_setup(_site(tmp_path)).loop.plants)
    with pytest.raises(ConfigError, match=r"inverter\[0\]\.shared_bus"):
        _site(
            tmp_path, lambda t: t.replace('plant = "PV1"\n', 'plant = "PV1"\nshared_bus = 3\n', 1)
        )


def test_run_set_keys_outside_control_and_estimation_are_refused(tmp_path: Path) -> None:
    site = _site(tmp_path)
    with pytest.raises(ConfigError, match=r"--set weather\.sky: run takes the keys"):
        live_setup(site, overrides=["weather.sky=cloudy"])
    with pytest.raises(ConfigError, match=r"control\.v_max_pu.*out of range|v_max_pu"):
        live_setup(site, overrides=["control.v_max_pu=7"])


def test_a_missing_base_voltage_is_named(tmp_path: Path) -> None:
    def drop(text: str) -> str:
        return text.replace("base_kv = 0.4\n", "", 1)

    with pytest.raises(ConfigError) as info:
        live_setup(_site(tmp_path, drop))
    assert "pmu[0].base_kv: missing" in str(info.value)
    assert str(info.value).count("base_kv") == 1  # one problem, one line


def test_an_inverter_at_a_bus_without_a_current_phasor_is_named(tmp_path: Path) -> None:
    def blind(text: str) -> str:  # PMU-B11 streams its voltage only
        return re.sub(
            r'(bus = "B11"\nport = \d+\nidcode = 11\nbase_kv = 0.4\nvoltage_buses = \["B11"\]\n)'
            r'current_buses = \["B11"\]',
            r"\1current_buses = []",
            text,
        )

    with pytest.raises(ConfigError) as info:
        live_setup(_site(tmp_path, blind))
    message = str(info.value)
    assert "inverter[0].bus: 'B11' has no current phasor" in message
    assert "current_buses" in message


def test_missing_plant_and_location_keys_are_named(tmp_path: Path) -> None:
    def bare(text: str) -> str:
        text = text.replace("s_kva = 27.0\n", "", 1)
        return re.sub(r"\[location\]\nlatitude = [\d.]+\n", "[location]\n", text)

    with pytest.raises(ConfigError) as info:
        live_setup(_site(tmp_path, bare))
    message = str(info.value)
    assert "inverter[1].s_kva: missing" in message
    assert "location.latitude: missing" in message
    assert "location.longitude" not in message


def test_a_missing_limit_is_named(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=r"control\.v_max_pu: missing"):
        live_setup(_site(tmp_path, lambda t: t.replace("v_max_pu = 1.04\n", "", 1)))


def test_a_seed_whose_buses_do_not_match_the_site_is_named(tmp_path: Path) -> None:
    site = _site(tmp_path)
    setup = live_setup(site)
    n = 200
    rng = np.random.default_rng(1)
    cols: dict[str, Any] = {
        "timestamp": pd.date_range("2022-07-18 12:00", periods=n, freq="s", tz="UTC")
    }
    for bus in setup.loop.pmu_buses[:-1]:  # B13 missing
        cols[f"vm_pu.{bus}"] = 1 + 0.001 * rng.standard_normal(n)
    for bus in setup.loop.injection_buses:
        cols[f"p_kw.{bus}"] = rng.standard_normal(n)
        cols[f"q_kvar.{bus}"] = rng.standard_normal(n)
    path = tmp_path / "other-site.parquet"
    pd.DataFrame(cols).to_parquet(path, index=False)
    with pytest.raises(ConfigError) as info:
        Runner(setup, site, seed_file=path)
    message = str(info.value)
    assert message.startswith(f"--seed {path}:")
    assert "the recording has no column vm_pu.B13 (the site measures it)" in message


# -- the MPP forecast without a twin ------------------------------------------------------

PLANTS = (
    PVPlantSettings(name="PV1", bus="B11", kwp=20.0, s_kva=21.0),
    PVPlantSettings(name="PV2", bus="B09", kwp=25.0, s_kva=27.0, q_control=True, pf_min=0.85),
)


def test_the_site_forecast_is_the_twins_pv_chain_on_the_sites_sun() -> None:
    from voltsense.forecast import persistence_mpp
    from voltsense.scenario.weather import solar_geometry

    f = SiteMppForecaster(PLANTS, location=SiteSettings(), period_s=30)
    ghi, temp = np.full(300, 750.0), np.full(300, 24.0)
    got = f(ghi, temp, NOON)
    index = pd.date_range(pd.Timestamp(NOON - 300, unit="s", tz="UTC"), periods=330, freq="s")
    geometry = solar_geometry(index, SiteSettings())
    want = persistence_mpp(
        ghi,
        temp,
        geometry_past=geometry.take(slice(0, 300)),
        geometry_future=geometry.take(slice(300, 330)),
        plants=PLANTS,
    ).p_mpp_kw.max(axis=0)
    np.testing.assert_allclose(got, want, rtol=1e-12)
    assert 10 < got[0] < 21 and 12 < got[1] < 27
    assert f.counters == {"forecasts": 1, "no_ghi": 0, "no_temp_air": 0}
    assert np.all(f(ghi, temp, NOON - 12 * 3600) == 0)  # midnight: the sun is down


def test_without_weather_the_forecast_is_the_clear_sky_counted() -> None:
    seen: list[tuple[int, str]] = []
    f = SiteMppForecaster(
        PLANTS,
        location=SiteSettings(),
        period_s=30,
        on_fallback=lambda s, what: seen.append((s, what)),
    )
    none = np.full(300, np.nan)
    blind = f(none, none, NOON)
    clear_ghi = f.__class__(PLANTS, location=SiteSettings(), period_s=30)
    index = pd.date_range(pd.Timestamp(NOON - 300, unit="s", tz="UTC"), periods=300, freq="s")
    from voltsense.scenario.weather import solar_geometry

    clear = np.asarray(solar_geometry(index, SiteSettings()).ghi_clear)
    want = clear_ghi(clear, np.full(300, FALLBACK_TEMP_AIR_C), NOON)
    np.testing.assert_allclose(blind, want, rtol=1e-12)
    # the clear sky at 10 °C is at least what a clouded, warm sky gives
    assert np.all(blind >= f(np.full(300, 300.0), np.full(300, 30.0), NOON))
    assert seen == [(NOON, "ghi"), (NOON, "temp_air")]
    assert f.counters["no_ghi"] == 1 and f.counters["no_temp_air"] == 1


def test_the_sun_clock_moves_the_forecasts_sun() -> None:
    night = NOON - 12 * 3600
    f = SiteMppForecaster(
        PLANTS, location=SiteSettings(), period_s=30, sun_clock=lambda s: s + 12 * 3600
    )
    wall = SiteMppForecaster(PLANTS, location=SiteSettings(), period_s=30)
    ghi, temp = np.full(60, 700.0), np.full(60, 25.0)
    np.testing.assert_array_equal(f(ghi, temp, night), wall(ghi, temp, NOON))
    assert np.all(wall(ghi, temp, night) == 0)


def test_the_emulator_refuses_channels_the_network_does_not_stream(tmp_path: Path) -> None:
    from voltsense.live.emulator import check_site_channels, stream_layouts
    from voltsense.simulation.engine import prepare

    prep = prepare("desl-2022-07-18", overrides=[f"{k}={v}" for k, v in WINDOW.items()])

    def check(edit: Any) -> None:
        site = _site(tmp_path, edit)
        layouts = stream_layouts(site, network=prep.network, injection_buses=prep.injection_buses)
        check_site_channels(site, layouts, prep.network)

    check(None)  # the DESL site is the network's
    with pytest.raises(ConfigError, match=r"pmu\[3\]\.voltage_buses.*allowed: those"):
        check(lambda t: t.replace('voltage_buses = ["B07", "B14"]', 'voltage_buses = ["B07"]'))
    with pytest.raises(ConfigError, match=r"pmu\[0\]\.base_kv: 0\.23 kV.*allowed: 0\.4"):
        check(lambda t: t.replace("base_kv = 0.4", "base_kv = 0.23", 1))
