"""Weather at the site: solar geometry, pvlib clear sky, seeded cloud transients, air temperature.

Cloud model (``weather.sky = "cloudy"``)
----------------------------------------
The clear-sky index ``kt = ghi / ghi_clear`` alternates between clear spells (``kt = 1``) and
cloud passages, a two-state semi-Markov process:

* cloud passages last a log-normal time (median ``cloud_duration_s``, log-std 0.8); clear
  spells last a log-normal time whose mean makes the long-run cloud share ``cloud_cover``;
* under a cloud ``kt`` sits at a level drawn uniformly in ``[cloud_kt_min, cloud_kt_max]``
  (its optical depth) plus an Ornstein-Uhlenbeck fluctuation (std ``cloud_kt_noise``, 20 s);
* each cloud edge is a raised-cosine transition whose transit time is drawn log-uniformly in
  ``[edge_ramp_s_min, edge_ramp_s_max]``; the steepest ramp of an edge of depth ``d`` and
  transit ``r`` is ``d·π/(2r)`` per second, so the defaults (``d ≤ 0.75``, ``r ≥ 8 s``) give at
  most about 15 % of clear sky per second, ~130 W/m²/s at noon in July — the order of the
  largest 1-s ramps seen by a single pyranometer;
* half of the edges come with cloud enhancement: a bump of height up to ``enhancement_max``
  just outside the cloud, lasting two to four edge transits.

The index multiplies pvlib's clear-sky ``ghi``. Everything is drawn from the generator passed
in, so the same seed gives the same clouds, bit for bit.
"""

from __future__ import annotations

import dataclasses
import datetime as dt
from dataclasses import dataclass

import numpy as np
import pandas as pd
import pvlib
from numpy.typing import NDArray

from voltsense.scenario.config import SiteSettings, WeatherSettings
from voltsense.scenario.profiles import local_hours, ou_process

__all__ = [
    "SolarGeometry",
    "air_temperature",
    "cloud_index",
    "day_index",
    "solar_geometry",
    "sun_shape",
]

FloatArray = NDArray[np.float64]


def day_index(date: dt.date, *, start_s: int = 0, duration_s: int = 86400) -> pd.DatetimeIndex:
    """The 1-s UTC index of a window of ``date`` (default: the whole day, 86 400 samples)."""
    start = pd.Timestamp(date, tz="UTC") + pd.Timedelta(seconds=start_s)
    return pd.date_range(start, periods=duration_s, freq="1s", name="timestamp")


@dataclass(frozen=True)
class SolarGeometry:
    """Sun position and clear sky at the site, one value per timestamp (all arrays ``(T,)``).

    Attributes
    ----------
    index : pandas.DatetimeIndex
        UTC timestamps.
    zenith, apparent_zenith, azimuth : array
        Solar angles [°] (pvlib ``nrel_numpy``), azimuth clockwise from north.
    dni_extra : array
        Extraterrestrial normal irradiance [W/m²].
    airmass_relative : array
        Relative air mass (Kasten-Young, from the apparent zenith) [1].
    day_of_year : array
        Day of year (for the decomposition model) [1].
    ghi_clear, dni_clear, dhi_clear : array
        Clear-sky irradiance [W/m²].
    """

    index: pd.DatetimeIndex
    zenith: FloatArray
    apparent_zenith: FloatArray
    azimuth: FloatArray
    dni_extra: FloatArray
    airmass_relative: FloatArray
    day_of_year: FloatArray
    ghi_clear: FloatArray
    dni_clear: FloatArray
    dhi_clear: FloatArray

    def __len__(self) -> int:
        return len(self.index)

    def take(self, which: slice | NDArray[np.integer]) -> SolarGeometry:
        """The geometry at a subset of the timestamps (a slice or integer positions)."""
        values = {
            f.name: getattr(self, f.name)[which]
            for f in dataclasses.fields(self)
            if f.name != "index"
        }
        return SolarGeometry(index=self.index[which], **values)


def _readonly(a: FloatArray | pd.Series) -> FloatArray:
    out = np.array(a, dtype=float)
    out.flags.writeable = False
    return out


def solar_geometry(
    index: pd.DatetimeIndex,
    site: SiteSettings,
    *,
    clearsky_model: str = "ineichen",
    linke_turbidity: float | str = "climatology",
) -> SolarGeometry:
    """Solar position and pvlib clear sky (``Location.get_clearsky``) at the site.

    Parameters
    ----------
    index : pandas.DatetimeIndex
        Tz-aware timestamps.
    site : SiteSettings
        Latitude, longitude [°] and altitude [m].
    clearsky_model : {'ineichen', 'haurwitz', 'simplified_solis'}
        pvlib clear-sky model.
    linke_turbidity : float or 'climatology'
        Linke turbidity for Ineichen; ``'climatology'`` uses pvlib's monthly maps.

    Returns
    -------
    SolarGeometry
    """
    location = pvlib.location.Location(
        site.latitude, site.longitude, tz="UTC", altitude=site.altitude
    )
    solpos = location.get_solarposition(index, method="nrel_numpy")
    dni_extra = pvlib.irradiance.get_extra_radiation(index)
    kwargs: dict[str, object] = {}
    if clearsky_model == "ineichen" and linke_turbidity != "climatology":
        kwargs["linke_turbidity"] = float(linke_turbidity)
    clear = location.get_clearsky(
        index, model=clearsky_model, solar_position=solpos, dni_extra=dni_extra, **kwargs
    )
    airmass = pvlib.atmosphere.get_relative_airmass(solpos["apparent_zenith"].to_numpy())
    return SolarGeometry(
        index=index,
        zenith=_readonly(solpos["zenith"]),
        apparent_zenith=_readonly(solpos["apparent_zenith"]),
        azimuth=_readonly(solpos["azimuth"]),
        dni_extra=_readonly(dni_extra),
        airmass_relative=_readonly(np.nan_to_num(airmass, nan=0.0)),
        day_of_year=_readonly(index.dayofyear.to_numpy(dtype=float)),
        ghi_clear=_readonly(clear["ghi"].fillna(0.0).clip(lower=0.0)),
        dni_clear=_readonly(clear["dni"].fillna(0.0).clip(lower=0.0)),
        dhi_clear=_readonly(clear["dhi"].fillna(0.0).clip(lower=0.0)),
    )


def sun_shape(index: pd.DatetimeIndex, site: SiteSettings) -> FloatArray:
    """Cosine of the solar zenith, clipped at 0 and scaled to a daily peak of 1 ``(T,)``.

    A smooth proxy of aggregate PV output upstream (it shapes the slack voltage's daily
    swing); computed every 60 s and interpolated, which is exact to ~1e-6 for this purpose.
    """
    n = len(index)
    coarse = index[::60].append(index[-1:]) if n > 1 else index
    solpos = pvlib.solarposition.get_solarposition(
        coarse, site.latitude, site.longitude, altitude=site.altitude, method="nrel_numpy"
    )
    mu = np.maximum(np.cos(np.radians(solpos["zenith"].to_numpy(dtype=float))), 0.0)
    x = np.interp(np.arange(n, dtype=float), np.r_[np.arange(0, n, 60), n - 1][: mu.size], mu)
    peak = float(x.max())
    return x / peak if peak > 0 else x


def _raised_cosine(x: FloatArray) -> FloatArray:
    """0 for x <= 0, 1 for x >= 1, a half cosine in between."""
    return 0.5 - 0.5 * np.cos(np.pi * np.clip(x, 0.0, 1.0))


def cloud_index(n: int, rng: np.random.Generator, settings: WeatherSettings) -> FloatArray:
    """Seeded clear-sky index ``kt`` (``(n,)``, 1-s steps) with cloud transients.

    See the module docstring for the model. ``kt`` is 1 in clear spells.

    Parameters
    ----------
    n : int
        Number of 1-s samples.
    rng : numpy.random.Generator
        The only source of randomness.
    settings : WeatherSettings
        Cloud cover, durations, depths, edge transits, enhancement, in-cloud noise.

    Returns
    -------
    array (n,)
    """
    s = settings
    t = np.arange(n, dtype=float)
    kt = np.ones(n)
    cover = s.cloud_cover
    if cover <= 0.0 or n == 0:
        return kt
    sigma = 0.8
    mean_cloud = s.cloud_duration_s * np.exp(sigma**2 / 2)
    mean_clear = mean_cloud * (1.0 - cover) / cover
    median_clear = mean_clear / np.exp(sigma**2 / 2)
    inside = np.zeros(n)  # 1 inside a cloud (soft at the edges), for the in-cloud noise
    # Start at a random phase of the alternation.
    clock = -rng.uniform(0.0, mean_clear + mean_cloud)
    while clock < n:
        clock += rng.lognormal(np.log(median_clear), sigma)
        duration = rng.lognormal(np.log(s.cloud_duration_s), sigma)
        level = rng.uniform(s.cloud_kt_min, s.cloud_kt_max)
        r_in, r_out = np.exp(
            rng.uniform(np.log(s.edge_ramp_s_min), np.log(s.edge_ramp_s_max), size=2)
        )
        enh = rng.uniform(0.0, s.enhancement_max, size=2) * (rng.random(2) < 0.5)
        enh_len = rng.uniform(2.0, 4.0, size=2)
        start, end = clock, clock + duration
        clock = end
        r_in = min(r_in, duration / 2)
        r_out = min(r_out, duration / 2)
        lo = int(max(0.0, np.floor(start - 4 * r_in * 2)))
        hi = int(min(n, np.ceil(end + 4 * r_out * 2) + 1))
        if hi <= 0 or lo >= n or hi <= lo:
            continue
        tt = t[lo:hi]
        # depth profile: 0 outside, 1 inside, raised-cosine edges centred on start / end
        w = _raised_cosine((tt - (start - r_in / 2)) / r_in) * (
            1.0 - _raised_cosine((tt - (end - r_out / 2)) / r_out)
        )
        kt[lo:hi] -= (1.0 - level) * w
        inside[lo:hi] = np.maximum(inside[lo:hi], w)
        # cloud enhancement just outside the edges (sin bump of height enh)
        for edge, r, e, m, direction in (
            (start - r_in / 2, r_in, enh[0], enh_len[0], -1.0),
            (end + r_out / 2, r_out, enh[1], enh_len[1], 1.0),
        ):
            if e <= 0.0:
                continue
            u = direction * (tt - edge) / (m * r)
            bump = np.where((u > 0.0) & (u < 1.0), np.sin(np.pi * u), 0.0)
            kt[lo:hi] += e * bump * (1.0 - w)
    if s.cloud_kt_noise > 0.0:
        kt += inside * ou_process(n, rng, sigma=s.cloud_kt_noise, tau_s=20.0)
    return np.clip(kt, 0.02, 1.0 + s.enhancement_max)


def air_temperature(
    index: pd.DatetimeIndex, settings: WeatherSettings, *, timezone: str
) -> FloatArray:
    """Daily air-temperature cycle [°C]: half-cosine rise from the minimum to the maximum.

    The minimum is at ``temp_air_min_hour`` and the maximum at ``temp_air_max_hour`` of the
    local clock; the fall from the maximum to the next minimum is a half cosine too.
    """
    s = settings
    h = local_hours(index, timezone)
    rise = s.temp_air_max_hour - s.temp_air_min_hour
    fall = 24.0 - rise
    since_min = np.mod(h - s.temp_air_min_hour, 24.0)
    amp = s.temp_air_max_c - s.temp_air_min_c
    rising = since_min <= rise
    frac = np.where(rising, since_min / rise, 1.0 - (since_min - rise) / fall)
    return s.temp_air_min_c + amp * _raised_cosine(frac)
