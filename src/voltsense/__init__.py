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
from voltsense.grid import Network, PowerFlowResult, Sensitivities

if TYPE_CHECKING:
    from voltsense import networks


def __getattr__(name: str) -> Any:
    # ``voltsense.networks`` imports pandapower (seconds): load it on first use only.
    if name == "networks":
        import importlib

        return importlib.import_module("voltsense.networks")
    raise AttributeError(f"module 'voltsense' has no attribute {name!r}")


__all__ = [
    "ConfigError",
    "InputDataError",
    "Network",
    "PowerFlowDivergence",
    "PowerFlowResult",
    "ProtocolError",
    "Sensitivities",
    "SolverError",
    "VoltsenseError",
    "__version__",
    "networks",
]
