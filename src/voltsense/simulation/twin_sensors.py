"""The MPP forecast the simulated loop uses: persistence of the measured weather through the
plants' PV model (:mod:`voltsense.forecast`), on the twin's solar geometry."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from voltsense.forecast import persistence_mpp
from voltsense.loop import MppForecaster
from voltsense.scenario.day import DayInputs

FloatArray = NDArray[np.float64]


def mpp_forecaster(inputs: DayInputs, *, period_s: int) -> MppForecaster:
    """Forecaster of the largest MPP of each plant over the next period [kW].

    The measured ``ghi`` of the last period persists as a clear-sky index (so the forecast
    follows the sun's course over the period), ``temp_air`` persists as is. With
    ``control.mpp_forecast = "clearsky"`` it is the larger of that and the clear-sky bound
    (index 1), so that the setpoint is the QP's safe cap, not the clouded persistence
    forecast (docs/control.md).
    """
    geometry = inputs.day.geometry
    n_t = len(geometry)
    plants = inputs.plants
    albedo = inputs.scenario.weather.albedo
    clear_sky_bound = inputs.scenario.control.mpp_forecast == "clearsky"

    def forecast(ghi: FloatArray, temp_air: FloatArray, second: int) -> FloatArray:
        n_hist = len(ghi)
        future = geometry.take(slice(min(second, n_t - 1), min(second + period_s, n_t)))
        if not np.any(np.asarray(future.ghi_clear) > 0):
            return np.zeros(len(plants))  # the sun is down over the whole period
        past = geometry.take(slice(max(second - n_hist, 0), max(second, 1)))
        if len(past) != n_hist:
            ghi, temp_air = ghi[-len(past) :], temp_air[-len(past) :]

        def mpp(ghi_past: FloatArray) -> FloatArray:
            result = persistence_mpp(
                ghi_past,
                temp_air,
                geometry_past=past,
                geometry_future=future,
                plants=plants,
                albedo=albedo,
            )
            p = np.asarray(result.p_mpp_kw, dtype=float)
            return p.max(axis=0) if p.ndim == 2 and p.shape[0] else np.zeros(len(plants))

        p_hat = mpp(ghi)
        if clear_sky_bound:
            # A clear-sky index of 1 over the period, and never below the persistence
            # forecast (cloud enhancement takes GHI above the clear-sky model).
            p_hat = np.fmax(p_hat, mpp(np.asarray(past.ghi_clear, dtype=float)))
        return p_hat

    return forecast
