"""Maximum-power forecast of the PV plants from forecast ``ghi`` and ``temp_air``.

The forecast goes through the very model that gives the twin its true maximum power
(:func:`voltsense.scenario.pv.plant_mpp`), so a perfect weather forecast gives the true MPP.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from voltsense.forecast.persistence import persist_ghi, persist_temp_air
from voltsense.forecast.pv_fast import plant_mpp_fast
from voltsense.scenario.config import PVPlantSettings
from voltsense.scenario.pv import plant_mpp
from voltsense.scenario.weather import SolarGeometry

__all__ = ["MppForecast", "forecast_mpp", "persistence_mpp"]

FloatArray = NDArray[np.float64]


def forecast_mpp(
    ghi: ArrayLike,
    temp_air: ArrayLike,
    *,
    geometry: SolarGeometry,
    plants: Sequence[PVPlantSettings],
    wind_speed: ArrayLike = 1.0,
    albedo: float = 0.25,
) -> FloatArray:
    """AC maximum power of each plant for forecast weather, ``(H, n_pv)`` [kW].

    Parameters
    ----------
    ghi, temp_air : array (H,)
        Forecast global horizontal irradiance [W/m²] and air temperature [°C].
    geometry : SolarGeometry
        Solar geometry at the forecast timestamps (``day.geometry.take(slice(...))``).
    plants : sequence of PVPlantSettings
        The plants, in the order of the output's columns.
    wind_speed : array (H,) or float
        Wind speed [m/s].
    albedo : float
        Ground albedo [1].
    """
    # the same chain in plain numpy, bit for bit, with the geometry terms computed once per
    # day (issue 13); pvlib itself for anything it does not cover
    fast = plant_mpp_fast(
        ghi, temp_air, geometry=geometry, plants=plants, wind_speed=wind_speed, albedo=albedo
    )
    if fast is not None:
        return fast
    out = plant_mpp(
        ghi, temp_air, geometry=geometry, plants=plants, wind_speed=wind_speed, albedo=albedo
    )
    return out.p_mpp_kw


@dataclass(frozen=True)
class MppForecast:
    """A persistence weather forecast and the plants' maximum power for it.

    Attributes
    ----------
    ghi, temp_air : array (H,)
        Forecast weather [W/m²], [°C].
    p_mpp_kw : array (H, n_pv)
        Forecast AC maximum power [kW].
    """

    ghi: FloatArray
    temp_air: FloatArray
    p_mpp_kw: FloatArray


def persistence_mpp(
    ghi: ArrayLike,
    temp_air: ArrayLike,
    *,
    geometry_past: SolarGeometry,
    geometry_future: SolarGeometry,
    plants: Sequence[PVPlantSettings],
    method: Literal["clearsky_index", "naive"] = "clearsky_index",
    average_s: int = 1,
    wind_speed: ArrayLike = 1.0,
    albedo: float = 0.25,
) -> MppForecast:
    """Persistence forecast of ``ghi`` and ``temp_air`` and the MPP that follows from it.

    Parameters
    ----------
    ghi, temp_air : array (W,)
        Measured weather of the recent seconds, oldest first.
    geometry_past, geometry_future : SolarGeometry
        Solar geometry (with clear sky) at the measured and at the forecast seconds.
    plants : sequence of PVPlantSettings
        The plants.
    method : {'clearsky_index', 'naive'}
        How ``ghi`` persists (:func:`~voltsense.forecast.persistence.persist_ghi`).
    average_s : int
        Seconds averaged at the end of the history.
    wind_speed : array (H,) or float
        Wind speed over the horizon [m/s].
    albedo : float
        Ground albedo [1].
    """
    g = persist_ghi(
        ghi,
        ghi_clear=geometry_past.ghi_clear,
        ghi_clear_future=geometry_future.ghi_clear,
        method=method,
        average_s=average_s,
    )
    ta = persist_temp_air(temp_air, horizon=len(geometry_future), average_s=average_s)
    p = forecast_mpp(
        g, ta, geometry=geometry_future, plants=plants, wind_speed=wind_speed, albedo=albedo
    )
    return MppForecast(ghi=g, temp_air=ta, p_mpp_kw=p)
