"""Find, read and validate scenarios: built-in names or TOML files, with ``extends``."""

from __future__ import annotations

import logging
import tomllib
from collections.abc import Mapping, Sequence
from importlib import resources
from pathlib import Path
from typing import Any

from voltsense.errors import ConfigError
from voltsense.scenario.config import NETWORK_BUSES, Scenario
from voltsense.scenario.validate import parse_scenario

__all__ = ["BUILTIN_SCENARIOS", "DEFAULT_SCENARIO", "builtin_text", "load_scenario"]

#: Names of the built-in scenarios, the default first.
BUILTIN_SCENARIOS: tuple[str, ...] = ("desl-2022-07-18", "cigre-lv-residential")
DEFAULT_SCENARIO = BUILTIN_SCENARIOS[0]

log = logging.getLogger(__name__)


def builtin_text(name: str) -> str:
    """The TOML text of built-in scenario ``name``."""
    if name not in BUILTIN_SCENARIOS:
        raise ConfigError(
            f"unknown built-in scenario {name!r}; allowed: {', '.join(BUILTIN_SCENARIOS)}"
        )
    return (resources.files("voltsense.scenario") / "builtin" / f"{name}.toml").read_text(
        encoding="utf-8"
    )


def _parse_toml(text: str, source: str) -> dict[str, Any]:
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"not valid TOML: {exc}", source=source) from None


def _merge(base: Mapping[str, Any], top: Mapping[str, Any]) -> dict[str, Any]:
    """Tables merge key by key; anything else (arrays of tables included) is replaced."""
    out = dict(base)
    for k, v in top.items():
        if isinstance(v, Mapping) and isinstance(out.get(k), Mapping):
            out[k] = _merge(out[k], v)
        else:
            out[k] = v
    return out


#: Inherited settings that name buses: reset when the child's network does not have them.
_BUS_ARRAYS = ("pv", "load", "prosumer")
_BUS_LISTS = ("pmu_buses", "injection_buses")


def _bus_names(network: str, base_dir: Path) -> tuple[str, ...] | None:
    if network in NETWORK_BUSES:
        return NETWORK_BUSES[network]
    from voltsense.grid.catalog import load_network

    try:
        return load_network(network, base_dir).bus_names
    except ConfigError:
        return None  # the validation reports the network itself


def _fit_to_network(
    base: dict[str, Any], child: Mapping[str, Any], *, base_dir: Path, source: str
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
            "%s: grid.network %r differs from the parent's %r; inherited settings naming "
            "buses it does not have are reset: %s",
            source,
            network,
            parent_network,
            ", ".join(reset),
        )
    return out


def _resolve(name_or_path: str | Path, chain: tuple[str, ...]) -> tuple[dict[str, Any], str, Path]:
    """Raw data (``extends`` resolved), its source label and its base directory."""
    text_name = str(name_or_path)
    if text_name in BUILTIN_SCENARIOS and not Path(text_name).is_file():
        source = f"<built-in {text_name}>"
        data = _parse_toml(builtin_text(text_name), source)
        base_dir = Path.cwd()
    else:
        path = Path(name_or_path).expanduser()
        if not path.is_file():
            raise ConfigError(
                f"unknown scenario {text_name!r}: not a built-in "
                f"({', '.join(BUILTIN_SCENARIOS)}) and no such file"
            )
        source = str(path)
        try:
            text = path.read_text(encoding="utf-8")
        except (OSError, UnicodeDecodeError) as exc:
            raise ConfigError(f"cannot read: {exc}", source=source) from None
        data = _parse_toml(text, source)
        base_dir = path.resolve().parent
    parent = data.pop("extends", None)
    if parent is not None:
        if not isinstance(parent, str):
            raise ConfigError(
                f"extends: expected a scenario name or path, got {parent!r}", source=source
            )
        parent_ref: str | Path = parent
        if parent not in BUILTIN_SCENARIOS:
            candidate = Path(parent).expanduser()
            parent_ref = candidate if candidate.is_absolute() else base_dir / candidate
        if str(parent_ref) in chain or source in chain:
            raise ConfigError(f"extends: cycle {' -> '.join((*chain, source))}", source=source)
        base, _, _ = _resolve(parent_ref, (*chain, source))
        base = _fit_to_network(base, data, base_dir=base_dir, source=source)
        data = _merge(base, data)
    return data, source, base_dir


def load_scenario(
    name_or_path: str | Path = DEFAULT_SCENARIO, *, overrides: Sequence[str] = ()
) -> Scenario:
    """Load and validate a scenario.

    Parameters
    ----------
    name_or_path : str or path
        A built-in name (``desl-2022-07-18``, the default, or ``cigre-lv-residential``) or a
        TOML file. A file may start from another scenario with ``extends = "NAME|FILE"``:
        its tables are merged key by key over the parent's (arrays of tables such as
        ``[[pv]]`` replace the parent's).
    overrides : sequence of str
        ``KEY=VALUE`` items applied before validation, for example ``weather.sky=cloudy``,
        ``measurement.pmu_buses=B01,B11`` or ``pv.PV1.kwp=18``.

    Returns
    -------
    Scenario

    Raises
    ------
    ConfigError
        Unknown name or missing file, bad TOML, or every validation problem at once.
    """
    data, source, base_dir = _resolve(name_or_path, ())
    return parse_scenario(data, overrides=overrides, source=source, base_dir=base_dir)
