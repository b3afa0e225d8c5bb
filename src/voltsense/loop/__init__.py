"""The control loop shared by simulation and live operation."""

from voltsense.loop.control_loop import (
    ControlLoop,
    CycleRecord,
    LoopCounters,
    LoopSettings,
    MppForecaster,
)
from voltsense.loop.setup import (
    CENTRAL_CONTROLLERS,
    ControllerSettings,
    LoopSetup,
    MarginSettings,
    build_loop,
    loop_setup,
)
from voltsense.loop.trigger import EventTrigger, TriggerCounters, TriggerReason, TriggerSettings
from voltsense.loop.window import MeasurementWindow, WindowView

__all__ = [
    "CENTRAL_CONTROLLERS",
    "ControlLoop",
    "ControllerSettings",
    "CycleRecord",
    "EventTrigger",
    "LoopCounters",
    "LoopSettings",
    "LoopSetup",
    "MarginSettings",
    "MeasurementWindow",
    "MppForecaster",
    "TriggerCounters",
    "TriggerReason",
    "TriggerSettings",
    "WindowView",
    "build_loop",
    "loop_setup",
]
