"""Setpoint actuation: what carries the controller's setpoints to the inverters.

* :mod:`~voltsense.actuation.base`: :class:`Setpoint`, :class:`Delivery`, the
  :class:`Actuator` protocol the control loop uses, :class:`RoutingActuator`;
* :mod:`~voltsense.actuation.simulated`: converters in the grid twin
  (``p = min(p_set, p_available)``, ``q`` within S and PF capability);
* :mod:`~voltsense.actuation.messages` and :mod:`~voltsense.actuation.udp`: the
  HMAC-SHA256-authenticated UDP setpoint datagram, its receiver and sender;
* :mod:`~voltsense.actuation.sunspec_map` and :mod:`~voltsense.actuation.sunspec`:
  SunSpec Modbus TCP (models 1, 103, 120, 121, 123), an inverter-side server and a client.

Importing this package loads only the light pieces (base, simulated); the live endpoints
(``udp``, ``sunspec``, which need asyncio and pymodbus) are imported from their modules.
"""

from __future__ import annotations

from voltsense.actuation.base import (
    Actuator,
    Delivery,
    DeliveryStatus,
    RoutingActuator,
    Setpoint,
    check_bind_host,
    is_loopback_host,
    setpoints_from_arrays,
)
from voltsense.actuation.simulated import (
    DeliveredInjection,
    PlantCapability,
    SetpointArrays,
    SimulatedActuator,
    deliver_injection,
)

__all__ = [
    "Actuator",
    "DeliveredInjection",
    "Delivery",
    "DeliveryStatus",
    "PlantCapability",
    "RoutingActuator",
    "Setpoint",
    "SetpointArrays",
    "SimulatedActuator",
    "check_bind_host",
    "deliver_injection",
    "is_loopback_host",
    "setpoints_from_arrays",
]
