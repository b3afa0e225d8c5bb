"""Build the simulated day and the day before from a scenario: every 1-s input of the twin.

The day before (``DayInputs.previous``) feeds the offline least-squares seed; it is built
with the same settings and its own random streams. Random profiles are generated for the
whole day and then cut to the ``[time]`` window, so shortening the window never changes the
values inside it. Streams are keyed by date (see :func:`~voltsense.scenario.profiles.stream`):
the ``previous`` series of a scenario dated D+1 equal the ``day`` series of the same
scenario dated D.
"""

from __future__ import annotations

import datetime as dt
import functools
import logging
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import pandas as pd
from numpy.typing import ArrayLike, NDArray

from voltsense.errors import ConfigError, InputDataError
from voltsense.scenario.config import NETWORK_BUSES, PVPlantSettings, Scenario, SiteSettings
from voltsense.scenario.elements import element_injections
from voltsense.scenario.inputs import read_series
from voltsense.scenario.profiles import (
    load_profile,
    local_hours,
    prosumer_profile,
    slack_voltage,
    stream,
)
from voltsense.scenario.pv import plant_mpp
from voltsense.scenario.weather import (
    SolarGeometry,
    air_temperature,
    cloud_index,
    day_index,
    solar_geometry,
    sun_shape,
)

__all__ = ["DayInputs", "DaySeries", "build_day", "build_series", "with_pv"]

log = logging.getLogger(__name__)
FloatArray = NDArray[np.float64]


def _ro(a: ArrayLike) -> FloatArray:
    out = np.array(a, dtype=float)
    out.flags.writeable = False
    return out


@dataclass(frozen=True)
class DaySeries:
    """One day's 1-s inputs of the twin (arrays are read-only, time first, UTC index).

    Attributes
    ----------
    date : datetime.date
        The day (UTC).
    index : pandas.DatetimeIndex
        ``T`` timestamps, 1 s apart, UTC (86 400 for the whole day).
    bus_names : tuple of str
        Column order of ``p_kw`` and ``q_kvar``: the network's buses, the slack first.
    p_kw, q_kvar : array (T, n_bus)
        Uncontrollable injections at each bus, generator sign [kW], [kvar]: loads,
        prosumers, non-controllable PV plants and the pandapower net's own loads, non-PV
        generators and storage (``grid.loads``, ``grid.sgens``, ``grid.storage``,
        ``grid.profiles``); zero where there is nothing.
    vm_slack_pu : array (T,)
        Slack voltage magnitude [pu].
    ghi : array (T,)
        Global horizontal irradiance [W/m²].
    temp_air : array (T,)
        Air temperature [°C].
    wind_speed : array (T,)
        Wind speed [m/s].
    p_mpp_kw : array (T, n_pv)
        AC-side maximum power of each controllable plant (``DayInputs.plants`` order) [kW].
    geometry : SolarGeometry
        Solar position and clear sky at the same timestamps.
    """

    date: dt.date
    index: pd.DatetimeIndex
    bus_names: tuple[str, ...]
    p_kw: FloatArray
    q_kvar: FloatArray
    vm_slack_pu: FloatArray
    ghi: FloatArray
    temp_air: FloatArray
    wind_speed: FloatArray
    p_mpp_kw: FloatArray
    geometry: SolarGeometry

    @property
    def n_steps(self) -> int:
        """Number of 1-s samples ``T``."""
        return len(self.index)

    def to_frame(self) -> pd.DataFrame:
        """All series as one DataFrame (columns ``p_kw.<bus>``, ``q_kvar.<bus>``, ...)."""
        cols: dict[str, FloatArray] = {
            "vm_slack_pu": self.vm_slack_pu,
            "ghi": self.ghi,
            "temp_air": self.temp_air,
            "wind_speed": self.wind_speed,
        }
        for k, b in enumerate(self.bus_names):
            cols[f"p_kw.{b}"] = self.p_kw[:, k]
            cols[f"q_kvar.{b}"] = self.q_kvar[:, k]
        return pd.DataFrame(cols, index=self.index)


@dataclass(frozen=True)
class DayInputs:
    """The simulated day and the day before, with the plant specs.

    Attributes
    ----------
    scenario : Scenario
        The settings everything was built from.
    bus_names : tuple of str
        The network's buses, the slack first (column order of every per-bus array).
    plants : tuple of PVPlantSettings
        The controllable plants, in the column order of ``p_mpp_kw``.
    plant_bus_index : array (n_pv,) of int
        Position of each controllable plant's bus in ``bus_names``.
    day, previous : DaySeries
        The simulated day and the day before it.
    """

    scenario: Scenario
    bus_names: tuple[str, ...]
    plants: tuple[PVPlantSettings, ...]
    plant_bus_index: NDArray[np.int64]
    day: DaySeries
    previous: DaySeries

    def bus_index(self, buses: Sequence[str]) -> NDArray[np.int64]:
        """Positions of ``buses`` in ``bus_names``."""
        pos = {b: k for k, b in enumerate(self.bus_names)}
        return np.array([pos[b] for b in buses], dtype=np.int64)


def with_pv(
    p_kw: ArrayLike,
    q_kvar: ArrayLike,
    *,
    p_pv_kw: ArrayLike,
    q_pv_kvar: ArrayLike,
    bus_index: ArrayLike,
) -> tuple[FloatArray, FloatArray]:
    """Net injections: uncontrollable ones plus the PV plants' outputs at their buses.

    Parameters
    ----------
    p_kw, q_kvar : array (..., n_bus)
        Uncontrollable injections (one row or ``(T, n_bus)``) [kW], [kvar].
    p_pv_kw, q_pv_kvar : array (..., n_pv)
        The plants' outputs [kW], [kvar], generator sign.
    bus_index : array (n_pv,) of int
        Each plant's bus position (``DayInputs.plant_bus_index``).

    Returns
    -------
    (p_kw, q_kvar) : new arrays; the inputs are not modified.
    """
    p = np.array(p_kw, dtype=float)
    q = np.array(q_kvar, dtype=float)
    idx = np.asarray(bus_index, dtype=np.int64)
    pp = np.asarray(p_pv_kw, dtype=float)
    qq = np.asarray(q_pv_kvar, dtype=float)
    for j, k in enumerate(idx):
        p[..., k] += pp[..., j]
        q[..., k] += qq[..., j]
    return p, q


def _weather_from_file(scenario: Scenario, index: pd.DatetimeIndex) -> dict[str, FloatArray]:
    path = scenario.resolve_input(scenario.inputs.weather)
    table = read_series(
        path, index, columns=("ghi", "temp_air", "wind_speed"), required=("ghi", "temp_air")
    )
    out = dict(table.columns)
    out["ghi"] = np.maximum(out["ghi"], 0.0)
    if "wind_speed" not in out:
        out["wind_speed"] = np.full(len(index), scenario.weather.wind_speed)
    return out


@functools.lru_cache(maxsize=4)
def _window_geometry(
    date: dt.date,
    start_s: int,
    duration_s: int,
    site: SiteSettings,
    clearsky_model: str,
    linke_turbidity: float | str,
) -> SolarGeometry:
    """The solar geometry and clear sky of a window of ``date`` at ``site``, kept for the
    last few (date, window, site, clear-sky model) asked for.

    It is the same for every controller, seed and load of a date (issue 13: pvlib's SPA on
    86 400 timestamps is a third of ``prepare``), and a day's geometry is the next day's
    previous one. The arrays are read-only, so sharing them is safe.
    """
    index = day_index(date)[start_s : start_s + duration_s]
    return solar_geometry(
        index, site, clearsky_model=clearsky_model, linke_turbidity=linke_turbidity
    )


def build_series(
    scenario: Scenario,
    date: dt.date,
    *,
    bus_names: Sequence[str] | None = None,
) -> DaySeries:
    """Build one day's series (the ``[time]`` window of ``date``) from a scenario.

    Parameters
    ----------
    scenario : Scenario
        The settings.
    date : datetime.date
        The day (UTC); the random streams are keyed by it.
    bus_names : sequence of str, optional
        Column order of the per-bus arrays; default the scenario network's bus names.

    Returns
    -------
    DaySeries
    """
    names = tuple(bus_names) if bus_names is not None else scenario.bus_names
    _check_buses(scenario, names)
    pos = {b: k for k, b in enumerate(names)}
    seed = scenario.seed
    key = date.isoformat()
    full = day_index(date)
    window = slice(scenario.time.start_s, scenario.time.start_s + scenario.time.duration_s)
    index = full[window]
    n_full, n = len(full), len(index)

    geometry = _window_geometry(
        date,
        scenario.time.start_s,
        scenario.time.duration_s,
        scenario.site,
        scenario.weather.clearsky_model,
        scenario.weather.linke_turbidity,
    )
    if scenario.inputs.weather:
        w = _weather_from_file(scenario, index)
        ghi, temp_air, wind = w["ghi"], w["temp_air"], w["wind_speed"]
    else:
        if scenario.weather.sky == "cloudy":
            kt = cloud_index(n_full, stream(seed, key, "clouds"), scenario.weather)[window]
        else:
            kt = np.ones(n)
        ghi = geometry.ghi_clear * kt
        temp_air = air_temperature(index, scenario.weather, timezone=scenario.site.timezone)
        wind = np.full(n, scenario.weather.wind_speed)

    hours_full = local_hours(full, scenario.site.timezone)
    p = np.zeros((n, len(names)))
    q = np.zeros((n, len(names)))
    for load in scenario.load:
        prof = load_profile(hours_full, stream(seed, key, "load", load.name), load)
        p[:, pos[load.bus]] += prof.p_kw[window]
        q[:, pos[load.bus]] += prof.q_kvar[window]
    for pro in scenario.prosumer:
        prof = prosumer_profile(hours_full, stream(seed, key, "prosumer", pro.name), pro)
        p[:, pos[pro.bus]] += prof.p_kw[window]
        q[:, pos[pro.bus]] += prof.q_kvar[window]
    # The pandapower net's own loads, non-PV generators and storage (grid.loads, ...).
    p_net, q_net = element_injections(scenario, date, bus_names=names, window=window)
    p += p_net
    q += q_net

    mpp = plant_mpp(
        ghi,
        temp_air,
        geometry=geometry,
        plants=scenario.pv,
        wind_speed=wind,
        albedo=scenario.weather.albedo,
    )
    controllable = [j for j, pl in enumerate(scenario.pv) if pl.controllable]
    for j, plant in enumerate(scenario.pv):
        if not plant.controllable:
            p[:, pos[plant.bus]] += np.nan_to_num(mpp.p_mpp_kw[:, j], nan=0.0)

    if scenario.inputs.injections:
        _injections_from_file(scenario, index, names, p, q)

    if scenario.inputs.slack:
        path = scenario.resolve_input(scenario.inputs.slack)
        vm_slack = read_series(path, index, columns=("vm_pu",), required=("vm_pu",)).columns[
            "vm_pu"
        ]
    else:
        sun = sun_shape(full, scenario.site)
        vm_slack = slack_voltage(sun, stream(seed, key, "slack"), scenario.slack)[window]

    return DaySeries(
        date=date,
        index=index,
        bus_names=names,
        p_kw=_ro(p),
        q_kvar=_ro(q),
        vm_slack_pu=_ro(vm_slack),
        ghi=_ro(ghi),
        temp_air=_ro(temp_air),
        wind_speed=_ro(wind),
        p_mpp_kw=_ro(mpp.p_mpp_kw[:, controllable]),
        geometry=geometry,
    )


def _injections_from_file(
    scenario: Scenario,
    index: pd.DatetimeIndex,
    names: tuple[str, ...],
    p: FloatArray,
    q: FloatArray,
) -> None:
    path = scenario.resolve_input(scenario.inputs.injections)
    table = read_series(path, index, prefixes=("p_kw.", "q_kvar."))
    if not table.columns:
        raise InputDataError(f"{path}: no column named p_kw.<bus> or q_kvar.<bus>")
    pos = {b: k for k, b in enumerate(names)}
    unknown = sorted({c.split(".", 1)[1] for c in table.columns} - set(names))
    if unknown:
        raise InputDataError(
            f"{path}: unknown bus(es) {', '.join(map(repr, unknown))}; allowed: " + ", ".join(names)
        )
    replaced: set[str] = set()
    for col, values in table.columns.items():
        kind, bus = col.split(".", 1)
        target = p if kind == "p_kw" else q
        if bus not in replaced:
            p[:, pos[bus]] = 0.0
            q[:, pos[bus]] = 0.0
            replaced.add(bus)
        target[:, pos[bus]] = values
    log.info("%s: injections at %s read from the file", path, ", ".join(sorted(replaced)))


def _check_buses(scenario: Scenario, names: tuple[str, ...]) -> None:
    wanted = {p.bus for p in scenario.pv} | {ld.bus for ld in scenario.load}
    wanted |= {pr.bus for pr in scenario.prosumer}
    wanted |= set(scenario.measurement.pmu_buses) | set(scenario.measurement.injection_buses)
    missing = sorted(wanted - set(names))
    if missing:
        raise ConfigError(
            f"bus(es) {', '.join(map(repr, missing))} of the scenario are not in the network's "
            f"bus_names ({', '.join(names)})",
            source=scenario.source,
        )
    if (
        names
        and names[0] != scenario.slack_bus
        and names[0] in NETWORK_BUSES.get(scenario.grid.network, ())
    ):
        log.warning("bus_names start with %r, not the slack %r", names[0], scenario.slack_bus)


def build_day(scenario: Scenario, *, bus_names: Sequence[str] | None = None) -> DayInputs:
    """Build the simulated day and the day before it.

    Parameters
    ----------
    scenario : Scenario
        The settings (:func:`~voltsense.scenario.load_scenario`).
    bus_names : sequence of str, optional
        Column order of the per-bus arrays (pass ``network.bus_names``); default the
        scenario network's bus names, which are those of :mod:`voltsense.networks`.

    Returns
    -------
    DayInputs
    """
    names = tuple(bus_names) if bus_names is not None else scenario.bus_names
    day = build_series(scenario, scenario.time.date, bus_names=names)
    previous = build_series(scenario, scenario.time.date - dt.timedelta(days=1), bus_names=names)
    plants = scenario.controllable_pv
    pos = {b: k for k, b in enumerate(names)}
    idx = np.array([pos[p.bus] for p in plants], dtype=np.int64)
    idx.flags.writeable = False
    return DayInputs(
        scenario=scenario,
        bus_names=names,
        plants=plants,
        plant_bus_index=idx,
        day=day,
        previous=previous,
    )
