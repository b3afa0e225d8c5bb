"""The control loop shared by simulation and live operation."""

from voltsense.loop.control_loop import (
    ControlLoop,
    CycleRecord,
    LoopCounters,
    LoopSettings,
    MppForecaster,
)
from voltsense.loop.window import MeasurementWindow, WindowView

__all__ = [
    "ControlLoop",
    "CycleRecord",
    "LoopCounters",
    "LoopSettings",
    "MeasurementWindow",
    "MppForecaster",
    "WindowView",
]
