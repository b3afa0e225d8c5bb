"""The control loop shared by simulation and live operation."""

from voltsense.loop.control_loop import (
    ControlLoop,
    CycleRecord,
    LoopCounters,
    LoopSettings,
    MppForecaster,
)
from voltsense.loop.trigger import EventTrigger, TriggerCounters, TriggerReason, TriggerSettings
from voltsense.loop.window import MeasurementWindow, WindowView

__all__ = [
    "ControlLoop",
    "CycleRecord",
    "EventTrigger",
    "LoopCounters",
    "LoopSettings",
    "MeasurementWindow",
    "MppForecaster",
    "TriggerCounters",
    "TriggerReason",
    "TriggerSettings",
    "WindowView",
]
