"""Networks by name or file: the built-in ones, or any pandapower network saved as JSON.

A scenario's ``grid.network`` is one of :data:`BUILTIN_NETWORKS` or the path of a file written
by ``pandapower.to_json`` (relative paths are resolved against the scenario file's folder).
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from pathlib import Path

from voltsense.errors import ConfigError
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


@functools.lru_cache(maxsize=16)
def _load_file(path: str, mtime_ns: int) -> Network:
    import pandapower as pp

    try:
        net = pp.from_json(path)
    except Exception as exc:  # pandapower raises many types on a bad file
        raise ConfigError(
            f"grid.network: {path} is not a pandapower JSON network ({type(exc).__name__}: "
            f"{exc}); write one with pandapower.to_json(net, path)"
        ) from exc
    return Network.from_pandapower(net, name=Path(path).stem)


def load_network(network: str, base_dir: str | Path = ".") -> Network:
    """The network a scenario names: a built-in one, or a pandapower JSON file.

    Raises
    ------
    ConfigError
        Unknown name, missing or unreadable file, or a network ``Network.from_pandapower``
        cannot represent (every offending element listed).
    """
    if is_builtin(network):
        return _builtin(network)()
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
