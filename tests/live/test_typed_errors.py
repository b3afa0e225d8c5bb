"""Issue 10: ``actuation`` raises the project's typed errors (still compatible with the
built-in classes callers caught before)."""

from __future__ import annotations

import asyncio
import math

import pytest

from voltsense.actuation.base import (
    ActuationError,
    RoutingActuator,
    Setpoint,
    setpoints_from_arrays,
)
from voltsense.actuation.messages import SetpointMessage
from voltsense.actuation.sunspec import InverterRating, SunSpecServer
from voltsense.actuation.sunspec_map import CONTROLS, UnknownPointError
from voltsense.actuation.udp import SetpointReceiver, UdpSetpointSender
from voltsense.errors import ConfigError, InputDataError, VoltsenseError

KEY = b"0123456789abcdef0123456789abcdef"


def test_bad_values_are_input_data_errors() -> None:
    with pytest.raises(InputDataError, match="invalid setpoint"):
        Setpoint("PV1", -1.0)
    with pytest.raises(InputDataError, match="lengths"):
        setpoints_from_arrays(["PV1"], [1.0, 2.0], [0.0])
    with pytest.raises(InputDataError, match="invalid setpoint message"):
        SetpointMessage("setpoint", 1, 1, 1, 0, "PV1", math.nan, 0.0)
    with pytest.raises(UnknownPointError, match="no point 'Bogus'") as info:
        CONTROLS.point("Bogus")
    assert isinstance(info.value, VoltsenseError) and isinstance(info.value, KeyError)


def test_endpoints_used_before_start_raise_actuation_errors() -> None:
    receiver = SetpointReceiver(key=KEY, plants={"PV1"}, on_setpoint=lambda sp: None)
    with pytest.raises(ActuationError, match="not started"):
        _ = receiver.address
    server = SunSpecServer(plant="PV2", rating=InverterRating(s_kva=27.0), on_setpoint=print)
    with pytest.raises(ActuationError, match="not started"):
        _ = server.address
    sender = UdpSetpointSender({"PV1": ("127.0.0.1", 9)}, key=KEY)

    async def send() -> None:
        sender.send([Setpoint("PV1", 1.0)])

    with pytest.raises(ActuationError, match="before start"):
        asyncio.run(send())
    assert issubclass(ActuationError, RuntimeError) and issubclass(ActuationError, VoltsenseError)


def test_a_route_that_is_no_actuator_is_a_config_error() -> None:
    with pytest.raises(ConfigError, match=r"route of plant 'PV1'.*allowed: an Actuator"):
        RoutingActuator({"PV1": object()})  # type: ignore[dict-item]
