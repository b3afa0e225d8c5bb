"""Day scenarios: settings, injections, weather, PV maximum power (see ``docs/scenario.md``).

>>> from voltsense.scenario import load_scenario, build_day
>>> scenario = load_scenario("desl-2022-07-18", overrides=["weather.sky=cloudy"])
>>> inputs = build_day(scenario)          # inputs.day, inputs.previous: DaySeries
"""

from voltsense.scenario.config import (
    NETWORK_BUSES,
    ControlSettings,
    EstimationSettings,
    LoadSettings,
    MeasurementSettings,
    ProsumerSettings,
    PVPlantSettings,
    Scenario,
    SiteSettings,
)
from voltsense.scenario.day import DayInputs, DaySeries, build_day, build_series, with_pv
from voltsense.scenario.loader import (
    BUILTIN_SCENARIOS,
    DEFAULT_SCENARIO,
    builtin_text,
    load_scenario,
)
from voltsense.scenario.pv import PlantOutput, plant_mpp
from voltsense.scenario.schema import KeyInfo, describe_keys
from voltsense.scenario.validate import parse_scenario
from voltsense.scenario.weather import SolarGeometry, solar_geometry

__all__ = [
    "BUILTIN_SCENARIOS",
    "DEFAULT_SCENARIO",
    "NETWORK_BUSES",
    "ControlSettings",
    "DayInputs",
    "DaySeries",
    "EstimationSettings",
    "KeyInfo",
    "LoadSettings",
    "MeasurementSettings",
    "PVPlantSettings",
    "PlantOutput",
    "ProsumerSettings",
    "Scenario",
    "SiteSettings",
    "SolarGeometry",
    "build_day",
    "build_series",
    "builtin_text",
    "describe_keys",
    "load_scenario",
    "parse_scenario",
    "plant_mpp",
    "solar_geometry",
    "with_pv",
]
