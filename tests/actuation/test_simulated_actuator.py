"""The in-simulation converters: the delivery rule against a scalar reference, properties."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from voltsense.actuation import (
    Actuator,
    PlantCapability,
    Setpoint,
    SimulatedActuator,
    deliver_injection,
)
from voltsense.errors import ConfigError


def _reference(
    p_set: float, q_set: float, p_av: float, s: float, pf: float, q_ok: bool
) -> tuple[float, float]:
    """Scalar statement of the rule, written independently of the vectorised code."""
    p_set = 0.0 if math.isnan(p_set) else p_set
    p_av = 0.0 if not math.isfinite(p_av) else p_av
    p = max(0.0, min(p_set, p_av, s))
    if not q_ok or math.isnan(q_set) or math.isinf(q_set):
        return p, 0.0
    by_rating = math.sqrt(max(s * s - p * p, 0.0))
    by_pf = p * math.tan(math.acos(pf))
    q_max = min(by_rating, by_pf)
    return p, max(-q_max, min(q_set, q_max))


finite = st.floats(-50.0, 80.0, allow_nan=False)


@settings(max_examples=300, deadline=None)
@given(
    p_set=st.one_of(finite, st.just(math.inf), st.just(math.nan)),
    q_set=st.one_of(st.floats(-60.0, 60.0), st.just(math.nan)),
    p_av=st.one_of(finite, st.just(math.nan)),
    s=st.floats(0.5, 60.0),
    pf=st.floats(0.05, 1.0),
    q_ok=st.booleans(),
)
def test_rule_matches_scalar_reference_and_respects_capability(
    p_set: float, q_set: float, p_av: float, s: float, pf: float, q_ok: bool
) -> None:
    out = deliver_injection(p_set, q_set, p_av, s_kva=s, pf_min=pf, q_capable=q_ok)
    p_ref, q_ref = _reference(p_set, q_set, p_av, s, pf, q_ok)
    assert float(out.p_kw) == pytest.approx(p_ref, rel=1e-12, abs=1e-12)
    assert float(out.q_kvar) == pytest.approx(q_ref, rel=1e-9, abs=1e-9)
    p, q = float(out.p_kw), float(out.q_kvar)
    assert 0.0 <= p <= s
    if math.isfinite(p_av):
        assert p <= max(p_av, 0.0)
    assert p * p + q * q <= s * s * (1 + 1e-9)
    assert abs(q) <= p * math.sqrt(1 - pf * pf) / pf + 1e-9
    if not q_ok:
        assert q == 0.0


def test_time_first_arrays_match_elementwise_reference() -> None:
    rng = np.random.default_rng(7)
    t, n = 50, 3
    p_set = rng.uniform(-5, 30, (t, n))
    p_set[rng.random((t, n)) < 0.2] = np.inf
    q_set = rng.uniform(-20, 20, (t, n))
    p_av = rng.uniform(-1, 30, (t, n))
    s = np.array([21.0, 27.0, 10.0])
    pf = np.array([1.0, 0.85, 0.9])
    q_ok = np.array([False, True, True])
    out = deliver_injection(p_set, q_set, p_av, s_kva=s, pf_min=pf, q_capable=q_ok)
    assert out.p_kw.shape == out.q_kvar.shape == (t, n)
    for k in range(t):
        for j in range(n):
            p_ref, q_ref = _reference(p_set[k, j], q_set[k, j], p_av[k, j], s[j], pf[j], q_ok[j])
            assert out.p_kw[k, j] == pytest.approx(p_ref, abs=1e-12)
            assert out.q_kvar[k, j] == pytest.approx(q_ref, abs=1e-9)


def test_feasible_setpoint_is_delivered_as_computed() -> None:
    out = deliver_injection(8.0, -2.0, 15.0, s_kva=27.0, pf_min=0.85, q_capable=True)
    assert (float(out.p_kw), float(out.q_kvar)) == (8.0, -2.0)


def test_simulated_actuator_holds_latest_setpoints_and_expires_them() -> None:
    act = SimulatedActuator(
        [PlantCapability("PV1", 21.0, q_capable=False), PlantCapability("PV2", 27.0, 0.85)]
    )
    assert isinstance(act, Actuator)
    assert act.plants == ("PV1", "PV2")
    out = act.deliver([12.0, 20.0])  # before any setpoint: uncapped, q = 0
    np.testing.assert_array_equal(out.p_kw, [12.0, 20.0])
    np.testing.assert_array_equal(out.q_kvar, [0.0, 0.0])
    act.send(
        [
            Setpoint("PV1", 5.0, 3.0, valid_until=1000.0),
            Setpoint("PV2", 10.0, 4.0),
            Setpoint("PV9", 1.0),
        ]
    )
    out = act.deliver([[12.0, 20.0], [3.0, 5.0]], now=999.0)
    np.testing.assert_array_equal(out.p_kw, [[5.0, 10.0], [3.0, 5.0]])
    # PV1 is P only; PV2 at 5 kW is limited by PF_min: q <= 5·tan(acos 0.85) < 4
    np.testing.assert_allclose(out.q_kvar, [[0.0, 4.0], [0.0, 5.0 * math.tan(math.acos(0.85))]])
    out = act.deliver([12.0, 20.0], now=1001.0)  # PV1's setpoint has expired
    np.testing.assert_array_equal(out.p_kw, [12.0, 10.0])
    c = act.counters
    assert (c["setpoints_sent"], c["unknown_plant"], c["setpoints_expired"]) == (2, 1, 1)
    with pytest.raises(ValueError, match="expected"):
        act.deliver([1.0, 2.0, 3.0])


def test_capability_and_actuator_validation() -> None:
    with pytest.raises(ConfigError) as info:
        PlantCapability("", -1.0, pf_min=1.5)
    assert len(info.value.problems) == 3
    with pytest.raises(ConfigError, match="duplicate"):
        SimulatedActuator([PlantCapability("PV1", 1.0), PlantCapability("PV1", 2.0)])
    with pytest.raises(TypeError):
        deliver_injection(1.0, 0.0, 1.0, s_kva=1.0, pf_min=1.0, q_capable=True, foo=1)  # type: ignore[call-arg]
    assert PlantCapability("PV2", 27.0, 0.85).q_per_p == pytest.approx(math.tan(math.acos(0.85)))
    assert PlantCapability("PV1", 21.0, 0.85, q_capable=False).q_per_p == 0.0
