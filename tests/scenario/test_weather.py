"""Weather: pvlib clear sky at the site, seeded clouds with bounded ramps, air temperature."""

from __future__ import annotations

import dataclasses
import datetime as dt

import numpy as np
import pandas as pd
import pvlib
import pytest

from voltsense.scenario import SiteSettings
from voltsense.scenario.config import WeatherSettings
from voltsense.scenario.weather import (
    air_temperature,
    cloud_index,
    day_index,
    solar_geometry,
    sun_shape,
)

SITE = SiteSettings()
DAY = dt.date(2022, 7, 18)
CLOUDY = WeatherSettings(sky="cloudy")


def test_day_index_is_86400_utc_seconds() -> None:
    idx = day_index(DAY)
    assert len(idx) == 86400 and str(idx.tz) == "UTC"
    assert idx[0] == pd.Timestamp("2022-07-18T00:00:00Z")
    assert (idx[1] - idx[0]) == pd.Timedelta(seconds=1)
    w = day_index(DAY, start_s=3600, duration_s=60)
    assert w[0] == pd.Timestamp("2022-07-18T01:00:00Z") and len(w) == 60


def test_clear_sky_is_pvlibs_location_clear_sky() -> None:
    idx = day_index(DAY)[::60]
    geo = solar_geometry(idx, SITE)
    ref = pvlib.location.Location(46.518, 6.565, altitude=400).get_clearsky(idx)
    assert np.allclose(geo.ghi_clear, ref["ghi"].to_numpy(), rtol=1e-9, atol=1e-9)
    assert np.allclose(geo.dni_clear, ref["dni"].to_numpy(), rtol=1e-9, atol=1e-9)
    # July at Lausanne: solar noon near 11:30 UTC, ghi peak 800-1000 W/m2
    noon = idx[int(np.argmax(geo.ghi_clear))]
    assert 11.0 < noon.hour + noon.minute / 60 < 12.0
    assert 800 < geo.ghi_clear.max() < 1000
    fixed = solar_geometry(idx, SITE, linke_turbidity=2.0)
    assert fixed.ghi_clear.max() > geo.ghi_clear.max()  # cleaner air, more sun
    assert np.all(geo.ghi_clear >= 0) and not geo.ghi_clear.flags.writeable


def test_geometry_take_slices_every_array() -> None:
    geo = solar_geometry(day_index(DAY)[:600], SITE)
    part = geo.take(slice(100, 130))
    assert len(part) == 30 and part.index[0] == geo.index[100]
    for f in dataclasses.fields(geo):
        if f.name != "index":
            assert np.array_equal(getattr(part, f.name), getattr(geo, f.name)[100:130])


def test_sun_shape_peaks_at_one_at_solar_noon() -> None:
    idx = day_index(DAY)
    s = sun_shape(idx, SITE)
    assert s.max() == pytest.approx(1.0) and s.min() == 0.0
    assert abs(np.argmax(s) / 3600 - 11.5) < 0.5


def test_cloud_index_is_seeded() -> None:
    a = cloud_index(86400, np.random.default_rng(4), CLOUDY)
    b = cloud_index(86400, np.random.default_rng(4), CLOUDY)
    c = cloud_index(86400, np.random.default_rng(5), CLOUDY)
    assert np.array_equal(a, b) and not np.array_equal(a, c)


def test_cloud_cover_depth_and_enhancement() -> None:
    kts = [cloud_index(86400, np.random.default_rng(s), CLOUDY) for s in range(8)]
    kt = np.concatenate(kts)
    shaded = kt < 0.9
    assert shaded.mean() == pytest.approx(CLOUDY.cloud_cover, abs=0.08)
    assert kt.min() >= 0.02 and kt.min() < CLOUDY.cloud_kt_max
    assert kt.max() <= 1.0 + CLOUDY.enhancement_max
    assert np.mean(kt > 1.02) > 0.002  # cloud enhancement happens, briefly
    assert np.mean(kt > 1.02) < 0.1


def test_cloud_ramps_are_bounded_by_the_documented_rate() -> None:
    s = CLOUDY
    days = [cloud_index(86400, np.random.default_rng(k), s) for k in range(8)]
    depth = 1.0 - min(s.cloud_kt_min, s.cloud_kt_max)
    edge = depth * np.pi / (2 * s.edge_ramp_s_min)
    enhancement = s.enhancement_max * np.pi / (2 * s.edge_ramp_s_min)
    noise = 4 * s.cloud_kt_noise * np.sqrt(2 / 20.0)  # OU 1-s change, 4 sigma
    ramps = np.concatenate([np.abs(np.diff(kt)) for kt in days])
    assert ramps.max() <= edge + enhancement + noise
    assert np.quantile(ramps, 0.9999) > 0.2 * edge  # steep edges do occur
    # clear spells are truly clear
    assert np.mean(np.concatenate(days) == 1.0) > 0.3


def test_no_clouds_when_cover_is_zero() -> None:
    kt = cloud_index(1000, np.random.default_rng(0), dataclasses.replace(CLOUDY, cloud_cover=0.0))
    assert np.all(kt == 1.0)


def test_air_temperature_cycle() -> None:
    w = WeatherSettings(sky="clear", temp_air_min_c=15.0, temp_air_max_c=30.0)
    idx = day_index(DAY)
    t = air_temperature(idx, w, timezone="Europe/Zurich")
    assert t.min() == pytest.approx(15.0, abs=1e-6) and t.max() == pytest.approx(30.0, abs=1e-6)
    local = idx.tz_convert("Europe/Zurich")
    hours = local.hour + local.minute / 60
    assert hours[np.argmax(t)] == pytest.approx(15.5, abs=0.02)
    assert hours[np.argmin(t)] == pytest.approx(5.5, abs=0.02)
    assert np.abs(np.diff(t)).max() < 0.01  # smooth, no jump at midnight
