"""Setpoint, RoutingActuator and the loopback rule."""

from __future__ import annotations

import math

import pytest

from voltsense.actuation import (
    Actuator,
    PlantCapability,
    RoutingActuator,
    Setpoint,
    SimulatedActuator,
    check_bind_host,
    is_loopback_host,
    setpoints_from_arrays,
)
from voltsense.errors import ConfigError


def test_setpoint_validation() -> None:
    assert Setpoint("PV1", math.inf).q_kvar == 0.0
    for bad in (
        {"plant": "", "p_kw": 1.0},
        {"plant": "PV1", "p_kw": -1.0},
        {"plant": "PV1", "p_kw": math.nan},
        {"plant": "PV1", "p_kw": 1.0, "q_kvar": math.inf},
        {"plant": "PV1", "p_kw": 1.0, "valid_until": math.nan},
    ):
        with pytest.raises(ValueError, match="invalid setpoint"):
            Setpoint(**bad)  # type: ignore[arg-type]


def test_routing_dispatches_by_plant_and_sums_counters() -> None:
    a = SimulatedActuator([PlantCapability("PV1", 21.0)])
    b = SimulatedActuator([PlantCapability("PV2", 27.0), PlantCapability("PV3", 5.0)])
    routing = RoutingActuator({"PV1": a, "PV2": b, "PV3": b})
    assert isinstance(routing, Actuator)
    routing.send(
        [Setpoint("PV1", 1.0), Setpoint("PV2", 2.0), Setpoint("PV3", 3.0), Setpoint("PV4", 4.0)]
    )
    assert a.setpoints().p_kw.tolist() == [1.0]
    assert b.setpoints().p_kw.tolist() == [2.0, 3.0]
    assert routing.counters["setpoints_sent"] == 3  # b counted once, not per route
    assert routing.counters["unknown_plant"] == 1
    with pytest.raises(ConfigError, match="allowed: an Actuator"):
        RoutingActuator({"PV1": object()})  # type: ignore[dict-item]


@pytest.mark.parametrize(
    ("host", "loopback"),
    [
        ("127.0.0.1", True),
        ("127.1.2.3", True),
        ("::1", True),
        ("localhost", True),
        ("0.0.0.0", False),
        ("", False),
        ("192.168.1.10", False),
        ("::", False),
        ("pmu1.example.org", False),
    ],
)
def test_loopback_hosts(host: str, loopback: bool) -> None:
    assert is_loopback_host(host) is loopback
    if loopback:
        check_bind_host(host, allow_non_loopback=False, where="test")
    else:
        with pytest.raises(ConfigError, match="allow_non_loopback"):
            check_bind_host(host, allow_non_loopback=False, where="test")
        check_bind_host(host, allow_non_loopback=True, where="test")


def test_setpoints_from_controller_arrays() -> None:
    sps = setpoints_from_arrays(["PV1", "PV2"], [5.0, 21.0], [0.0, -1.5], valid_until=100.0)
    assert sps == [Setpoint("PV1", 5.0, 0.0, 100.0), Setpoint("PV2", 21.0, -1.5, 100.0)]
    with pytest.raises(ValueError, match="lengths"):
        setpoints_from_arrays(["PV1"], [1.0, 2.0], [0.0])
