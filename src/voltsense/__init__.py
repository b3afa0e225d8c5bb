"""voltsense: measurement-based robust voltage control of distribution grids.

The public API is what this module exports; see ``docs/`` for conventions
(units in names, generator sign, time-first arrays).
"""

from __future__ import annotations

from voltsense import networks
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
