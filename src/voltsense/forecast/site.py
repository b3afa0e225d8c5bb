"""The MPP forecast of a real site: the site file's PV plants on the wall clock's sun.

``voltsense run`` has no twin and no scenario day: :class:`SiteMppForecaster` forecasts each
plant's maximum power over the next period from the plants' parameters of the site file
(PVWatts through :func:`~voltsense.forecast.persistence_mpp`, the chain the twin uses) and
the solar geometry of the site's location at the UTC time of the cycle (pvlib solar
position and clear sky, computed once per UTC day at 1-s resolution).

The weather is the site's meteo channels (``GHI`` [W/m²], ``TEMP_AIR`` [°C]) of the last
period. **Without weather** (no channel, or every value of the period missing) the forecast
is the PV model under the clear sky of the location (clear-sky index 1) at
:data:`FALLBACK_TEMP_AIR_C`: the largest power the plants can reach, so the cap errs high
(never curtails for a cloud that is not known), and the robust controller plans with the
most PV the sky allows. Each such forecast is counted (:attr:`SiteMppForecaster.counters`)
and reported through ``on_fallback`` (``run`` logs it as an event).

The sun's time is injectable (``sun_clock``: loop second -> UTC seconds of the sun), so that
a test against ``voltsense emulate`` can show the forecaster the twin's time of day; by
default it is the loop second itself (UTC).
"""

from __future__ import annotations

import datetime as dt
import math
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
import pandas as pd
from numpy.typing import NDArray

from voltsense.errors import ConfigError
from voltsense.forecast.mpp import persistence_mpp
from voltsense.scenario.config import PVPlantSettings, SiteSettings
from voltsense.scenario.weather import SolarGeometry, solar_geometry

__all__ = ["FALLBACK_TEMP_AIR_C", "SiteMppForecaster"]

FloatArray = NDArray[np.float64]

#: Air temperature [°C] the forecast uses when no ``TEMP_AIR`` arrives: cool, so that the
#: PV model's power (which falls with the cell temperature) errs high.
FALLBACK_TEMP_AIR_C = 10.0

_MARGIN_S = 3600  # geometry kept beyond each UTC day, for windows across midnight [s]


class SiteMppForecaster:
    """``(ghi, temp_air, second) -> p_mpp_kw``: the loop's MPP forecaster of a real site.

    Parameters
    ----------
    plants : sequence of PVPlantSettings
        The controllable plants, in setpoint order.
    location : SiteSettings
        Latitude, longitude [°] and altitude [m] of the site.
    period_s : int
        Forecast horizon: the control period [s].
    clear_sky_bound : bool
        The forecast is never below the clear-sky one (``control.mpp_forecast =
        "clearsky"``): the setpoint is the QP's safe cap, not a clouded persistence.
    albedo : float
        Ground albedo [1].
    wind_speed : float
        Wind speed for the cell temperature [m/s].
    sun_clock : callable, optional
        Loop second -> UTC seconds whose sun applies (default: the loop second itself).
    on_fallback : callable, optional
        ``on_fallback(second, what)`` for every forecast without weather (``what`` is
        ``"ghi"`` or ``"temp_air"``).
    """

    def __init__(
        self,
        plants: Sequence[PVPlantSettings],
        *,
        location: SiteSettings,
        period_s: int,
        clear_sky_bound: bool = False,
        albedo: float = 0.25,
        wind_speed: float = 1.0,
        sun_clock: Callable[[int], float] | None = None,
        on_fallback: Callable[[int, str], None] | None = None,
    ) -> None:
        if not (isinstance(period_s, int) and 1 <= period_s <= _MARGIN_S):
            raise ConfigError(f"period_s={period_s!r}; allowed: an integer 1..{_MARGIN_S} [s]")
        self.plants = tuple(plants)
        self.location = location
        self.period_s = period_s
        self.clear_sky_bound = bool(clear_sky_bound)
        self.albedo = float(albedo)
        self.wind_speed = float(wind_speed)
        self.sun_clock = sun_clock
        self.on_fallback = on_fallback
        #: forecasts made; of them without any GHI, without any air temperature.
        self.counters: dict[str, int] = {"forecasts": 0, "no_ghi": 0, "no_temp_air": 0}
        self._day: tuple[dt.date, SolarGeometry, int] | None = None  # date, geometry, t0

    def _geometry(self, start_s: int, n: int) -> SolarGeometry:
        """The geometry of the ``n`` UTC seconds from ``start_s`` (a view of the cached day's
        arrays when it lies in it, which the PV model reuses)."""
        date = dt.datetime.fromtimestamp(start_s, dt.UTC).date()
        if self._day is None or self._day[0] != date:
            t0 = int(dt.datetime(date.year, date.month, date.day, tzinfo=dt.UTC).timestamp())
            t0 -= _MARGIN_S
            index = pd.date_range(
                pd.Timestamp(t0, unit="s", tz="UTC"), periods=86400 + 2 * _MARGIN_S, freq="s"
            )
            self._day = (date, solar_geometry(index, self.location), t0)
        _, day, t0 = self._day
        offset = start_s - t0
        if offset >= 0 and offset + n <= len(day):
            return day.take(slice(offset, offset + n))
        index = pd.date_range(pd.Timestamp(start_s, unit="s", tz="UTC"), periods=n, freq="s")
        return solar_geometry(index, self.location)

    def warm(self, second: int) -> None:
        """Compute the solar geometry of the UTC day of loop second ``second`` now (about
        half a second), so that the first cycle does not spend its budget on it."""
        sun_s = second if self.sun_clock is None else self.sun_clock(second)
        self._geometry(math.floor(sun_s), 1)

    def __call__(self, ghi: FloatArray, temp_air: FloatArray, second: int) -> FloatArray:
        """The largest MPP of each plant over the period from ``second`` [kW].

        Parameters
        ----------
        ghi, temp_air : array (W,)
            Measured weather of the last ``W`` seconds, oldest first (NaN where missing)
            [W/m²], [°C].
        second : int
            Cycle time [s, UTC].
        """
        n_plants = len(self.plants)
        if n_plants == 0:
            return np.zeros(0)
        ghi = np.asarray(ghi, dtype=float).ravel()
        temp_air = np.asarray(temp_air, dtype=float).ravel()
        n_hist = max(len(ghi), 1)
        if len(ghi) == 0:
            ghi, temp_air = np.full(1, math.nan), np.full(1, math.nan)
        sun_s = second if self.sun_clock is None else self.sun_clock(second)
        start = math.floor(sun_s) - n_hist
        geometry = self._geometry(start, n_hist + self.period_s)
        past = geometry.take(slice(0, n_hist))
        future = geometry.take(slice(n_hist, n_hist + self.period_s))
        self.counters["forecasts"] += 1
        if not np.any(np.asarray(future.ghi_clear) > 0):
            return np.zeros(n_plants)  # the sun is down over the whole period
        if not np.isfinite(ghi).any():
            ghi = np.asarray(past.ghi_clear, dtype=float)  # no weather: clear-sky index 1
            self._fallback(second, "ghi")
        if not np.isfinite(temp_air).any():
            temp_air = np.full(n_hist, FALLBACK_TEMP_AIR_C)
            self._fallback(second, "temp_air")

        def mpp(ghi_past: FloatArray) -> FloatArray:
            result = persistence_mpp(
                ghi_past,
                temp_air,
                geometry_past=past,
                geometry_future=future,
                plants=self.plants,
                albedo=self.albedo,
                wind_speed=self.wind_speed,
            )
            p = np.asarray(result.p_mpp_kw, dtype=float)
            return p.max(axis=0) if p.ndim == 2 and p.shape[0] else np.zeros(n_plants)

        p_hat = mpp(ghi)
        if self.clear_sky_bound or not np.isfinite(p_hat).all():
            clear = mpp(np.asarray(past.ghi_clear, dtype=float))
            # the clear sky where the persistence has no number (never a zero cap)
            p_hat = (
                np.fmax(p_hat, clear)
                if self.clear_sky_bound
                else np.where(np.isfinite(p_hat), p_hat, clear)
            )
        return p_hat

    def _fallback(self, second: int, what: str) -> None:
        self.counters[f"no_{what}"] += 1
        if self.on_fallback is not None:
            self.on_fallback(second, what)

    def describe(self) -> dict[str, Any]:
        """JSON-ready: the location and the plants' ratings (for the run log)."""
        loc = self.location
        return {
            "latitude": loc.latitude,
            "longitude": loc.longitude,
            "altitude": loc.altitude,
            "plants": {p.name: {"kwp": p.kwp, "s_kva": p.s_kva} for p in self.plants},
        }
