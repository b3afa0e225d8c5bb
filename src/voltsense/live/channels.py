"""Which phasors and analogs each PMU stream of a site carries (emulator and runner agree).

The convention, shared by ``voltsense emulate`` (which builds the CFG-2 of each PMU from it)
and ``voltsense run`` (which expects it and checks every CFG-2 against it):

* every ``[[pmu]]`` streams the positive-sequence voltage phasor of its bus, named
  ``V_<bus>`` [V, phase to neutral];
* if its bus is an injection (power-measured) bus of the scenario, also the current phasor
  of that injection, ``I_<bus>`` [A, per phase, generator sign: positive = into the grid],
  so that ``P + jQ = 3 V conj(I)``;
* an injection bus without a PMU of its own (B14 in the DESL microgrid) is measured by the
  nearest PMU (fewest lines away, the first in the site file on a tie) as two more channels
  ``V_<bus>`` and ``I_<bus>``: a PMU with a second measurement point;
* the first ``[[pmu]]`` of the site file also carries the meteo box as analog channels
  ``GHI`` [W/m²] and ``TEMP_AIR`` [°C], and, from the emulator only, ``TWIN_S``: the second
  of the scenario day the twin is at (see ``docs/live.md``, "Running live").
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from voltsense.errors import ConfigError
from voltsense.live.c37118 import ConfigFrame
from voltsense.live.site import SiteConfig

if TYPE_CHECKING:  # model-less commands (record) must not import the grid package
    from voltsense.grid.network import Network

__all__ = [
    "ANALOG_GHI",
    "ANALOG_TEMP_AIR",
    "ANALOG_TWIN_S",
    "WEATHER_ANALOGS",
    "StreamLayout",
    "check_stream_config",
    "current_channel",
    "injection_power_kva",
    "phase_voltage_base_v",
    "site_layouts",
    "stream_layouts",
    "voltage_channel",
]

ANALOG_GHI = "GHI"
ANALOG_TEMP_AIR = "TEMP_AIR"
ANALOG_TWIN_S = "TWIN_S"
#: Analog channels of the weather-carrying (first) PMU, in stream order.
WEATHER_ANALOGS: tuple[str, ...] = (ANALOG_GHI, ANALOG_TEMP_AIR, ANALOG_TWIN_S)

_MAX_NAME = 16  # CHNAM is 16 bytes


def voltage_channel(bus: str) -> str:
    """Name of the voltage phasor of ``bus``: ``V_<bus>``."""
    return f"V_{bus}"


def current_channel(bus: str) -> str:
    """Name of the current phasor of the injection at ``bus``: ``I_<bus>``."""
    return f"I_{bus}"


def phase_voltage_base_v(network: Network, bus: str) -> float:
    """Phase-to-neutral base voltage of ``bus`` [V]: ``vn_kv · 1000 / sqrt(3)``."""
    return float(network.vn_kv[network.index(bus)]) * 1000.0 / math.sqrt(3.0)


@dataclass(frozen=True)
class StreamLayout:
    """The channels of one PMU stream.

    Attributes
    ----------
    name : str
        The PMU's name in the site file (also its station name).
    bus : str
        The PMU's own bus.
    idcode : int
        IDCODE of its stream.
    voltage_buses : tuple of str
        Buses of its voltage phasors, its own first.
    current_buses : tuple of str
        Injection buses of its current phasors.
    analogs : tuple of str
        Analog channel names (``WEATHER_ANALOGS`` on the first PMU, else empty).
    """

    name: str
    bus: str
    idcode: int
    voltage_buses: tuple[str, ...]
    current_buses: tuple[str, ...]
    analogs: tuple[str, ...] = ()

    @property
    def voltage_channels(self) -> tuple[str, ...]:
        """``V_<bus>`` per voltage bus."""
        return tuple(voltage_channel(b) for b in self.voltage_buses)

    @property
    def current_channels(self) -> tuple[str, ...]:
        """``I_<bus>`` per current bus."""
        return tuple(current_channel(b) for b in self.current_buses)


def _hops(network: Network, source: str) -> dict[str, int]:
    """Lines between ``source`` and every bus (breadth-first on the admittance matrix)."""
    y = network.ybus.tocsr()
    names = network.bus_names
    start = network.index(source)
    dist = {int(start): 0}
    queue = deque([int(start)])
    while queue:
        k = queue.popleft()
        for j in y.indices[y.indptr[k] : y.indptr[k + 1]]:
            j = int(j)
            if j not in dist and j != k and y[k, j] != 0:
                dist[j] = dist[k] + 1
                queue.append(j)
    return {names[k]: d for k, d in dist.items()}


def stream_layouts(
    site: SiteConfig, *, network: Network, injection_buses: Sequence[str]
) -> tuple[StreamLayout, ...]:
    """The channels of every ``[[pmu]]`` of ``site`` (see the module docstring).

    Parameters
    ----------
    site : SiteConfig
        The validated site.
    network : Network
        The scenario's network (for the distances to injection buses without a PMU).
    injection_buses : sequence of str
        The scenario's power-measured buses.

    Raises
    ------
    ConfigError
        A channel name longer than 16 characters, or an injection bus that no PMU can reach.
    """
    pmu_bus = [m.bus for m in site.pmus]
    extra: dict[int, list[str]] = {k: [] for k in range(len(site.pmus))}
    problems: list[str] = []
    for bus in injection_buses:
        if bus in pmu_bus:
            continue
        hops = _hops(network, bus)
        reach = [(hops[b], k) for k, b in enumerate(pmu_bus) if b in hops]
        if not reach:
            problems.append(f"injection bus {bus!r}: no [[pmu]] is connected to it")
            continue
        extra[min(reach)[1]].append(bus)
    out = []
    inj = set(injection_buses)
    for k, m in enumerate(site.pmus):
        v_buses = (m.bus, *extra[k])
        i_buses = ((m.bus,) if m.bus in inj else ()) + tuple(extra[k])
        layout = StreamLayout(
            name=m.name,
            bus=m.bus,
            idcode=m.idcode,
            voltage_buses=v_buses,
            current_buses=i_buses,
            analogs=WEATHER_ANALOGS if k == 0 else (),
        )
        for ch in (*layout.voltage_channels, *layout.current_channels):
            if len(ch) > _MAX_NAME:
                problems.append(
                    f"pmu[{k}] ({m.name}): channel name {ch!r} is longer than "
                    f"{_MAX_NAME} characters (bus names up to {_MAX_NAME - 2} characters)"
                )
        out.append(layout)
    if problems:
        raise ConfigError(problems, source=site.source)
    return tuple(out)


def site_layouts(site: SiteConfig) -> tuple[tuple[StreamLayout, ...], dict[str, float]]:
    """The streams of a model-less site, from its ``[[pmu]]`` keys alone: every entry
    gives ``voltage_buses``, ``current_buses`` and ``base_kv``. Returns the layouts and
    the phase base voltage [V] of every measured bus.

    Raises
    ------
    ConfigError
        Naming every key that is missing, every bus measured twice and every channel name
        longer than 16 characters.
    """
    problems: list[str] = []
    out = []
    bases: dict[str, float] = {}
    seen_v: dict[str, int] = {}
    seen_i: dict[str, int] = {}
    for k, m in enumerate(site.pmus):
        where = f"pmu[{k}]"
        if m.base_kv is None:
            problems.append(f"{where}.base_kv: missing; a model-less site needs the base voltage")
        if m.voltage_buses is None or m.current_buses is None:
            problems.append(
                f"{where}.voltage_buses, {where}.current_buses: missing; a model-less site "
                "says which phasors each PMU streams"
            )
            continue
        for bus in m.voltage_buses:
            if bus in seen_v:
                problems.append(f"{where}.voltage_buses: {bus!r} also in pmu[{seen_v[bus]}]")
            seen_v[bus] = k
            if m.base_kv is not None:
                bases[bus] = m.base_kv * 1000.0 / math.sqrt(3.0)
        for bus in m.current_buses:
            if bus in seen_i:
                problems.append(f"{where}.current_buses: {bus!r} also in pmu[{seen_i[bus]}]")
            if bus not in m.voltage_buses:
                problems.append(
                    f"{where}.current_buses: {bus!r} needs its voltage in voltage_buses too "
                    "(P + jQ = 3 V conj(I))"
                )
            seen_i[bus] = k
        layout = StreamLayout(
            name=m.name,
            bus=m.bus,
            idcode=m.idcode,
            voltage_buses=m.voltage_buses,
            current_buses=m.current_buses,
            analogs=WEATHER_ANALOGS if k == 0 else (),
        )
        for ch in (*layout.voltage_channels, *layout.current_channels):
            if len(ch) > _MAX_NAME:
                problems.append(f"{where}: channel name {ch!r} is longer than {_MAX_NAME}")
        out.append(layout)
    if problems:
        raise ConfigError(problems, source=site.source)
    return tuple(out), bases


def check_stream_config(lay: StreamLayout, config: ConfigFrame) -> tuple[str, str] | None:
    """``(reason, message)`` if frames decoded with ``config`` must not be used, else None.

    A connection may deliver only the IDCODE its site-file entry names, as the one block
    of its stream (``foreign_idcode`` otherwise: a device could speak for another PMU), with
    the phasors of the channel convention (``channel_mismatch``).
    """
    ids = [block.idcode for block in config.pmus]
    if config.idcode != lay.idcode or ids != [lay.idcode]:
        return (
            "foreign_idcode",
            f"PMU {lay.name}: its CFG-2 (stream IDCODE {config.idcode}) carries the "
            f"block(s) of IDCODE {', '.join(map(str, ids)) or 'none'}; this connection may "
            f"deliver only IDCODE {lay.idcode} (its [[pmu]] entry); its frames are dropped",
        )
    block = config.pmus[0]
    got_v = tuple(p.name for p in block.phasors if p.kind == "voltage")
    got_i = tuple(p.name for p in block.phasors if p.kind == "current")
    if got_v != lay.voltage_channels or got_i != lay.current_channels:
        return (
            "channel_mismatch",
            f"PMU {lay.name}: its CFG-2 lists voltage phasors {got_v} and current "
            f"phasors {got_i}; expected {lay.voltage_channels} and "
            f"{lay.current_channels}; its frames are dropped",
        )
    return None


def injection_power_kva(v_phasor_v: complex, i_phasor_a: complex) -> complex:
    """Three-phase complex power ``3 V conj(I)`` [kVA] from per-phase phasors [V], [A]."""
    return complex(3.0 * v_phasor_v * np.conj(i_phasor_a) / 1000.0)
