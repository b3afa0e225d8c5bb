"""The local safety net: the curves only ever lower the central setpoint, and settle."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from voltsense.control.safety_net import SafetyNet, SafetyNetCurves, settle
from voltsense.errors import ConfigError

CURVES = SafetyNetCurves.above(1.04, offset_pu=0.0005, width_pu=0.004)
S_KVA = np.array([15.0, 25.0])


def _net(**kwargs):
    return SafetyNet(kwargs.pop("curves", CURVES), s_kva=S_KVA, q_capable=[False, True])


volts = st.floats(0.9, 1.2, allow_nan=False)
powers = st.floats(0.0, 30.0, allow_nan=False)
reactive = st.floats(-10.0, 10.0, allow_nan=False)


@settings(max_examples=300, deadline=None)
@given(
    v=st.lists(volts, min_size=2, max_size=2),
    p_set=st.lists(powers, min_size=2, max_size=2),
    q_set=st.lists(reactive, min_size=2, max_size=2),
    avail=st.lists(powers, min_size=2, max_size=2),
)
def test_the_curve_never_raises_output_above_the_central_setpoint(v, p_set, q_set, avail):
    p, q = _net().limits(np.array(v), np.array(p_set), np.array(q_set), np.array(avail))
    assert np.all(p <= np.minimum(p_set, avail) + 1e-12)
    assert np.all(p >= 0.0)
    assert np.all(q <= np.array(q_set) + 1e-12)
    # Below V1 it does nothing at all.
    below = np.array(v) <= CURVES.v1_pu
    assert np.allclose(p[below], np.minimum(np.minimum(p_set, avail), S_KVA)[below])
    assert np.allclose(q[below], np.array(q_set)[below])


@settings(max_examples=100, deadline=None)
@given(v_lo=volts, dv=st.floats(0.0, 0.05), p_set=powers, avail=powers)
def test_a_higher_voltage_never_allows_more(v_lo, dv, p_set, avail):
    net = _net()
    args = (np.full(2, p_set), np.zeros(2), np.full(2, avail))
    p_lo, q_lo = net.limits(np.full(2, v_lo), *args)
    p_hi, q_hi = net.limits(np.full(2, v_lo + dv), *args)
    assert np.all(p_hi <= p_lo + 1e-12) and np.all(q_hi <= q_lo + 1e-12)


def test_the_curve_shape():
    net = _net()
    v = np.array([[1.0405, 1.0405], [1.0425, 1.0425], [1.05, 1.05]])
    p, q = net.limits(v, np.full((3, 2), 10.0), np.zeros((3, 2)), np.full((3, 2), 12.0))
    np.testing.assert_allclose(p, [[10, 10], [5, 5], [0, 0]])
    # volt-var only on the four-quadrant plant: half of 0.44 * 25 kVA absorbed at mid-curve
    np.testing.assert_allclose(q, [[0, 0], [0, -5.5], [0, -11.0]])
    assert net.acts(v).tolist() == [False, True, True]
    assert not net.acts([[np.nan, 1.0]]).any()


def test_settle_reaches_the_closed_form_steady_state():
    """One plant on a linear grid ``v = v0 + k·p``: the fixed point of
    ``p = a·(1 − (v − V1)/w)`` is ``p* = a·(1 − (v0 − V1)/w) / (1 + a·k/w)``."""
    curves = SafetyNetCurves(v1_pu=1.0405, v2_pu=1.0445, volt_var=False)
    net = SafetyNet(curves, s_kva=[20.0], q_capable=[False])
    v0, k, a = 1.035, 1.8e-3, 12.0  # steep: the loop gain a·k/w is 5.4, plain iteration diverges
    w = curves.v2_pu - curves.v1_pu

    def solve(p, q):
        return v0 + k * p

    def deliver(cap, q):
        return np.minimum(cap, a), np.zeros_like(q)

    out = settle(net, solve, deliver, [[20.0]], [[0.0]], [[a]])
    expected = a * (1 - (v0 - curves.v1_pu) / w) / (1 + a * k / w)
    assert out.converged
    np.testing.assert_allclose(out.p_kw, [[expected]], atol=2e-3)
    np.testing.assert_allclose(out.vm_pu, v0 + k * out.p_kw)
    assert curves.v1_pu < out.vm_pu[0, 0] < curves.v2_pu


def test_bad_curves_are_refused_with_every_problem():
    with pytest.raises(ConfigError) as err:
        SafetyNetCurves(v1_pu=1.05, v2_pu=1.04, q_share=2.0)
    assert "v1_pu < v2_pu" in str(err.value) and "q_share" in str(err.value)
