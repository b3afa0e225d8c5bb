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
  of the scenario day the twin is at, which ``run`` and ``record`` never read (see
  ``docs/live.md``, "Running live").

``run`` and ``record`` take the channels from the site file alone
(:func:`site_layouts`); the emulator derives them from the grid model
(:func:`voltsense.live.emulator.stream_layouts`) and both must agree. Nothing here imports
the grid package.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from voltsense.errors import ConfigError
from voltsense.live.c37118 import ConfigFrame
from voltsense.live.site import SiteConfig

__all__ = [
    "ANALOG_GHI",
    "ANALOG_TEMP_AIR",
    "ANALOG_TWIN_S",
    "SITE_ANALOGS",
    "WEATHER_ANALOGS",
    "StreamLayout",
    "check_stream_config",
    "current_channel",
    "injection_power_kva",
    "site_layouts",
    "voltage_channel",
]

ANALOG_GHI = "GHI"
ANALOG_TEMP_AIR = "TEMP_AIR"
ANALOG_TWIN_S = "TWIN_S"
#: Analog channels of the weather-carrying (first) PMU the emulator streams, in order.
WEATHER_ANALOGS: tuple[str, ...] = (ANALOG_GHI, ANALOG_TEMP_AIR, ANALOG_TWIN_S)
#: The analog channels ``run`` and ``record`` read: the site's weather (never ``TWIN_S``).
SITE_ANALOGS: tuple[str, ...] = (ANALOG_GHI, ANALOG_TEMP_AIR)

_MAX_NAME = 16  # CHNAM is 16 bytes


def voltage_channel(bus: str) -> str:
    """Name of the voltage phasor of ``bus``: ``V_<bus>``."""
    return f"V_{bus}"


def current_channel(bus: str) -> str:
    """Name of the current phasor of the injection at ``bus``: ``I_<bus>``."""
    return f"I_{bus}"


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
            analogs=SITE_ANALOGS if k == 0 else (),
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
