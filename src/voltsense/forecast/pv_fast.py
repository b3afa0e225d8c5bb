"""The PV chain of :func:`voltsense.scenario.pv.plant_mpp` in plain numpy, for short horizons.

The simulated loop forecasts a 30-s horizon every cycle; through pvlib that is ~0.3 ms of
per-call overhead for 30 numbers (issue 13). This module evaluates the same formulas with the
same numpy operations in the same order (pvlib's Erbs, Hay-Davies, physical IAM, SAPM cell
temperature, PVWatts DC and inverter), so its results are bit-for-bit those of
``plant_mpp`` (tested on whole days), and computes the terms that depend on the solar geometry
alone (angle of incidence, its IAM, the projection ratio) once per day: a horizon that is a
slice of a day's geometry reuses them.

Only the configuration the forecast uses is covered (Hay-Davies transposition, SAPM
temperature, 1-D inputs); anything else returns None and the caller uses ``plant_mpp``.
"""

from __future__ import annotations

import weakref
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import pvlib
from numpy.typing import ArrayLike, NDArray

from voltsense.scenario.config import PVPlantSettings
from voltsense.scenario.weather import SolarGeometry

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class _Erbs:
    """Geometry-only terms of ``pvlib.irradiance.erbs`` (rows of a day)."""

    i0h: FloatArray  # dni_extra(doy) * max(cos zenith, 0.065)
    cos_zenith: FloatArray
    high_sun_bad: NDArray[np.bool_]  # zenith > 87


@dataclass(frozen=True)
class _Orientation:
    """Geometry-only terms of the transposition and the IAM for one orientation."""

    rb: FloatArray  # Hay-Davies projection ratio
    cos_aoi: FloatArray  # cos(radians(aoi)), for the beam on the plane
    iam: FloatArray  # physical IAM, NaN -> 0
    term2: float  # 0.5 (1 + cosd(tilt))
    ground: float  # (1 - cos(radians(tilt))), the ground-view factor before * 0.5


def _erbs_terms(zenith: FloatArray, day_of_year: FloatArray) -> _Erbs:
    dni_extra = pvlib.irradiance.get_extra_radiation(day_of_year)
    cos_zenith = np.cos(np.radians(zenith))
    return _Erbs(
        i0h=dni_extra * np.maximum(cos_zenith, 0.065),
        cos_zenith=cos_zenith,
        high_sun_bad=zenith > 87,
    )


def _orientation_terms(
    tilt: float, azimuth: float, apparent_zenith: FloatArray, sun_azimuth: FloatArray
) -> _Orientation:
    projection = pvlib.irradiance.aoi_projection(tilt, azimuth, apparent_zenith, sun_azimuth)
    cos_tt = np.maximum(projection, 0)
    rb = cos_tt / np.maximum(np.cos(np.radians(apparent_zenith)), 0.01745)
    aoi = pvlib.irradiance.aoi(tilt, azimuth, apparent_zenith, sun_azimuth)
    iam = np.nan_to_num(np.asarray(pvlib.iam.physical(aoi), dtype=float), nan=0.0)
    return _Orientation(
        rb=np.asarray(rb, dtype=float),
        cos_aoi=np.cos(np.radians(aoi)),
        iam=iam,
        term2=0.5 * (1 + pvlib.tools.cosd(tilt)),
        ground=float(1 - np.cos(np.radians(tilt))),
    )


class _DayTerms:
    """The geometry-only terms of a whole day (arrays by name), computed on first use."""

    def __init__(self, arrays: dict[str, FloatArray], *, cached: bool) -> None:
        # a cached day holds its arrays weakly: the cache must not keep a day alive
        self._arrays: dict[str, Any] = (
            {k: weakref.ref(v) for k, v in arrays.items()} if cached else dict(arrays)
        )
        self._cached = cached
        self.erbs = _erbs_terms(arrays["zenith"], arrays["day_of_year"])
        self.orientations: dict[tuple[float, float], _Orientation] = {}

    def _array(self, name: str) -> FloatArray:
        a = self._arrays[name]() if self._cached else self._arrays[name]
        assert a is not None  # alive: the horizon that asked is a view of it
        return np.asarray(a)

    def orientation(self, tilt: float, azimuth: float) -> _Orientation:
        key = (tilt, azimuth)
        if key not in self.orientations:
            self.orientations[key] = _orientation_terms(
                tilt, azimuth, self._array("apparent_zenith"), self._array("azimuth")
            )
        return self.orientations[key]


# Day terms by the identity of the day's zenith array (a horizon's arrays are views of it).
_DAYS: dict[int, tuple[Any, _DayTerms]] = {}
_FIELDS = ("zenith", "apparent_zenith", "azimuth", "day_of_year")


def _arrays(geometry: SolarGeometry) -> dict[str, FloatArray]:
    return {name: np.asarray(getattr(geometry, name), dtype=float) for name in _FIELDS}


def _slice_of_day(geometry: SolarGeometry) -> tuple[_DayTerms, slice] | None:
    """The day whose arrays the horizon's are one contiguous slice of, and where; or None."""
    parts = _arrays(geometry)
    bases: dict[str, FloatArray] = {}
    for name, part in parts.items():
        base = part.base
        if not isinstance(base, np.ndarray) or base.ndim != 1 or part.ndim != 1:
            return None
        if base.dtype != np.float64 or part.strides != base.strides:
            return None
        bases[name] = base
    base = bases["zenith"]
    offset = parts["zenith"].ctypes.data - base.ctypes.data
    if offset % base.itemsize:
        return None
    start = offset // base.itemsize
    rows = slice(start, start + parts["zenith"].size)
    for name, part in parts.items():  # every field the same slice of the same day
        whole = bases[name]
        if whole.shape != base.shape or part.ctypes.data != whole[rows].ctypes.data:
            return None
    key = id(base)
    hit = _DAYS.get(key)
    if hit is None or hit[0]() is not base:

        def forget(_: Any) -> None:
            _DAYS.pop(key, None)

        try:
            ref = weakref.ref(base, forget)
        except TypeError:
            return None
        hit = (ref, _DayTerms(bases, cached=True))
        _DAYS[key] = hit
    return hit[1], rows


_BIG = float(np.finfo(np.float64).max)


def _nan_to_zero(x: FloatArray) -> FloatArray:
    """``np.nan_to_num(x, nan=0.0)`` (infinities to ±max) without its per-call overhead."""
    if np.isfinite(x).all():
        return x  # nothing to replace (the common case): the values as they are
    out = np.where(np.isnan(x), 0.0, x)
    if not np.isfinite(out).all():
        out = np.clip(out, -_BIG, _BIG)
    return out


def _series(a: ArrayLike, n: int) -> FloatArray | None:
    x = np.asarray(a, dtype=float)
    if x.ndim == 0:
        x = np.full(n, float(x))
    return x if x.shape == (n,) else None


def plant_mpp_fast(
    ghi: ArrayLike,
    temp_air: ArrayLike,
    *,
    geometry: SolarGeometry,
    plants: Sequence[PVPlantSettings],
    wind_speed: ArrayLike = 1.0,
    albedo: float = 0.25,
) -> FloatArray | None:
    """``plant_mpp(...).p_mpp_kw`` (Hay-Davies), bit for bit; None where not covered."""
    n = len(geometry)
    g = _series(ghi, n)
    ta = _series(temp_air, n)
    ws = _series(wind_speed, n)
    if g is None or ta is None or ws is None:
        return None
    found = _slice_of_day(geometry)
    if found is None:
        day = _DayTerms(_arrays(geometry), cached=False)
        rows = slice(0, n)
    else:
        day, rows = found
    plan = _Plan(plants)
    return _chain(g, ta, ws, day, rows, np.asarray(geometry.dni_extra), plan, albedo)


class _Plan:
    """The plants' constants as vectors along the plants, and which plants share a plane
    (orientation) and a thermal model (plane and SAPM parameters): the horizon's
    arithmetic is done once per distinct plane and thermal model, then for all plants at
    once by broadcasting (elementwise, so each value is the per-plant loop's)."""

    def __init__(self, plants: Sequence[PVPlantSettings]) -> None:
        self.n = len(plants)
        self.planes: list[tuple[float, float]] = []
        thermals: list[tuple[int, str]] = []
        plane_of, thermal_of = [], []
        for plant in plants:
            plane = (plant.surface_tilt, plant.surface_azimuth)
            if plane not in self.planes:
                self.planes.append(plane)
            thermal = (self.planes.index(plane), plant.temperature_model)
            if thermal not in thermals:
                thermals.append(thermal)
            plane_of.append(self.planes.index(plane))
            thermal_of.append(thermals.index(thermal))
        sapm = pvlib.temperature.TEMPERATURE_MODEL_PARAMETERS["sapm"]
        self.thermals = [(k, sapm[model]) for k, model in thermals]
        self.plane_of = np.array(plane_of, dtype=np.intp)
        self.thermal_of = np.array(thermal_of, dtype=np.intp)
        vec = np.array
        self.kwp = vec([p.kwp for p in plants], dtype=float)
        self.gamma = vec([p.gamma_pdc for p in plants], dtype=float)
        self.keep = vec([1.0 - p.losses_pct / 100.0 for p in plants], dtype=float)
        self.pdc0 = vec([p.s_kva / p.eta_inv_nom for p in plants], dtype=float)
        self.eta_scale = vec([p.eta_inv_nom / 0.9637 for p in plants], dtype=float)
        self.pac0 = vec([p.eta_inv_nom * (p.s_kva / p.eta_inv_nom) for p in plants], dtype=float)
        self.s_kva = vec([p.s_kva for p in plants], dtype=float)


def _columns(parts: list[FloatArray], of: NDArray[np.intp]) -> FloatArray:
    """``(H, n_pv)``: for each plant the column of its plane's (or thermal model's) series;
    one distinct series broadcasts as ``(H, 1)``."""
    if len(parts) == 1:
        return parts[0][:, None]
    return np.column_stack([parts[k] for k in of])


def _chain(
    g: FloatArray,
    ta: FloatArray,
    ws: FloatArray,
    day: _DayTerms,
    rows: slice,
    dni_extra: FloatArray,
    plan: _Plan,
    albedo: float,
) -> FloatArray:
    """The PV chain on rows ``rows`` of ``day`` (``g``, ``ta``, ``ws``, ``dni_extra`` those
    rows' values), ``(H, n_pv)`` [kW]: pvlib's operations in pvlib's order."""
    n = g.shape[0]
    if plan.n == 0:
        return np.zeros((n, 0))
    e = day.erbs
    g_pos = np.maximum(g, 0.0)
    with np.errstate(divide="ignore", invalid="ignore"):
        # pvlib.irradiance.erbs (clearness_index with max_clearness_index=1)
        kt = g_pos / e.i0h[rows]
        kt = np.maximum(kt, 0)
        kt = np.minimum(kt, 1)
        df = 1 - 0.09 * kt
        df = np.where(
            (kt > 0.22) & (kt <= 0.8),
            0.9511 - 0.1604 * kt + 4.388 * kt**2 - 16.638 * kt**3 + 12.336 * kt**4,
            df,
        )
        df = np.where(kt > 0.8, 0.165, df)
        dhi = df * g_pos
        dni = (g_pos - dhi) / e.cos_zenith[rows]
        # pvlib also tests ghi < 0, which g_pos = max(ghi, 0) never is (NaN compares False)
        bad = e.high_sun_bad[rows] | (dni < 0)
        dni = np.where(bad, 0, dni)
        dhi = np.where(bad, g_pos, dhi)
        dni = _nan_to_zero(np.asarray(dni, dtype=float))
        dhi = _nan_to_zero(np.asarray(dhi, dtype=float))
        nan = np.isnan(g) | np.isnan(ta)
        # pvlib.irradiance.haydavies, get_ground_diffuse, poa_components, per plane
        ai = dni / dni_extra
        term1 = 1 - ai
        g_albedo = g_pos * albedo
        poa: list[FloatArray] = []
        eff: list[FloatArray] = []
        for tilt, azimuth in plan.planes:
            o = day.orientation(tilt, azimuth)
            poa_isotropic = np.maximum(dhi * term1 * o.term2, 0)
            poa_circumsolar = np.maximum(dhi * (ai * o.rb[rows]), 0)
            sky = poa_isotropic + poa_circumsolar
            ground = g_albedo * o.ground * 0.5
            direct = np.maximum(dni * o.cos_aoi[rows], 0)
            diffuse = sky + ground
            direct = _nan_to_zero(direct)
            diffuse = _nan_to_zero(diffuse)
            poa.append(np.maximum(direct + diffuse, 0.0))
            eff.append(np.maximum(direct * o.iam[rows] + diffuse, 0.0))
        # pvlib.temperature.sapm_cell, per plane and thermal model
        cells = []
        for k, params in plan.thermals:
            module = poa[k] * np.exp(params["a"] + params["b"] * ws) + ta
            cells.append(module + (poa[k] / 1000.0) * params["deltaT"])
        effective = _columns(eff, plan.plane_of)
        temp_cell = _columns(cells, plan.thermal_of)
        # pvlib.pvsystem.pvwatts_dc, less the DC losses; all plants at once
        p_dc = (effective * 0.001 * plan.kwp * (1 + plan.gamma * (temp_cell - 25.0))) * plan.keep
        p_dc = np.maximum(p_dc, 0.0)
        # pvlib.inverter.pvwatts
        zeta = p_dc / plan.pdc0
        eta = np.zeros_like(p_dc, dtype=float)
        eta = plan.eta_scale * (
            -0.0162 * zeta - np.divide(0.0059, zeta, out=eta, where=~np.equal(p_dc, 0)) + 0.9858
        )
        p_ac = eta * p_dc
        p_ac = np.minimum(plan.pac0, p_ac)
        p_ac = np.maximum(0, p_ac)
        p_ac = np.clip(p_ac, 0.0, plan.s_kva)
        return np.where(nan[:, None], np.nan, p_ac)


class DayMpp:
    """The PV chain of a day's plants on horizons that are rows of the day's geometry.

    The geometry-only terms of the whole day are computed here, once, and each horizon is
    a pair of row bounds: no per-call geometry object, slicing or lookup (issue 13). The
    values are those of :func:`plant_mpp_fast` on ``geometry.take(slice(start, stop))``.

    Parameters
    ----------
    geometry : SolarGeometry
        The day's solar geometry.
    plants : sequence of PVPlantSettings
        The plants, in the order of the output's columns.
    albedo : float
        Ground albedo [1].
    """

    def __init__(
        self, geometry: SolarGeometry, plants: Sequence[PVPlantSettings], *, albedo: float
    ) -> None:
        self.day = _DayTerms(_arrays(geometry), cached=False)
        self.plan = _Plan(plants)
        for plane in self.plan.planes:
            self.day.orientation(*plane)
        self.dni_extra = np.asarray(geometry.dni_extra, dtype=float)
        self.albedo = float(albedo)
        self._ones: dict[int, FloatArray] = {}

    def p_mpp_kw(self, ghi: FloatArray, temp_air: FloatArray, start: int, stop: int) -> FloatArray:
        """AC maximum power over rows ``start:stop`` for that horizon's weather, ``(H, n_pv)``
        [kW] (wind speed 1 m/s, the forecast's default)."""
        n = stop - start
        ws = self._ones.get(n)
        if ws is None:
            ws = self._ones[n] = np.full(n, 1.0)
        rows = slice(start, stop)
        return _chain(
            ghi, temp_air, ws, self.day, rows, self.dni_extra[rows], self.plan, self.albedo
        )
