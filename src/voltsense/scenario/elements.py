"""The pandapower net's own loads, static generators and storage as scenario inputs.

A pandapower net brings its loads (``net.load``), static generators (``net.sgen``) and storage
(``net.storage``); they are part of the scenario unless ``[grid]`` says otherwise
(``grid.loads``, ``grid.sgens``, ``grid.storage``). Their ``p_mw``/``q_mvar`` times
``scaling`` are driven over the day by ``grid.profiles``:

* ``"constant"``: the net's values all day;
* ``"simbench"``: the net's SimBench profiles (``net.profiles``, kept by
  ``pandapower.to_json``): each element's ``profile`` column names its multiplier series
  (``<profile>_pload``/``<profile>_qload`` for loads, ``<profile>`` for generators and
  storage), read on the site's local clock (``site.timezone``) on the same month and day of
  the profile year (2016 for SimBench), so any date of a year can be simulated;
* a CSV/Parquet file with a ``timestamp`` column (naive = UTC, like every voltsense input) and
  columns ``<table>.<name>`` or ``<table>.<index>`` of multipliers (``load.LV1.101 Load 1``,
  ``sgen.3``), or ``p_kw.<table>.<name>`` (and optionally ``q_kvar.<table>.<name>``) in kW
  and kvar in the element's pandapower sign (a load's consumption positive), at any
  resolution.

Profiles are interpolated linearly to 1 s between their samples. Loads then get a seeded
fluctuation, ``(1 + x(t))`` with ``x`` an Ornstein-Uhlenbeck process (relative std
``grid.profile_variability``, correlation time ``grid.profile_tau_s``) pinned to 0 at the
profile's own samples: at a sample instant the load is exactly the profile's value (which is
what pandapower's ``run_timeseries`` would solve), in between it moves second by second as
real loads do. Elements the profile does not cover stay constant, and are named in a warning.
"""

from __future__ import annotations

import datetime as dt
import logging
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import pandas as pd
from numpy.typing import NDArray

from voltsense.errors import ConfigError, InputDataError
from voltsense.scenario.config import NETWORK_BUSES, PVPlantSettings, Scenario
from voltsense.scenario.profiles import ou_process, stream

if TYPE_CHECKING:  # the grid package is imported where a network is needed, not before
    from voltsense.grid.catalog import NetworkSource

__all__ = [
    "element_injections",
    "is_pv_sgen",
    "network_plants",
    "profiled_elements",
    "raw_network_plants",
    "scenario_source",
]

log = logging.getLogger(__name__)
FloatArray = NDArray[np.float64]

#: sgen ``type`` values taken as PV: SimBench's ``PV`` and pandapower's connection defaults.
_PV_TYPES = ("", "pv", "wye", "delta")
SIMBENCH_TIME_FORMAT = "%d.%m.%Y %H:%M"


def scenario_source(scenario: Scenario) -> NetworkSource:
    """The scenario network with its net's elements and profiles (cached per file)."""
    from voltsense.grid.catalog import network_source

    return network_source(scenario.grid.network, scenario.base_dir)


def is_pv_sgen(kind: str) -> bool:
    """Whether an sgen of pandapower ``type`` ``kind`` is a PV plant (``PV``, none, wye...)."""
    k = kind.strip().lower()
    return k in _PV_TYPES or "pv" in k


def network_plants(scenario: Scenario, source: NetworkSource) -> tuple[PVPlantSettings, ...]:
    """The PV plants made from the net's sgens (``grid.sgens = "pv"``) not already in ``[[pv]]``.

    A ``[[pv]]`` entry with the name of an sgen replaces it (that is how one of the net's
    plants is made controllable, resized or given another orientation).
    """
    if scenario.grid.sgens != "pv" or not len(source.elements):
        return ()
    named = {p.name for p in scenario.pv}
    return _plants_from(source, named, controllable=scenario.grid.sgen_controllable, warn=False)


def _plants_from(
    source: NetworkSource, named: set[Any], *, controllable: bool, warn: bool = True
) -> tuple[PVPlantSettings, ...]:
    if not len(source.elements):
        return ()
    el = source.elements
    out = []
    skipped = []
    for row in el[el["table"] == "sgen"].itertuples(index=False):
        if not is_pv_sgen(str(row.type)) or row.name in named:
            continue
        if row.bus == source.network.slack:
            skipped.append(f"{row.name} (at the slack, which fixes its own voltage)")
            continue
        kwp = float(row.p_kw)
        if not kwp > 0:
            skipped.append(f"{row.name} (p_mw <= 0)")
            continue
        s_kva = float(row.sn_kva) if np.isfinite(row.sn_kva) and row.sn_kva > 0 else kwp
        out.append(
            PVPlantSettings(
                name=str(row.name),
                bus=str(row.bus),
                kwp=kwp,
                s_kva=s_kva,
                controllable=controllable,
            )
        )
    if skipped and warn:
        log.warning(
            "grid.sgens = 'pv': sgen(s) left out (p_mw <= 0, or at the slack): %s",
            ", ".join(skipped),
        )
    return tuple(out)


def raw_network_plants(raw: Mapping[str, Any], *, base_dir: str | Path) -> list[dict[str, Any]]:
    """:func:`network_plants` on a raw scenario mapping, as ``[[pv]]`` tables.

    Used before ``--set`` items are applied, so that they can address the net's plants
    (``--set pv."LV1.101 SGen 1".controllable=true`` or by index). Empty when the mapping's
    network is a built-in one, cannot be read (the validation says why) or ``grid.sgens`` is
    not ``"pv"``.
    """
    grid = raw.get("grid")
    if not isinstance(grid, Mapping):
        return []
    network = grid.get("network")
    if not isinstance(network, str) or network in NETWORK_BUSES:
        return []
    if grid.get("sgens", "pv") != "pv":
        return []
    from voltsense.grid.catalog import network_source

    try:
        source = network_source(network, base_dir)
    except ConfigError:
        return []
    pv = raw.get("pv")
    named = {t.get("name") for t in pv if isinstance(t, Mapping)} if isinstance(pv, list) else set()
    controllable = grid.get("sgen_controllable", False) is True
    out = []
    for plant in _plants_from(source, named, controllable=controllable):
        out.append(
            {
                "name": plant.name,
                "bus": plant.bus,
                "kwp": plant.kwp,
                "s_kva": plant.s_kva,
                "controllable": plant.controllable,
            }
        )
    return out


def profiled_elements(scenario: Scenario, source: NetworkSource) -> pd.DataFrame:
    """The net's elements simulated as injections (not plants), by the ``[grid]`` choices."""
    el = source.elements
    if not len(el):
        return el
    g = scenario.grid
    keep = np.zeros(len(el), dtype=bool)
    table = el["table"].to_numpy()
    if g.loads == "network":
        keep |= table == "load"
    if g.storage == "network":
        keep |= table == "storage"
    if g.sgens == "injection":
        keep |= table == "sgen"
    elif g.sgens == "pv":
        keep |= (table == "sgen") & ~el["type"].map(lambda k: is_pv_sgen(str(k))).to_numpy()
    return el[keep].reset_index(drop=True)


def check_profiles(scenario: Scenario, source: NetworkSource | None, problems: list[str]) -> None:
    """Validation of ``grid.profiles`` against the network (``None``: a built-in one)."""
    prof = scenario.grid.profiles
    if prof in ("constant", ""):
        return
    if prof == "simbench":
        if source is None or not source.profiles:
            problems.append(
                f"grid.profiles: 'simbench' needs a SimBench net with its profiles "
                f"(net.profiles), and grid.network {scenario.grid.network!r} has none; "
                "allowed: 'constant', 'simbench' (SimBench nets), or a CSV/Parquet file"
            )
        return
    path = scenario.resolve_input(prof)
    if not path.is_file():
        problems.append(
            f"grid.profiles: {prof!r} is not 'constant', 'simbench' or an existing file "
            f"({path} does not exist); allowed: 'constant', 'simbench', or a CSV/Parquet file"
        )
    elif path.suffix.lower() not in (".csv", ".parquet", ".pq"):
        problems.append(f"grid.profiles: {prof!r} must be .csv or .parquet")


# ----------------------------------------------------------------------------------------
# Profiles: sample times and multipliers per element
# ----------------------------------------------------------------------------------------


def _simbench_samples(
    scenario: Scenario,
    source: NetworkSource,
    el: pd.DataFrame,
    date: dt.date,
) -> tuple[FloatArray, dict[int, tuple[FloatArray, FloatArray]], list[str]]:
    """Sample times (seconds after 00:00 UTC of ``date``) and (p, q) multipliers per row."""
    tables = {"load": "load", "sgen": "renewables", "storage": "storage"}
    out: dict[int, tuple[FloatArray, FloatArray]] = {}
    missing: list[str] = []
    seconds: FloatArray | None = None
    for k, row in enumerate(el.itertuples(index=False)):
        frames = [source.profiles.get(tables[str(row.table)])]
        if row.table == "sgen":
            frames.append(source.profiles.get("powerplants"))
        found = None
        for frame in frames:
            if frame is None or not row.profile:
                continue
            if row.table == "load":
                pc, qc = f"{row.profile}_pload", f"{row.profile}_qload"
                if pc in frame:
                    found = (frame, pc, qc if qc in frame else pc)
            elif row.profile in frame:
                found = (frame, str(row.profile), str(row.profile))
            if found:
                break
        if found is None:
            missing.append(f"{row.table} {row.name!r} (profile {row.profile!r})")
            continue
        frame, pc, qc = found
        if seconds is None:
            seconds = _simbench_seconds(frame, scenario, date)
        out[k] = (
            frame[pc].to_numpy(dtype=float),
            frame[qc].to_numpy(dtype=float),
        )
    return (np.zeros(0) if seconds is None else seconds), out, missing


def _simbench_seconds(frame: pd.DataFrame, scenario: Scenario, date: dt.date) -> FloatArray:
    """SimBench's local ``time`` stamps as seconds after 00:00 UTC of ``date``.

    The profile year's same month and day stands for ``date`` (29 February becomes the 28th
    in a non-leap profile year); the stamps are local clock times of ``site.timezone``.
    """
    if "time" not in frame:
        raise InputDataError("SimBench profiles: no 'time' column in net.profiles")
    stamps = pd.to_datetime(frame["time"], format=SIMBENCH_TIME_FORMAT, errors="coerce")
    if stamps.isna().all():
        stamps = pd.to_datetime(frame["time"], errors="coerce")
    year = int(stamps.dropna().iloc[0].year)
    day = date.day
    if (
        date.month == 2
        and date.day == 29
        and not pd.Timestamp(year=year, month=1, day=1).is_leap_year
    ):
        day = 28
    local_midnight = pd.Timestamp(year=year, month=date.month, day=day)
    # Local clock of the simulated date: its UTC midnight expressed in the site's zone.
    utc0 = pd.Timestamp(date.isoformat(), tz="UTC")
    offset_s = utc0.tz_convert(scenario.site.timezone).utcoffset().total_seconds()
    rel = (stamps - local_midnight).dt.total_seconds().to_numpy(dtype=float)
    return rel - offset_s


def _file_samples(
    scenario: Scenario, el: pd.DataFrame, date: dt.date
) -> tuple[FloatArray, dict[int, tuple[FloatArray, FloatArray]], list[str]]:
    from voltsense.scenario.inputs import _read_frame, _timestamps

    path = scenario.resolve_input(scenario.grid.profiles)
    frame = _read_frame(Path(path))
    stamps = _timestamps(frame, Path(path))
    good = ~stamps.isna()
    frame = frame[np.asarray(good)]
    stamps = stamps[np.asarray(good)]
    order = np.argsort(stamps.asi8, kind="stable")
    frame, stamps = frame.iloc[order], stamps[order]
    utc0 = pd.Timestamp(date.isoformat(), tz="UTC")
    seconds = (stamps - utc0).total_seconds().to_numpy(dtype=float)
    columns = {str(c): c for c in frame.columns}
    out: dict[int, tuple[FloatArray, FloatArray]] = {}
    missing: list[str] = []
    used: set[str] = set()

    def series(col: str) -> FloatArray:
        values = pd.to_numeric(frame[columns[col]], errors="coerce").to_numpy(dtype=float)
        ok = np.isfinite(values)
        if not ok.any():
            raise InputDataError(f"{path}: column {col!r} has no usable value")
        return np.asarray(np.interp(seconds, seconds[ok], values[ok]), dtype=float)

    for k, row in enumerate(el.itertuples(index=False)):
        keys = (f"{row.table}.{row.name}", f"{row.table}.{row.element}")
        col = next((c for c in keys if c in columns), None)
        p_col = next((f"p_kw.{c}" for c in keys if f"p_kw.{c}" in columns), None)
        q_col = next((f"q_kvar.{c}" for c in keys if f"q_kvar.{c}" in columns), None)
        if col is not None:
            used.add(col)
            filled = series(col)
            out[k] = (filled, filled)
        elif p_col is not None:
            # kW in the element's pandapower sign (a load's consumption positive), as a
            # multiplier of its own p_mw (and q_mvar, unless a q_kvar column is given)
            own = -1.0 if row.table in ("load", "storage") else 1.0
            p_own, q_own = own * float(row.p_kw), own * float(row.q_kvar)
            if p_own == 0.0:
                raise InputDataError(
                    f"{path}: column {p_col!r}: kW columns need the element's p_mw != 0 "
                    f"(it is 0); give a multiplier column {keys[0]!r} instead"
                )
            used.add(p_col)
            mp = series(p_col) / p_own
            mq = mp
            if q_col is not None:
                used.add(q_col)
                if q_own == 0.0:
                    raise InputDataError(
                        f"{path}: column {q_col!r}: the element's q_mvar is 0, so kvar "
                        "cannot scale it; give its q_mvar in the net"
                    )
                mq = series(q_col) / q_own
            out[k] = (mp, mq)
        else:
            missing.append(f"{row.table} {row.name!r}")
    unknown = sorted(c for c in columns if c != "timestamp" and c not in used and "." in c)
    if unknown:
        log.warning("%s: column(s) matching no element of the net: %s", path, ", ".join(unknown))
    return seconds, out, missing


def _cover(seconds: FloatArray, t: FloatArray, where: str) -> None:
    if seconds.size == 0:
        return
    if t[0] < seconds[0] - 1e-9 or t[-1] > seconds[-1] + 7200.0:
        raise InputDataError(
            f"{where}: the profiles cover {seconds[0]:.0f} s to {seconds[-1]:.0f} s around the "
            f"day, the window needs {t[0]:.0f} s to {t[-1]:.0f} s"
        )


def element_injections(
    scenario: Scenario,
    date: dt.date,
    *,
    bus_names: Sequence[str],
    window: slice,
    source: NetworkSource | None = None,
) -> tuple[FloatArray, FloatArray]:
    """The net's profiled elements at 1 s for the ``window`` of ``date``, per bus.

    Returns
    -------
    (p_kw, q_kvar) : arrays (T, n_bus), generator sign, in ``bus_names`` order.
    """
    src = source if source is not None else scenario_source(scenario)
    names = tuple(bus_names)
    n_full = 86400
    t_full = np.arange(n_full, dtype=float)
    t = t_full[window]
    p = np.zeros((len(t), len(names)))
    q = np.zeros_like(p)
    el = profiled_elements(scenario, src)
    if not len(el):
        return p, q
    pos = {b: k for k, b in enumerate(names)}
    unknown = sorted(set(el["bus"]) - set(pos))
    if unknown:
        raise ConfigError(
            f"the net's elements are at bus(es) {', '.join(map(repr, unknown))}, not in the "
            "bus names given",
            source=scenario.source,
        )
    g = scenario.grid
    if g.profiles == "simbench":
        seconds, mult, missing = _simbench_samples(scenario, src, el, date)
        where = f"SimBench profiles of {g.network}"
    elif g.profiles in ("constant", ""):
        seconds, mult, missing = np.zeros(0), {}, []
        where = ""
    else:
        seconds, mult, missing = _file_samples(scenario, el, date)
        where = str(scenario.resolve_input(g.profiles))
    if mult:
        _cover(seconds, t, where)
    if missing:
        log.warning(
            "grid.profiles = %r: no profile for %d element(s), kept constant: %s",
            g.profiles,
            len(missing),
            ", ".join(missing[:20]) + (" ..." if len(missing) > 20 else ""),
        )
    # The profile's sample instants inside the day, where the fluctuation is pinned to 0.
    pins = seconds[(seconds >= 0) & (seconds < n_full)] if seconds.size else seconds
    pin_idx = np.unique(np.round(pins).astype(np.int64)) if pins.size else np.zeros(0, np.int64)
    key = date.isoformat()
    for k, row in enumerate(el.itertuples(index=False)):
        if k in mult:
            mp = np.interp(t, seconds, mult[k][0])
            mq = np.interp(t, seconds, mult[k][1])
        else:
            mp = mq = np.ones(len(t))
        if row.table == "load" and g.profile_variability > 0:
            x = ou_process(
                n_full,
                stream(scenario.seed, key, "net-element", f"{row.table}:{row.element}"),
                sigma=g.profile_variability,
                tau_s=g.profile_tau_s,
            )
            if pin_idx.size:
                x = x - np.interp(t_full, pin_idx.astype(float), x[pin_idx])
            factor = 1.0 + x[window]
            mp, mq = mp * factor, mq * factor
        b = pos[str(row.bus)]
        p[:, b] += float(row.p_kw) * mp
        q[:, b] += float(row.q_kvar) * mq
    return p, q
