"""The MPP forecast the simulated loop uses: persistence of the measured weather through the
plants' PV model (:mod:`voltsense.forecast`), on the twin's solar geometry."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from voltsense.forecast.persistence import persist_ghi_fast, persist_temp_air_fast
from voltsense.forecast.pv_fast import DayMpp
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

    The day's geometry-only terms are computed once, here; each call works on row bounds
    of the day's arrays (:class:`~voltsense.forecast.pv_fast.DayMpp`): the values of
    :func:`~voltsense.forecast.persistence_mpp` on ``geometry.take`` of the two periods.
    """
    geometry = inputs.day.geometry
    n_t = len(geometry)
    n_pv = len(inputs.plants)
    chain = DayMpp(geometry, inputs.plants, albedo=inputs.scenario.weather.albedo)
    ghi_clear = np.asarray(geometry.ghi_clear, dtype=float)
    clear_sky_bound = inputs.scenario.control.mpp_forecast == "clearsky"

    def forecast(ghi: FloatArray, temp_air: FloatArray, second: int) -> FloatArray:
        n_hist = len(ghi)
        f0, f1 = min(second, n_t - 1), min(second + period_s, n_t)
        clear_future = ghi_clear[f0:f1]
        if not (clear_future > 0).any():
            return np.zeros(n_pv)  # the sun is down over the whole period
        p0, p1 = max(second - n_hist, 0), max(second, 1)
        if p1 - p0 != n_hist:
            ghi, temp_air = ghi[-(p1 - p0) :], temp_air[-(p1 - p0) :]
        clear_past = ghi_clear[p0:p1]
        ta = persist_temp_air_fast(temp_air, horizon=f1 - f0)

        def mpp(ghi_past: FloatArray) -> FloatArray:
            g = persist_ghi_fast(ghi_past, ghi_clear=clear_past, ghi_clear_future=clear_future)
            p = chain.p_mpp_kw(g, ta, f0, f1)
            return p.max(axis=0) if p.shape[0] else np.zeros(n_pv)

        p_hat = mpp(ghi)
        if clear_sky_bound:
            # A clear-sky index of 1 over the period, and never below the persistence
            # forecast (cloud enhancement takes GHI above the clear-sky model).
            p_hat = np.fmax(p_hat, mpp(clear_past))
        return p_hat

    return forecast
