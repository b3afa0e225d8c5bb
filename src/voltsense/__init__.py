"""voltsense: measurement-based robust voltage control of distribution grids.

The public API is what this module exports; see ``docs/`` for conventions
(units in names, generator sign, time-first arrays).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from voltsense._version import __version__
from voltsense.errors import (
    ConfigError,
    InputDataError,
    PowerFlowDivergence,
    ProtocolError,
    SolverError,
    VoltsenseError,
)

if TYPE_CHECKING:
    from voltsense import networks
    from voltsense.grid import Network, PowerFlowResult, Sensitivities
    from voltsense.scenario import load_scenario
    from voltsense.simulation.engine import prepare, simulate
    from voltsense.simulation.result import SimulationResult

#: Names loaded on first use (pandapower, pvlib and the controllers take seconds to import;
#: the grid package is never imported by ``voltsense run`` or ``record``, docs/live.md).
_LAZY = {
    "Network": ("voltsense.grid", "Network"),
    "PowerFlowResult": ("voltsense.grid", "PowerFlowResult"),
    "Sensitivities": ("voltsense.grid", "Sensitivities"),
    "networks": ("voltsense.networks", None),
    "simulate": ("voltsense.simulation.engine", "simulate"),
    "prepare": ("voltsense.simulation.engine", "prepare"),
    "load_scenario": ("voltsense.scenario", "load_scenario"),
    "SimulationResult": ("voltsense.simulation.result", "SimulationResult"),
}


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        import importlib

        module_name, attribute = _LAZY[name]
        module = importlib.import_module(module_name)
        return module if attribute is None else getattr(module, attribute)
    raise AttributeError(f"module 'voltsense' has no attribute {name!r}")


__all__ = [
    "ConfigError",
    "InputDataError",
    "Network",
    "PowerFlowDivergence",
    "PowerFlowResult",
    "ProtocolError",
    "Sensitivities",
    "SimulationResult",
    "SolverError",
    "VoltsenseError",
    "__version__",
    "load_scenario",
    "networks",
    "prepare",
    "simulate",
]
