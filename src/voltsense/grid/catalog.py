"""Networks by name or file: the built-in ones, or any pandapower network saved as JSON.

A scenario's ``grid.network`` is one of :data:`BUILTIN_NETWORKS` or the path of a file written
by ``pandapower.to_json`` (relative paths are resolved against the scenario file's folder).
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pandas as pd

from voltsense.errors import ConfigError
from voltsense.grid.from_pandapower import ELEMENT_COLUMNS, injection_elements
from voltsense.grid.network import Network

BUILTIN_NETWORKS: tuple[str, ...] = ("desl-microgrid", "cigre-lv-residential")


def _builtin(name: str) -> Callable[[], Network]:
    from voltsense.networks import cigre_lv_residential, desl_microgrid

    return {"desl-microgrid": desl_microgrid, "cigre-lv-residential": cigre_lv_residential}[name]


def is_builtin(network: str) -> bool:
    """True for the name of a built-in network."""
    return network in BUILTIN_NETWORKS


def network_path(network: str, base_dir: str | Path = ".") -> Path:
    """The file a non-built-in ``grid.network`` names, resolved against ``base_dir``."""
    path = Path(network).expanduser()
    return path if path.is_absolute() else Path(base_dir) / path


@dataclass(frozen=True, eq=False)
class NetworkSource:
    """A network with what its pandapower net carried besides the grid itself.

    Attributes
    ----------
    network : Network
        The grid model.
    elements : pandas.DataFrame
        The net's own in-service loads, static generators and storage
        (:func:`~voltsense.grid.from_pandapower.injection_elements`; empty for DESL).
    profiles : dict of str to pandas.DataFrame
        SimBench's ``net.profiles`` (``load``, ``renewables``, ``storage``, ...; each with a
        ``time`` column), empty when the net has none.
    """

    network: Network
    elements: pd.DataFrame
    profiles: dict[str, pd.DataFrame] = field(default_factory=dict)


def _source(net: Any, name: str) -> NetworkSource:
    network = Network.from_pandapower(net, name=name)
    elements = injection_elements(
        net, pandapower_bus=network.pandapower_bus, bus_names=network.bus_names
    )
    raw = net.get("profiles", None)
    profiles = (
        {str(k): v for k, v in raw.items() if isinstance(v, pd.DataFrame) and len(v)}
        if isinstance(raw, dict)
        else {}
    )
    return NetworkSource(network=network, elements=elements, profiles=profiles)


@functools.lru_cache(maxsize=16)
def _load_file(path: str, mtime_ns: int) -> NetworkSource:
    import pandapower as pp

    try:
        net = pp.from_json(path)
    except Exception as exc:  # pandapower raises many types on a bad file
        raise ConfigError(
            f"grid.network: {path} is not a pandapower JSON network ({type(exc).__name__}: "
            f"{exc}); write one with pandapower.to_json(net, path)"
        ) from exc
    return _source(net, Path(path).stem)


@functools.lru_cache(maxsize=4)
def _builtin_source(name: str) -> NetworkSource:
    if name == "cigre-lv-residential":
        from voltsense.networks import cigre_lv_residential_pandapower

        return _source(cigre_lv_residential_pandapower(), name)
    return NetworkSource(
        network=_builtin_network(name), elements=pd.DataFrame(columns=list(ELEMENT_COLUMNS))
    )


def load_network(network: str, base_dir: str | Path = ".") -> Network:
    """The network a scenario names: a built-in one, or a pandapower JSON file.

    Raises
    ------
    ConfigError
        Unknown name, missing or unreadable file, or a network ``Network.from_pandapower``
        cannot represent (every offending element listed).
    """
    if is_builtin(network):
        return _builtin_network(network)
    return network_source(network, base_dir).network


@functools.lru_cache(maxsize=4)
def _builtin_network(name: str) -> Network:
    """A built-in network, built once per process (issue 13: building the pandapower net
    and reading it back is a sixth of ``prepare``); like a file's (:func:`_load_file`), the
    same ``Network`` is handed to every scenario that names it."""
    return _builtin(name)()


def network_source(network: str, base_dir: str | Path = ".") -> NetworkSource:
    """The network a scenario names with the net's own elements and SimBench profiles.

    Raises
    ------
    ConfigError
        As :func:`load_network`.
    """
    if is_builtin(network):
        return _builtin_source(network)
    path = network_path(network, base_dir)
    if path.suffix.lower() != ".json" or not path.is_file():
        raise ConfigError(
            f"grid.network: {network!r} is neither a built-in network nor a pandapower JSON "
            f"file{'' if path.suffix.lower() != '.json' else f' ({path} does not exist)'}; "
            f"allowed: {', '.join(repr(n) for n in BUILTIN_NETWORKS)} or a path to a .json file "
            "written by pandapower.to_json"
        )
    resolved = path.resolve()
    return _load_file(str(resolved), resolved.stat().st_mtime_ns)
