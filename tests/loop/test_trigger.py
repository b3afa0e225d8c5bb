"""Event-triggered cycles: when they fire, and how chattering is bounded."""

from __future__ import annotations

import numpy as np
import pytest

from voltsense.errors import ConfigError
from voltsense.loop import EventTrigger, TriggerSettings

N_MEAS = 3
RATING = np.array([10.0, 20.0])


def _trigger(**kwargs):
    trig = EventTrigger(
        TriggerSettings(**kwargs),
        v_min_pu=0.96,
        v_max_pu=1.04,
        n_meas=N_MEAS,
        rating_kw=RATING,
        period_s=30,
    )
    trig.reset_reference(
        30, expected_vm_pu=np.full(N_MEAS, 1.035), plant_p_kw=[5.0, 10.0], regular=True
    )
    return trig


def _rows(seconds, vm_out, p=(5.0, 10.0)):
    sec = np.asarray(seconds)
    vm = np.column_stack([np.full(sec.size, 1.02), np.broadcast_to(vm_out, (sec.size, N_MEAS))])
    return sec, vm, np.tile(np.asarray(p, dtype=float), (sec.size, 1))


def test_quiet_rows_and_a_bus_held_at_its_prediction_do_not_trigger():
    trig = _trigger()
    assert trig.first(*_rows(range(30, 59), 1.035)) is None
    # Just under the limit but where the last cycle put it: no trigger.
    trig.reset_reference(
        60, expected_vm_pu=np.full(N_MEAS, 1.0395), plant_p_kw=[5.0, 10.0], regular=True
    )
    assert trig.first(*_rows(range(60, 89), [1.0395, 1.0390, 1.0397])) is None


def test_an_unexpected_rise_past_the_band_triggers_at_its_row():
    trig = _trigger()
    vm = np.full((29, N_MEAS), 1.035)
    vm[12, 1] = 1.0379  # 2.9 mV above the prediction but inside the band (edge 1.038)
    vm[20, 2] = 1.0392  # outside the band and 4.2 mV above the prediction
    sec = np.arange(30, 59)
    found = trig.first(sec, np.column_stack([np.full(29, 1.02), vm]), np.tile([5.0, 10.0], (29, 1)))
    assert found == (20, "overvoltage")


def test_undervoltage_and_output_jumps_trigger():
    trig = _trigger()
    low = [1.035, 0.9605, 1.035]  # bus 2 below v_min + 0.002
    # Row 29 would run a cycle at 30, where the regular one ran: suppressed. Row 30 fires:
    # a triggered cycle may follow a regular one by a second.
    assert trig.first(*_rows([29, 30, 40], low)) == (1, "undervoltage")
    assert trig.counters.suppressed_interval == 1
    # PV2 moves 6 kW = 30 % of its 20 kW rating: more than the 25 % default.
    sec, vm, p = _rows(range(31, 41), 1.035)
    p[7, 1] = 16.0
    assert trig.first(sec, vm, p) == (7, "output_jump")
    p[7, 1] = 14.0  # 20 %: not enough
    assert trig.first(sec, vm, p) is None


def test_min_interval_and_cap_bound_the_chattering():
    """A voltage stuck above everything the cycles expect triggers at most
    ``max_per_period`` cycles per period, at least ``min_interval_s`` apart."""
    trig = _trigger(min_interval_s=5, max_per_period=2)
    ran = []
    last_triggered = -100
    second = 31
    while second < 30 + 3 * 30:
        regular = second % 30 == 0
        if regular:
            trig.reset_reference(
                second, expected_vm_pu=np.full(N_MEAS, 1.035), plant_p_kw=[5, 10], regular=True
            )
        found = trig.first(*_rows([second], 1.05))
        if found is not None and (second + 1) % 30:
            trig.record_triggered(found[1], second + 1)
            # the triggered cycle expects what it measured minus nothing: keep the old
            # prediction, as a controller that cannot fix it would
            trig.reset_reference(
                second + 1,
                expected_vm_pu=np.full(N_MEAS, 1.035),
                plant_p_kw=[5, 10],
                regular=False,
            )
            ran.append(second + 1)
            assert second + 1 - last_triggered >= 5
            last_triggered = second + 1
        second += 1
    per_period = np.bincount(np.asarray(ran) // 30)
    assert per_period.max() == 2 and trig.counters.triggered == len(ran) == 6
    assert trig.counters.suppressed_interval > 0 and trig.counters.suppressed_cap > 0
    # Each suppressed second is counted once, however often it is looked at.
    before = trig.counters.suppressed_cap
    trig.first(*_rows([second - 1], 1.05))
    trig.first(*_rows([second - 1], 1.05))
    assert trig.counters.suppressed_cap - before <= 1


def test_disabled_or_before_the_first_cycle_it_never_fires():
    trig = _trigger(enabled=False)
    assert trig.first(*_rows([31], 1.06)) is None
    fresh = EventTrigger(
        TriggerSettings(),
        v_min_pu=0.96,
        v_max_pu=1.04,
        n_meas=N_MEAS,
        rating_kw=RATING,
        period_s=30,
    )
    assert fresh.first(*_rows([1], 1.06)) is None


def test_settings_list_every_problem():
    with pytest.raises(ConfigError) as err:
        TriggerSettings(band_pu=-1, rise_pu=float("nan"), min_interval_s=1.5, max_per_period=-1)
    text = str(err.value)
    for key in ("band_pu", "rise_pu", "min_interval_s", "max_per_period"):
        assert key in text
