"""PV plant maximum power from ``ghi`` and ``temp_air`` with pvlib, vectorised over time.

The chain, per plant (the same models a pvlib ``ModelChain`` with ``dc_model='pvwatts'``,
``ac_model='pvwatts'``, ``aoi_model='physical'``, ``spectral_model='no_loss'`` uses):

1. solar position (``nrel_numpy``) and extraterrestrial irradiance: :class:`SolarGeometry`;
2. decomposition of ``ghi`` into ``dni`` and ``dhi`` with Erbs (``pvlib.irradiance.erbs``);
3. transposition to the plane of array (``pvlib.irradiance.get_total_irradiance``, Hay-Davies
   by default) and the physical incidence-angle modifier on the beam (``pvlib.iam.physical``);
4. cell temperature (``pvlib.temperature.sapm_cell``, the plant's SAPM parameter set);
5. PVWatts DC power (``pvlib.pvsystem.pvwatts_dc``) less the plant's DC losses;
6. PVWatts inverter (``pvlib.inverter.pvwatts``) with ``pdc0 = s_kva / eta_inv_nom``, which
   caps the AC output at the converter rating ``s_kva``.

Powers are in kW (pvlib's formulas are linear in the nameplate, so kW in gives kW out).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np
import pvlib
from numpy.typing import ArrayLike, NDArray

from voltsense.errors import InputDataError
from voltsense.scenario.config import PVPlantSettings
from voltsense.scenario.weather import SolarGeometry

__all__ = ["PlantOutput", "plant_mpp"]

FloatArray = NDArray[np.float64]
Transposition = Literal["isotropic", "haydavies", "perez", "klucher", "reindl"]


@dataclass(frozen=True)
class PlantOutput:
    """Maximum power of each plant and the intermediate quantities (all ``(T, n_pv)``).

    Attributes
    ----------
    p_mpp_kw : array
        AC-side maximum power (after the converter's limit) [kW].
    p_dc_kw : array
        DC maximum power after DC losses [kW].
    poa_global : array
        Plane-of-array irradiance [W/m²].
    temp_cell : array
        Cell temperature [°C].
    """

    p_mpp_kw: FloatArray
    p_dc_kw: FloatArray
    poa_global: FloatArray
    temp_cell: FloatArray


def _as_series(name: str, a: ArrayLike, n: int) -> FloatArray:
    x = np.asarray(a, dtype=float)
    if x.ndim == 0:
        x = np.full(n, float(x))
    if x.shape != (n,):
        raise InputDataError(f"{name}: expected shape ({n},) like the geometry, got {x.shape}")
    return x


def plant_mpp(
    ghi: ArrayLike,
    temp_air: ArrayLike,
    *,
    geometry: SolarGeometry,
    plants: Sequence[PVPlantSettings],
    wind_speed: ArrayLike = 1.0,
    albedo: float = 0.25,
    transposition: Transposition = "haydavies",
) -> PlantOutput:
    """AC maximum power of each PV plant from global horizontal irradiance and air temperature.

    Parameters
    ----------
    ghi : array (T,)
        Global horizontal irradiance [W/m²]. NaN gives NaN power (nothing is invented).
    temp_air : array (T,) or float
        Air temperature [°C].
    geometry : SolarGeometry
        Solar position at the same ``T`` timestamps
        (:func:`~voltsense.scenario.weather.solar_geometry`).
    plants : sequence of PVPlantSettings
        The plants (nameplate, converter rating, orientation, PVWatts parameters).
    wind_speed : array (T,) or float
        Wind speed for the cell temperature [m/s].
    albedo : float
        Ground albedo [1].
    transposition : {'haydavies', 'isotropic', 'perez', 'klucher', 'reindl'}
        Sky-diffuse transposition model.

    Returns
    -------
    PlantOutput
        Arrays ``(T, n_pv)`` in the order of ``plants``.
    """
    n = len(geometry)
    g = _as_series("ghi", ghi, n)
    ta = _as_series("temp_air", temp_air, n)
    ws = _as_series("wind_speed", wind_speed, n)
    g_pos = np.maximum(g, 0.0)
    erbs = pvlib.irradiance.erbs(g_pos, geometry.zenith, geometry.day_of_year)
    dni = np.nan_to_num(np.asarray(erbs["dni"], dtype=float), nan=0.0)
    dhi = np.nan_to_num(np.asarray(erbs["dhi"], dtype=float), nan=0.0)
    shape = (n, len(plants))
    out = {k: np.zeros(shape) for k in ("p_mpp_kw", "p_dc_kw", "poa_global", "temp_cell")}
    cache: dict[tuple[float, float], tuple[FloatArray, FloatArray]] = {}
    for j, plant in enumerate(plants):
        orientation = (plant.surface_tilt, plant.surface_azimuth)
        if orientation not in cache:
            poa = pvlib.irradiance.get_total_irradiance(
                plant.surface_tilt,
                plant.surface_azimuth,
                geometry.apparent_zenith,
                geometry.azimuth,
                dni,
                g_pos,
                dhi,
                dni_extra=geometry.dni_extra,
                airmass=geometry.airmass_relative,
                albedo=albedo,
                model=transposition,
            )
            aoi = pvlib.irradiance.aoi(
                plant.surface_tilt,
                plant.surface_azimuth,
                geometry.apparent_zenith,
                geometry.azimuth,
            )
            iam = np.nan_to_num(np.asarray(pvlib.iam.physical(aoi), dtype=float), nan=0.0)
            direct = np.nan_to_num(np.asarray(poa["poa_direct"], dtype=float), nan=0.0)
            diffuse = np.nan_to_num(np.asarray(poa["poa_diffuse"], dtype=float), nan=0.0)
            poa_global = np.maximum(direct + diffuse, 0.0)
            effective = np.maximum(direct * iam + diffuse, 0.0)
            cache[orientation] = (poa_global, effective)
        poa_global, effective = cache[orientation]
        params = pvlib.temperature.TEMPERATURE_MODEL_PARAMETERS["sapm"][plant.temperature_model]
        temp_cell = np.asarray(
            pvlib.temperature.sapm_cell(poa_global, ta, ws, **params), dtype=float
        )
        p_dc = np.asarray(
            pvlib.pvsystem.pvwatts_dc(effective, temp_cell, plant.kwp, plant.gamma_pdc),
            dtype=float,
        ) * (1.0 - plant.losses_pct / 100.0)
        p_dc = np.maximum(p_dc, 0.0)
        p_ac = np.asarray(
            pvlib.inverter.pvwatts(p_dc, plant.s_kva / plant.eta_inv_nom, plant.eta_inv_nom),
            dtype=float,
        )
        p_ac = np.clip(p_ac, 0.0, plant.s_kva)
        nan = np.isnan(g) | np.isnan(ta)
        for key, value in (
            ("p_mpp_kw", p_ac),
            ("p_dc_kw", p_dc),
            ("poa_global", poa_global),
            ("temp_cell", temp_cell),
        ):
            col = np.where(nan, np.nan, value)
            out[key][:, j] = col
    return PlantOutput(**out)
