"""Regenerate reference.csv: pvlib ModelChain output for the plant of plant.toml.

Run from the repository root: ``.venv/bin/python tests/data/pv/make_reference.py``.
The chain is pvlib's own ModelChain (PVWatts DC and AC, physical IAM, no spectral loss,
Hay-Davies, SAPM cell temperature), which voltsense.scenario.pv reimplements vectorised;
it is run twice on the clear day at the DESL site, every 5 minutes:

* ``ac_kw_mc_erbs``: weather = pvlib clear-sky ghi, with dni and dhi from Erbs (the same
  decomposition voltsense uses): the two chains must agree sample by sample;
* ``ac_kw_mc_ineichen``: weather = pvlib's Ineichen clear-sky ghi, dni and dhi: an
  independent decomposition; daily energies must agree within 2 %.
"""

from __future__ import annotations

import tomllib
from pathlib import Path

import pandas as pd
import pvlib
from pvlib.location import Location
from pvlib.modelchain import ModelChain
from pvlib.pvsystem import PVSystem
from pvlib.temperature import TEMPERATURE_MODEL_PARAMETERS

HERE = Path(__file__).resolve().parent


def main() -> None:
    cfg = tomllib.loads((HERE / "plant.toml").read_text())
    site, plant, day = cfg["site"], cfg["plant"], cfg["day"]
    loc = Location(site["latitude"], site["longitude"], tz="UTC", altitude=site["altitude"])
    times = pd.date_range(day["date"], periods=288, freq="5min", tz="UTC")
    solpos = loc.get_solarposition(times)
    clear = loc.get_clearsky(times, solar_position=solpos)
    erbs = pvlib.irradiance.erbs(clear["ghi"], solpos["zenith"], times)
    temp_air = float(day["temp_air"])
    wind = float(day["wind_speed"])
    eta = plant["eta_inv_nom"]
    system = PVSystem(
        surface_tilt=plant["surface_tilt"],
        surface_azimuth=plant["surface_azimuth"],
        albedo=day["albedo"],
        module_parameters={"pdc0": plant["kwp"] * 1000.0, "gamma_pdc": plant["gamma_pdc"]},
        inverter_parameters={"pdc0": plant["s_kva"] * 1000.0 / eta, "eta_inv_nom": eta},
        temperature_model_parameters=TEMPERATURE_MODEL_PARAMETERS["sapm"][
            plant["temperature_model"]
        ],
        losses_parameters={
            "soiling": plant["losses_pct"],
            "shading": 0,
            "snow": 0,
            "mismatch": 0,
            "wiring": 0,
            "connections": 0,
            "lid": 0,
            "nameplate_rating": 0,
            "age": 0,
            "availability": 0,
        },
    )

    def run(weather: pd.DataFrame) -> pd.Series:
        mc = ModelChain(
            system,
            loc,
            aoi_model="physical",
            spectral_model="no_loss",
            transposition_model="haydavies",
            losses_model="pvwatts",
        )
        mc.run_model(weather)
        return mc.results.ac.fillna(0.0).clip(lower=0.0) / 1000.0

    base = pd.DataFrame({"temp_air": temp_air, "wind_speed": wind}, index=times)
    ac_erbs = run(base.assign(ghi=clear["ghi"], dni=erbs["dni"], dhi=erbs["dhi"]))
    ac_ine = run(base.assign(ghi=clear["ghi"], dni=clear["dni"], dhi=clear["dhi"]))
    out = pd.DataFrame(
        {
            "timestamp": times.strftime("%Y-%m-%dT%H:%M:%SZ"),
            "ghi": clear["ghi"].round(6).to_numpy(),
            "temp_air": temp_air,
            "wind_speed": wind,
            "ac_kw_mc_erbs": ac_erbs.round(9).to_numpy(),
            "ac_kw_mc_ineichen": ac_ine.round(9).to_numpy(),
        }
    )
    out.to_csv(HERE / "reference.csv", index=False)
    print(f"pvlib {pvlib.__version__}: wrote {len(out)} rows")


if __name__ == "__main__":
    main()
