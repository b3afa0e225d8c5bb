"""The loop's MPP forecast on row bounds of the day (issue 13) equals the geometry-slicing one."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from voltsense.forecast import persistence_mpp
from voltsense.forecast.persistence import (
    persist_ghi,
    persist_ghi_fast,
    persist_temp_air,
    persist_temp_air_fast,
)
from voltsense.forecast.pv_fast import DayMpp, plant_mpp_fast
from voltsense.scenario import load_scenario
from voltsense.scenario.day import DayInputs, build_day
from voltsense.simulation.twin_sensors import mpp_forecaster

NAN = np.nan
PERIOD = 30
# 05:00-07:00 UTC: the sunrise, the first daytime cycles and the low-sun edge cases
MORNING = ["time.start_s=18000", "time.duration_s=7200"]


def _inputs(*extra: str) -> DayInputs:
    s = load_scenario(overrides=[*MORNING, *extra])
    return build_day(s, bus_names=tuple(f"B{k:02d}" for k in range(1, 15)))


def _sliced_forecaster(inputs: DayInputs, period_s: int):  # type: ignore[no-untyped-def]
    """The forecaster as it was: two ``geometry.take`` and ``persistence_mpp`` per call."""
    geometry = inputs.day.geometry
    n_t = len(geometry)
    plants = inputs.plants
    albedo = inputs.scenario.weather.albedo
    clear_sky_bound = inputs.scenario.control.mpp_forecast == "clearsky"

    def forecast(ghi: np.ndarray, temp_air: np.ndarray, second: int) -> np.ndarray:
        n_hist = len(ghi)
        future = geometry.take(slice(min(second, n_t - 1), min(second + period_s, n_t)))
        if not np.any(np.asarray(future.ghi_clear) > 0):
            return np.zeros(len(plants))
        past = geometry.take(slice(max(second - n_hist, 0), max(second, 1)))
        if len(past) != n_hist:
            ghi, temp_air = ghi[-len(past) :], temp_air[-len(past) :]

        def mpp(ghi_past: np.ndarray) -> np.ndarray:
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
            p_hat = np.fmax(p_hat, mpp(np.asarray(past.ghi_clear, dtype=float)))
        return p_hat

    return forecast


def _weather(inputs: DayInputs) -> tuple[np.ndarray, np.ndarray]:
    """The day's weather with clouds, enhancement, negative readings and gaps."""
    rng = np.random.default_rng(13)
    day = inputs.day
    n = len(day.geometry)
    ghi = np.asarray(day.ghi, dtype=float) * rng.uniform(0.0, 1.5, n) - rng.uniform(0, 3, n)
    ghi[rng.integers(0, n, 200)] = NAN
    temp = np.asarray(day.temp_air, dtype=float) + rng.normal(0, 2, n)
    temp[rng.integers(0, n, 100)] = NAN
    return ghi, temp


@pytest.mark.parametrize("mode", ["persistence", "clearsky"])
def test_forecaster_on_row_bounds_is_bit_for_bit_the_sliced_one(mode: str) -> None:
    inputs = _inputs(f"control.mpp_forecast={mode}")
    ghi, temp = _weather(inputs)
    new, old = mpp_forecaster(inputs, period_s=PERIOD), _sliced_forecaster(inputs, PERIOD)
    n = len(ghi)
    seconds = [*range(0, n, PERIOD), 7, n - 1, n - 10]
    for second in seconds:
        lo = max(second - PERIOD, 0)
        for start in (lo, max(second - 5, 0)):  # a full and a short history
            args = (ghi[start:second], temp[start:second], second)
            if second == start:
                continue
            want, got = old(*args), new(*args)
            assert np.array_equal(got, want, equal_nan=True), second


def test_day_mpp_with_several_planes_and_thermal_models() -> None:
    inputs = _inputs()
    geometry = inputs.day.geometry
    base = inputs.plants[0]
    plants = [
        base,
        dataclasses.replace(base, name="E", surface_azimuth=90.0, kwp=7.0, s_kva=6.5),
        dataclasses.replace(base, name="roof", temperature_model="close_mount_glass_glass"),
        dataclasses.replace(base, name="W", surface_tilt=35.0, surface_azimuth=270.0),
    ]
    chain = DayMpp(geometry, plants, albedo=0.2)
    ghi, temp = _weather(inputs)
    for start in range(0, len(geometry) - PERIOD, 97):
        stop = start + PERIOD
        rows = slice(start, stop)
        want = plant_mpp_fast(
            ghi[rows], temp[rows], geometry=geometry.take(rows), plants=plants, albedo=0.2
        )
        got = chain.p_mpp_kw(ghi[rows], temp[rows], start, stop)
        assert want is not None and np.array_equal(got, want, equal_nan=True)
    assert DayMpp(geometry, [], albedo=0.2).p_mpp_kw(ghi[:3], temp[:3], 0, 3).shape == (3, 0)


def test_fast_persistence_equals_the_general_one() -> None:
    rng = np.random.default_rng(5)
    clear = rng.uniform(0.0, 60.0, (400, 12))
    ghi = clear * rng.uniform(-0.2, 1.6, clear.shape)
    ghi[rng.random(clear.shape) < 0.1] = NAN
    future = rng.uniform(0, 50, 7)
    for g, gc in zip(ghi, clear, strict=True):
        want = persist_ghi(g, ghi_clear=gc, ghi_clear_future=future)
        got = persist_ghi_fast(g, ghi_clear=gc, ghi_clear_future=future)
        assert np.array_equal(got, want, equal_nan=True)
        want = persist_temp_air(g, horizon=4)
        assert np.array_equal(persist_temp_air_fast(g, horizon=4), want, equal_nan=True)
