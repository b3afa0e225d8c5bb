"""IEEE 1547-2018 volt-var / volt-watt: curves at breakpoints, first-order response, limits."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from voltsense.control import (
    LocalInverterControl,
    LocalSettings,
    PlantSpec,
    first_order_gain,
    volt_var_q_frac,
    volt_watt_p_frac,
)
from voltsense.errors import ConfigError, InputDataError

PV1 = PlantSpec("PV1", "B11", 25.0, 0.9, q_control=False)
PV2 = PlantSpec("PV2", "B09", 25.0, 0.9, q_control=True)


def test_volt_var_category_b_breakpoints() -> None:
    v = np.array([0.85, 0.92, 0.95, 0.98, 1.0, 1.02, 1.05, 1.08, 1.2])
    expected = [0.44, 0.44, 0.22, 0.0, 0.0, 0.0, -0.22, -0.44, -0.44]
    np.testing.assert_allclose(volt_var_q_frac(v), expected, atol=1e-12)


def test_volt_watt_default_breakpoints() -> None:
    v = np.array([1.0, 1.06, 1.07, 1.08, 1.10, 1.2])
    np.testing.assert_allclose(volt_watt_p_frac(v), [1, 1, 0.75, 0.5, 0, 0], atol=1e-12)


def test_curves_take_custom_points_and_broadcast() -> None:
    v = np.array([[1.03, 1.05], [1.06, 1.04]])
    out = volt_watt_p_frac(v, v_pu=(1.04, 1.06), p_frac=(1.0, 0.2))
    np.testing.assert_allclose(out, [[1.0, 0.6], [0.2, 1.0]])


def test_first_order_response_reaches_90_percent_in_the_response_time() -> None:
    for dt in (0.1, 1.0):
        ctl = LocalInverterControl([PV2], LocalSettings(volt_watt=False))
        q = [ctl.step([1.08], [25.0], dt).q_kvar[0] for _ in range(round(5.0 / dt))]
        # after the response time (5 s): 90 % of the step to −44 % of S
        assert q[-1] == pytest.approx(-0.9 * 0.44 * 25.0, rel=1e-12)
        # all along: the exact first-order lag 1 − 10^(−t/T)
        t = np.arange(1, len(q) + 1) * dt
        np.testing.assert_allclose(q, -0.44 * 25.0 * (1 - 10 ** (-t / 5.0)), rtol=1e-12)
    # at low p the PF limit caps the reactive power
    ctl = LocalInverterControl([PV2], LocalSettings(volt_watt=False, volt_var_response_s=0.0))
    assert ctl.step([1.08], [10.0], 1.0).q_kvar[0] == pytest.approx(-PV2.zeta * 10.0)


def test_first_order_gain() -> None:
    assert first_order_gain(10.0, 10.0) == pytest.approx(0.9)
    assert first_order_gain(1.0, 0.0) == 1.0
    g = first_order_gain(1.0, 5.0)
    assert (1 - g) ** 5 == pytest.approx(0.1)


def test_volt_watt_curtails_with_its_lag() -> None:
    ctl = LocalInverterControl([PV1], LocalSettings())
    out = [ctl.step([1.08], [20.0], 1.0).p_kw[0] for _ in range(10)]
    limit = 25.0 * (1 - 0.9 * 0.5)  # after 10 s: 90 % of the way to 0.5
    assert out[-1] == pytest.approx(limit)
    assert all(a >= b for a, b in itertools.pairwise(out))
    # below V1 the available power passes through
    ctl.reset()
    assert ctl.step([1.05], [20.0], 1.0).p_kw[0] == 20.0


def test_tighter_volt_watt_acts_at_1_04() -> None:
    st_ = LocalSettings(volt_watt_v_pu=(1.04, 1.06), volt_watt_response_s=0.0)
    ctl = LocalInverterControl([PV1], st_)
    p = ctl.step([1.05], [25.0], 1.0).p_kw[0]
    assert p == pytest.approx(12.5)


def test_available_reference() -> None:
    st_ = LocalSettings(volt_watt_reference="available", volt_watt_response_s=0.0)
    ctl = LocalInverterControl([PV1], st_)
    assert ctl.step([1.08], [10.0], 1.0).p_kw[0] == pytest.approx(5.0)


def test_reactive_priority_reduces_p_at_the_rating() -> None:
    plant = PlantSpec("PV", "B", 10.0, 0.8, q_control=True)  # ζ = 0.75, sin φ = 0.6
    fast = {"volt_var_response_s": 0.0, "volt_watt": False}
    ctl = LocalInverterControl([plant], LocalSettings(**fast))
    p, q = ctl.step([1.2], [10.0], 1.0)
    assert q[0] == pytest.approx(-4.4)  # 44 % of S
    assert p[0] == pytest.approx(math.sqrt(100 - 4.4**2))
    ctl = LocalInverterControl([plant], LocalSettings(priority="active", **fast))
    p, q = ctl.step([1.2], [10.0], 1.0)
    assert p[0] == 10.0 and q[0] == 0.0


@settings(max_examples=100, deadline=None)
@given(
    v=st.lists(st.floats(0.8, 1.2), min_size=2, max_size=2),
    avail=st.lists(st.floats(0.0, 40.0), min_size=2, max_size=2),
    pf=st.sampled_from([0.8, 0.9, 0.95, 1.0]),
    priority=st.sampled_from(["reactive", "active"]),
    steps=st.integers(1, 5),
)
def test_limits_always_hold(v: list, avail: list, pf: float, priority: str, steps: int) -> None:
    plants = [PlantSpec("A", "B", 20.0, pf, False), PlantSpec("C", "D", 20.0, pf, True)]
    ctl = LocalInverterControl(plants, LocalSettings(priority=priority))  # type: ignore[arg-type]
    for _ in range(steps):
        p, q = ctl.step(v, avail, 1.0)
    zeta = plants[0].zeta
    assert np.all(p >= 0) and np.all(p <= np.array(avail) + 1e-12)
    assert q[0] == 0.0
    assert np.all(np.abs(q) <= zeta * p + 1e-9)
    assert np.all(p**2 + q**2 <= 400.0 + 1e-9)


def test_nan_voltage_holds_the_state() -> None:
    ctl = LocalInverterControl([PV2], LocalSettings())
    ctl.step([1.08], [20.0], 1.0)
    before = ctl.q_frac_state.copy()
    out = ctl.step([np.nan], [np.nan], 1.0)
    np.testing.assert_array_equal(ctl.q_frac_state, before)
    assert out.p_kw[0] == 0.0  # NaN availability read as 0


def test_step_rejects_wrong_shapes_and_dt() -> None:
    ctl = LocalInverterControl([PV1, PV2], LocalSettings())
    with pytest.raises(InputDataError, match=r"\(2,\)"):
        ctl.step([1.0], [1.0, 2.0], 1.0)
    with pytest.raises(InputDataError, match="dt_s"):
        ctl.step([1.0, 1.0], [1.0, 2.0], 0.0)


def test_settings_list_every_problem() -> None:
    with pytest.raises(ConfigError) as info:
        LocalSettings(
            volt_var_v_pu=(1.0, 0.9, 1.02, 1.08),  # type: ignore[arg-type]
            volt_var_q_frac=(2.0, 0, 0, -0.44),  # type: ignore[arg-type]
            volt_watt_v_pu=(1.1, 1.06),
            volt_watt_response_s=-1.0,
            priority="both",  # type: ignore[arg-type]
        )
    assert len(info.value.problems) == 5


def test_settings_from_mapping_rejects_unknown_keys() -> None:
    s = LocalSettings.from_mapping({"volt_watt_v_pu": [1.04, 1.06]})
    assert s.volt_watt_v_pu == (1.04, 1.06)
    with pytest.raises(ConfigError, match="'volt_wat'"):
        LocalSettings.from_mapping({"volt_wat": True})
