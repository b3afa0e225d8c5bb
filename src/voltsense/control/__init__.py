"""Voltage controllers: the robust Bertsimas–Sim QP and its baselines (docs/method.md).

Build one with :func:`make_controller` (``"robust"``, ``"nonrobust"``, ``"oracle"``,
``"local"``, ``"none"``) and call ``controller.solve(ControlInputs(...))`` every period;
the result is a :class:`Setpoints`. :class:`DisturbanceMargin` learns the margins that
tighten the limits; :class:`LocalInverterControl` runs the IEEE 1547-2018 curves at the
inverters every second. See ``docs/control.md``.
"""

from __future__ import annotations

from voltsense.control.budget import protection
from voltsense.control.local import (
    LocalInverterControl,
    LocalOutput,
    LocalSettings,
    first_order_gain,
    volt_var_q_frac,
    volt_watt_p_frac,
)
from voltsense.control.margin import DisturbanceMargin, Margin, excursions
from voltsense.control.registry import CONTROLLER_NAMES, PassthroughController, make_controller
from voltsense.control.robust import DEFAULT_PENALTY, RobustController, predict_voltage
from voltsense.control.types import ControlInputs, Controller, PlantSpec, Setpoints, Status

__all__ = [
    "CONTROLLER_NAMES",
    "DEFAULT_PENALTY",
    "ControlInputs",
    "Controller",
    "DisturbanceMargin",
    "LocalInverterControl",
    "LocalOutput",
    "LocalSettings",
    "Margin",
    "PassthroughController",
    "PlantSpec",
    "RobustController",
    "Setpoints",
    "Status",
    "excursions",
    "first_order_gain",
    "make_controller",
    "predict_voltage",
    "protection",
    "volt_var_q_frac",
    "volt_watt_p_frac",
]
