"""Forecasts the controller uses: persistence of injections and weather, PV maximum power."""

from voltsense.forecast.mpp import MppForecast, forecast_mpp, persistence_mpp
from voltsense.forecast.persistence import (
    InjectionForecast,
    last_valid,
    persist_ghi,
    persist_injections,
    persist_temp_air,
)

__all__ = [
    "InjectionForecast",
    "MppForecast",
    "forecast_mpp",
    "last_valid",
    "persist_ghi",
    "persist_injections",
    "persist_temp_air",
    "persistence_mpp",
]
