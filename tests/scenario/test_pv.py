"""PV maximum power against pvlib's own ModelChain, and the physics of the limits."""

from __future__ import annotations

import dataclasses
import datetime as dt
import tomllib
from pathlib import Path

import numpy as np
import pandas as pd
import pvlib
import pytest
from pvlib.location import Location
from pvlib.modelchain import ModelChain
from pvlib.pvsystem import PVSystem
from pvlib.temperature import TEMPERATURE_MODEL_PARAMETERS

from voltsense.errors import InputDataError
from voltsense.scenario import (
    PVPlantSettings,
    SiteSettings,
    SolarGeometry,
    plant_mpp,
    solar_geometry,
)
from voltsense.scenario.weather import day_index

DATA = Path(__file__).resolve().parents[1] / "data" / "pv"
CFG = tomllib.loads((DATA / "plant.toml").read_text())
PLANT = PVPlantSettings(**CFG["plant"])
SITE = SiteSettings(**CFG["site"])
Day = tuple[pd.DatetimeIndex, SolarGeometry]
TEMP, WIND, ALBEDO = CFG["day"]["temp_air"], CFG["day"]["wind_speed"], CFG["day"]["albedo"]


def _modelchain(plant: PVPlantSettings, weather: pd.DataFrame) -> np.ndarray:
    """AC power [kW] by pvlib's ModelChain for the same plant (the independent peer)."""
    loc = Location(SITE.latitude, SITE.longitude, tz="UTC", altitude=SITE.altitude)
    eta = plant.eta_inv_nom
    system = PVSystem(
        surface_tilt=plant.surface_tilt,
        surface_azimuth=plant.surface_azimuth,
        albedo=ALBEDO,
        module_parameters={"pdc0": plant.kwp * 1000, "gamma_pdc": plant.gamma_pdc},
        inverter_parameters={"pdc0": plant.s_kva * 1000 / eta, "eta_inv_nom": eta},
        temperature_model_parameters=TEMPERATURE_MODEL_PARAMETERS["sapm"][plant.temperature_model],
        losses_parameters=dict.fromkeys(
            (
                "shading",
                "snow",
                "mismatch",
                "wiring",
                "connections",
                "lid",
                "nameplate_rating",
                "age",
                "availability",
            ),
            0.0,
        )
        | {"soiling": plant.losses_pct},
    )
    mc = ModelChain(
        system,
        loc,
        aoi_model="physical",
        spectral_model="no_loss",
        transposition_model="haydavies",
        losses_model="pvwatts",
    )
    mc.run_model(weather)
    return mc.results.ac.fillna(0.0).clip(lower=0.0).to_numpy() / 1000.0


@pytest.fixture(scope="module")
def day() -> Day:
    idx = day_index(dt.date.fromisoformat(CFG["day"]["date"]))
    return idx, solar_geometry(idx, SITE)


def test_daily_energy_within_2_percent_of_modelchain(day: Day) -> None:
    idx, geo = day
    ours = plant_mpp(
        geo.ghi_clear, TEMP, geometry=geo, plants=[PLANT], wind_speed=WIND, albedo=ALBEDO
    ).p_mpp_kw[:, 0]
    # the peer gets pvlib's own clear-sky dni and dhi; ours only sees ghi (Erbs)
    weather = pd.DataFrame(
        {
            "ghi": geo.ghi_clear,
            "dni": geo.dni_clear,
            "dhi": geo.dhi_clear,
            "temp_air": TEMP,
            "wind_speed": WIND,
        },
        index=idx,
    )
    peer = _modelchain(PLANT, weather)
    e_ours, e_peer = ours.sum() / 3600, peer.sum() / 3600
    assert e_peer > 100  # kWh: a real clear day for 25 kWp
    assert abs(e_ours / e_peer - 1) < 0.02


def test_same_chain_as_modelchain_sample_by_sample(day: Day) -> None:
    _idx, geo = day
    sub = slice(0, None, 30)
    g = geo.take(sub)
    erbs = pvlib.irradiance.erbs(g.ghi_clear, g.zenith, g.index)
    weather = pd.DataFrame(
        {
            "ghi": g.ghi_clear,
            "dni": erbs["dni"],
            "dhi": erbs["dhi"],
            "temp_air": TEMP,
            "wind_speed": WIND,
        },
        index=g.index,
    )
    peer = _modelchain(PLANT, weather)
    ours = plant_mpp(
        g.ghi_clear, TEMP, geometry=g, plants=[PLANT], wind_speed=WIND, albedo=ALBEDO
    ).p_mpp_kw[:, 0]
    assert np.max(np.abs(ours - peer)) < 0.005 * PLANT.s_kva


def test_committed_reference() -> None:
    ref = pd.read_csv(DATA / "reference.csv")
    idx = pd.DatetimeIndex(pd.to_datetime(ref["timestamp"], utc=True))
    geo = solar_geometry(idx, SITE)
    assert np.allclose(geo.ghi_clear, ref["ghi"], atol=1e-4)
    ours = plant_mpp(
        ref["ghi"].to_numpy(),
        ref["temp_air"].to_numpy(),
        geometry=geo,
        plants=[PLANT],
        wind_speed=ref["wind_speed"].to_numpy(),
        albedo=ALBEDO,
    ).p_mpp_kw[:, 0]
    assert np.max(np.abs(ours - ref["ac_kw_mc_erbs"])) < 0.005 * PLANT.s_kva
    assert abs(ours.sum() / ref["ac_kw_mc_ineichen"].sum() - 1) < 0.02


def test_converter_limit_night_and_nan(day: Day) -> None:
    _idx, geo = day
    small = dataclasses.replace(PLANT, s_kva=10.0)
    ghi = np.array(geo.ghi_clear)
    ghi[40000:40010] = np.nan
    out = plant_mpp(ghi, 25.0, geometry=geo, plants=[PLANT, small])
    p = out.p_mpp_kw
    assert p.shape == (86400, 2)
    assert np.nanmax(p[:, 1]) == pytest.approx(10.0)  # clipped at the converter rating
    assert np.nanmax(p[:, 0]) <= PLANT.s_kva
    night = geo.zenith > 95
    assert np.all(p[night] == 0.0)
    assert np.all(np.isnan(p[40000:40010]))  # no data, no invented power
    assert np.all(out.p_dc_kw[~np.isnan(ghi)] >= 0)


def test_hotter_cells_give_less_power(day: Day) -> None:
    _idx, geo = day
    g = geo.take(slice(40000, 40100))
    cool = plant_mpp(g.ghi_clear, 10.0, geometry=g, plants=[PLANT])
    hot = plant_mpp(g.ghi_clear, 35.0, geometry=g, plants=[PLANT])
    # SAPM: the cell sits a fixed (irradiance, wind) offset above the air
    assert np.allclose(hot.temp_cell - cool.temp_cell, 25.0)
    # PVWatts: power scales with 1 + gamma (T_cell - 25) (closed form)
    gamma = PLANT.gamma_pdc
    expected = (1 + gamma * (hot.temp_cell - 25)) / (1 + gamma * (cool.temp_cell - 25))
    assert np.allclose(hot.p_dc_kw / cool.p_dc_kw, expected, rtol=1e-12)


def test_more_irradiance_more_power(day: Day) -> None:
    _idx, geo = day
    g = geo.take(slice(43000, 43010))
    levels = [
        plant_mpp(g.ghi_clear * k, 20.0, geometry=g, plants=[PLANT]).p_mpp_kw
        for k in (0.2, 0.5, 0.8)
    ]
    assert np.all(levels[0] < levels[1]) and np.all(levels[1] < levels[2])


def test_shape_errors(day: Day) -> None:
    _idx, geo = day
    with pytest.raises(InputDataError, match=r"ghi: expected shape \(86400,\)"):
        plant_mpp(np.zeros(10), 20.0, geometry=geo, plants=[PLANT])
