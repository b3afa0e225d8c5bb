"""Inherited settings that name buses, reset when a scenario moves to another network."""

from __future__ import annotations

import logging
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from voltsense.errors import ConfigError
from voltsense.scenario.config import NETWORK_BUSES

__all__ = ["fit_to_network", "override_child"]

log = logging.getLogger(__name__)


#: Inherited settings that name buses: reset when the child's network does not have them.
_BUS_ARRAYS = ("pv", "load", "prosumer")
_BUS_LISTS = ("pmu_buses", "injection_buses")


def _bus_names(network: str, base_dir: str | Path) -> tuple[str, ...] | None:
    if network in NETWORK_BUSES:
        return NETWORK_BUSES[network]
    from voltsense.grid.catalog import load_network

    try:
        return load_network(network, base_dir).bus_names
    except ConfigError:
        return None  # the validation reports the network itself


def fit_to_network(
    base: dict[str, Any], child: Mapping[str, Any], *, base_dir: str | Path, source: str
) -> dict[str, Any]:
    """The parent's data without the bus-specific settings that do not fit the child's network.

    A scenario that ``extends`` another but names a different ``grid.network`` inherits the
    parent's plants, loads, prosumers and PMU lists only where every bus they name exists in
    the new network; the others are reset (to none, and to the automatic PMU lists), with one
    warning, instead of one error per bus.
    """
    grid = child.get("grid")
    network = grid.get("network") if isinstance(grid, Mapping) else None
    parent_grid = base.get("grid")
    parent_network = parent_grid.get("network") if isinstance(parent_grid, Mapping) else None
    if not isinstance(network, str) or network == parent_network:
        return base
    buses = _bus_names(network, base_dir)
    if buses is None:
        return base
    known = set(buses)
    out = dict(base)
    reset: list[str] = []
    for key in _BUS_ARRAYS:
        items = out.get(key)
        if key in child or not isinstance(items, list):
            continue
        if any(isinstance(it, Mapping) and it.get("bus") not in known for it in items):
            out.pop(key)
            reset.append(key)
    meas = out.get("measurement")
    child_meas = child.get("measurement")
    child_meas = child_meas if isinstance(child_meas, Mapping) else {}
    if isinstance(meas, Mapping):
        meas = dict(meas)
        for key in _BUS_LISTS:
            lst = meas.get(key)
            if key in child_meas or not isinstance(lst, list):
                continue
            if any(b not in known for b in lst):
                meas.pop(key)
                reset.append(f"measurement.{key}")
        out["measurement"] = meas
    inputs = out.get("inputs")
    if isinstance(inputs, Mapping) and inputs.get("injections"):
        child_inputs = child.get("inputs")
        if not (isinstance(child_inputs, Mapping) and "injections" in child_inputs):
            out["inputs"] = {k: v for k, v in inputs.items() if k != "injections"}
            reset.append("inputs.injections")
    if reset:
        log.warning(
            "%s: grid.network %r replaces %r; the settings carried over that name buses it "
            "does not have are reset: %s",
            source,
            network,
            parent_network,
            ", ".join(reset),
        )
    return out


def override_child(overrides: Sequence[str]) -> dict[str, Any]:
    """The keys ``--set`` items name, shaped like a scenario mapping (for :func:`fit_to_network`).

    ``--set grid.network=mine.json`` on a scenario of another network resets the settings it
    would otherwise carry over with buses the new network lacks, as ``extends`` does; keys the
    same ``--set`` items give are kept.
    """
    child: dict[str, Any] = {}
    for item in overrides:
        key, sep, value = item.partition("=")
        if not sep:
            continue
        parts = key.strip().split(".")
        if parts == ["grid", "network"]:
            child.setdefault("grid", {})["network"] = value.strip().strip("'\"")
        elif len(parts) >= 2 and parts[0] in ("measurement", "inputs"):
            child.setdefault(parts[0], {})[parts[1]] = True
        elif parts and parts[0]:
            child.setdefault(parts[0], True)
    return child
