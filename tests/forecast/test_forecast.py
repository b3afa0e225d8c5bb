"""Persistence forecasts and the MPP forecast through the twin's own PV model."""

from __future__ import annotations

import logging

import numpy as np
import pytest

from voltsense.errors import InputDataError
from voltsense.forecast import (
    forecast_mpp,
    last_valid,
    persist_ghi,
    persist_injections,
    persist_temp_air,
    persistence_mpp,
)
from voltsense.scenario import DaySeries, Scenario, build_series, load_scenario

NAN = np.nan
Noon = tuple[Scenario, DaySeries]


def test_last_valid_skips_gaps_and_averages() -> None:
    h = np.array([[1.0, 5.0, NAN], [2.0, NAN, NAN], [3.0, NAN, NAN]])
    assert np.array_equal(last_valid(h), [3.0, 5.0, NAN], equal_nan=True)
    assert np.array_equal(last_valid(h, average_s=2), [2.5, 5.0, NAN], equal_nan=True)
    assert last_valid(np.array([1.0, 2.0, 4.0]), average_s=3) == pytest.approx(7 / 3)
    with pytest.raises(InputDataError):
        last_valid(h, average_s=0)
    with pytest.raises(InputDataError):
        last_valid(np.zeros((0, 3)))


def test_all_nan_column_is_logged(caplog: pytest.LogCaptureFixture) -> None:
    with caplog.at_level(logging.WARNING):
        f = persist_injections(np.full((5, 2), NAN), np.zeros((5, 2)))
    assert np.all(np.isnan(f.p_kw)) and np.all(f.q_kvar == 0)
    assert "2 column(s) without any valid value" in caplog.text


def test_persistence_of_injections_is_the_last_measurement() -> None:
    rng = np.random.default_rng(0)
    p = rng.normal(size=(300, 5))
    q = rng.normal(size=(300, 5))
    f = persist_injections(p, q)
    assert np.array_equal(f.p_kw, p[-1]) and np.array_equal(f.q_kvar, q[-1])
    assert np.allclose(persist_injections(p, q, average_s=10).p_kw, p[-10:].mean(axis=0))
    assert np.array_equal(persist_temp_air([20.0, 21.0, NAN], horizon=4), [21.0] * 4)


def test_clearsky_index_persistence_follows_the_sun() -> None:
    clear_past = np.linspace(600, 610, 60)
    clear_future = np.linspace(610, 630, 30)
    ghi = 0.5 * clear_past
    got = persist_ghi(ghi, ghi_clear=clear_past, ghi_clear_future=clear_future)
    assert np.allclose(got, 0.5 * clear_future)
    naive = persist_ghi(ghi, ghi_clear=clear_past, ghi_clear_future=clear_future, method="naive")
    assert np.allclose(naive, 305.0)
    # enhancement is capped, night gives the clear sky, no data gives NaN
    capped = persist_ghi(2 * clear_past, ghi_clear=clear_past, ghi_clear_future=clear_future)
    assert np.allclose(capped, 1.3 * clear_future)
    dusk = persist_ghi(np.full(5, 3.0), ghi_clear=np.full(5, 5.0), ghi_clear_future=np.full(3, 4.0))
    assert np.array_equal(dusk, [4.0, 4.0, 4.0])
    assert np.all(
        np.isnan(
            persist_ghi(np.full(5, NAN), ghi_clear=clear_past[:5], ghi_clear_future=clear_future)
        )
    )
    with pytest.raises(InputDataError, match="allowed"):
        persist_ghi(ghi, ghi_clear=clear_past, ghi_clear_future=clear_future, method="magic")  # type: ignore[arg-type]


@pytest.fixture(scope="module")
def noon() -> Noon:
    s = load_scenario(overrides=["time.start_s=39600", "time.duration_s=3600"])
    return s, build_series(s, s.time.date)


def test_perfect_weather_gives_the_true_mpp(noon: Noon) -> None:
    s, day = noon
    sl = slice(1000, 1030)
    p = forecast_mpp(
        day.ghi[sl],
        day.temp_air[sl],
        geometry=day.geometry.take(sl),
        plants=s.controllable_pv,
        wind_speed=day.wind_speed[sl],
        albedo=s.weather.albedo,
    )
    assert np.allclose(p, day.p_mpp_kw[sl], rtol=1e-12, atol=1e-12)


def test_persistence_mpp_on_a_clear_day_is_close(noon: Noon) -> None:
    s, day = noon
    past, future = slice(700, 1000), slice(1000, 1030)
    f = persistence_mpp(
        day.ghi[past],
        day.temp_air[past],
        geometry_past=day.geometry.take(past),
        geometry_future=day.geometry.take(future),
        plants=s.controllable_pv,
        wind_speed=s.weather.wind_speed,
        albedo=s.weather.albedo,
    )
    assert f.p_mpp_kw.shape == (30, 2)
    assert np.allclose(f.ghi, day.ghi[future], rtol=1e-9)  # clear sky: index 1 persists
    assert np.allclose(f.p_mpp_kw, day.p_mpp_kw[future], rtol=2e-3)


def test_numpy_chain_is_bit_for_bit_pvlib(noon: Noon) -> None:
    """The forecast's plain-numpy PV chain (issue 13) equals ``plant_mpp`` exactly: on
    slices of the day (its geometry terms cached per day), on a copy that is no slice, with
    clouds, gaps and a wind series."""
    from voltsense.forecast.pv_fast import plant_mpp_fast
    from voltsense.scenario.pv import plant_mpp

    s, day = noon
    rng = np.random.default_rng(3)
    n = len(day.geometry)
    ghi = day.ghi * rng.uniform(0.0, 1.4, n)
    ghi[rng.integers(0, n, 40)] = NAN
    temp = day.temp_air + rng.normal(0, 2, n)
    wind = rng.uniform(0, 6, n)
    for start in range(0, n - 30, 170):
        sl = slice(start, start + 30)
        geometry = day.geometry.take(sl)
        args = (ghi[sl], temp[sl])
        kwargs = {"plants": s.controllable_pv, "albedo": s.weather.albedo}
        want = plant_mpp(*args, geometry=geometry, wind_speed=wind[sl], **kwargs).p_mpp_kw
        got = plant_mpp_fast(*args, geometry=geometry, wind_speed=wind[sl], **kwargs)
        assert got is not None and np.array_equal(got, want, equal_nan=True)
        copied = day.geometry.take(np.arange(start, start + 30))  # not a view of the day
        got = plant_mpp_fast(*args, geometry=copied, wind_speed=1.0, **kwargs)
        want = plant_mpp(*args, geometry=copied, wind_speed=1.0, **kwargs).p_mpp_kw
        assert got is not None and np.array_equal(got, want, equal_nan=True)
    assert (
        plant_mpp_fast(
            ghi[:3], temp[:2], geometry=day.geometry.take(slice(0, 3)), plants=s.controllable_pv
        )
        is None
    )
