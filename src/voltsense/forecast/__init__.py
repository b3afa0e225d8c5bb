"""Forecasts the controller uses: persistence of injections and weather, PV maximum power."""

from voltsense.forecast.mpp import MppForecast, forecast_mpp, persistence_mpp
from voltsense.forecast.persistence import (
    InjectionForecast,
    last_valid,
    persist_ghi,
    persist_injections,
    persist_temp_air,
)
from voltsense.forecast.site import FALLBACK_TEMP_AIR_C, SiteMppForecaster

__all__ = [
    "FALLBACK_TEMP_AIR_C",
    "InjectionForecast",
    "MppForecast",
    "SiteMppForecaster",
    "forecast_mpp",
    "last_valid",
    "persist_ghi",
    "persist_injections",
    "persist_temp_air",
    "persistence_mpp",
]
