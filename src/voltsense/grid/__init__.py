"""The grid: network models, batched power flow, model-based sensitivity coefficients."""

from voltsense.grid.network import Network
from voltsense.grid.powerflow import PowerFlowResult
from voltsense.grid.sensitivity import Sensitivities

__all__ = ["Network", "PowerFlowResult", "Sensitivities"]
