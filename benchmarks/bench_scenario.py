"""Building a day's inputs (both days, every series, the sensors) next to pvlib's ModelChain.

* figure: ``build_day`` for the default scenario (the day and the previous day: solar
  geometry and clear sky, loads, prosumer, slack with its tap changer, every plant's
  maximum power) plus the sensor model measuring both days (86 400 s each);
* peer: pvlib's ``ModelChain`` (PVWatts, Hay-Davies, physical IAM, SAPM cell temperature)
  computing the maximum power of the same plants on the same two days: only a part of what
  ``build_day`` does, the part pvlib does;
* also: the sensor model per control period (a 30-s block) and per single second, which is
  what a closed-loop simulation calls.

``python benchmarks/run_all.py scenario``.
"""

from __future__ import annotations

import datetime as dt
import time
from typing import TYPE_CHECKING

import numpy as np
import pandas as pd

if TYPE_CHECKING:
    from voltsense.scenario import Scenario


def _modelchain_two_days(scenario: Scenario) -> float:
    from pvlib.location import Location
    from pvlib.modelchain import ModelChain
    from pvlib.pvsystem import PVSystem
    from pvlib.temperature import TEMPERATURE_MODEL_PARAMETERS

    site, w = scenario.site, scenario.weather
    loc = Location(site.latitude, site.longitude, tz="UTC", altitude=site.altitude)
    start = time.perf_counter()
    for date in (scenario.time.date - dt.timedelta(days=1), scenario.time.date):
        idx = pd.date_range(pd.Timestamp(date, tz="UTC"), periods=86400, freq="1s")
        clear = loc.get_clearsky(idx)
        weather = clear.assign(temp_air=w.temp_air_max_c, wind_speed=w.wind_speed)
        for plant in scenario.pv:
            eta = plant.eta_inv_nom
            system = PVSystem(
                surface_tilt=plant.surface_tilt,
                surface_azimuth=plant.surface_azimuth,
                albedo=w.albedo,
                module_parameters={"pdc0": plant.kwp * 1000, "gamma_pdc": plant.gamma_pdc},
                inverter_parameters={"pdc0": plant.s_kva * 1000 / eta, "eta_inv_nom": eta},
                temperature_model_parameters=TEMPERATURE_MODEL_PARAMETERS["sapm"][
                    plant.temperature_model
                ],
            )
            mc = ModelChain(
                system,
                loc,
                aoi_model="physical",
                spectral_model="no_loss",
                transposition_model="haydavies",
            )
            mc.run_model(weather)
    return time.perf_counter() - start


def run() -> None:
    from voltsense.measurement.sensors import SensorModel
    from voltsense.scenario import build_day, load_scenario

    scenario = load_scenario()
    build_day(scenario)  # warm caches (pvlib's turbidity maps, imports)

    start = time.perf_counter()
    inputs = build_day(scenario)
    t_build = time.perf_counter() - start
    n_bus = len(inputs.bus_names)
    vm = np.ones((86400, n_bus))
    va = np.zeros((86400, n_bus))
    start = time.perf_counter()
    for ser in (inputs.day, inputs.previous):
        sensors = SensorModel.from_scenario(scenario, date=ser.date)
        sensors.measure(vm, va, ser.p_kw, ser.q_kvar)
    t_sensors = time.perf_counter() - start
    ours = t_build + t_sensors
    print(f"build_day (2 days x 86400 s, {len(scenario.pv)} plants): {t_build:.2f} s")
    print(f"sensors, both days at once:                    {t_sensors:.2f} s")
    print(f"voltsense total (both days, all series, sensors): {ours:.2f} s")

    peer = _modelchain_two_days(scenario)
    print(f"peer pvlib ModelChain (same plants, 2 days, MPP only): {peer:.2f} s")
    print(f"ratio voltsense / ModelChain: {ours / peer:.2f}")

    sensors = SensorModel.from_scenario(scenario)
    block = 30
    reps = 2880
    start = time.perf_counter()
    for k in range(reps):
        sl = slice(k * block, (k + 1) * block)
        sensors.measure(vm[sl], va[sl], inputs.day.p_kw[sl], inputs.day.q_kvar[sl])
    t_blocks = time.perf_counter() - start
    sensors = SensorModel.from_scenario(scenario)
    n_single = 5000
    start = time.perf_counter()
    for k in range(n_single):
        sensors.measure(vm[k], va[k], inputs.day.p_kw[k], inputs.day.q_kvar[k])
    t_single = (time.perf_counter() - start) / n_single
    print(f"sensors in 30-s blocks (2880 calls, one day): {t_blocks:.2f} s")
    print(
        f"sensors one second at a time: {t_single * 1e6:.0f} us per call "
        f"({t_single * 86400:.1f} s per day)"
    )
