"""The trigger's one threshold per bus and side (issue 13) fires on the rows the two rules
did, and follows limits changed after the last reference."""

from __future__ import annotations

import numpy as np

from voltsense.loop.trigger import EventTrigger, TriggerSettings


def _two_rules(trigger: EventTrigger, vm: np.ndarray) -> np.ndarray:
    s = trigger.settings
    exp = trigger._expected
    with np.errstate(invalid="ignore"):
        ref_hi = np.where(np.isfinite(exp), exp + s.rise_pu, -np.inf)
        ref_lo = np.where(np.isfinite(exp), exp - s.rise_pu, np.inf)
        over = (vm > trigger.v_max_pu - s.band_pu) & (vm > ref_hi)
        under = (vm < trigger.v_min_pu + s.band_pu) & (vm < ref_lo)
    return np.asarray(over.any(axis=1) | under.any(axis=1))


def test_fires_where_the_two_rules_do() -> None:
    rng = np.random.default_rng(11)
    settings = TriggerSettings(output_jump=0.0, min_interval_s=0, max_per_period=10**6)
    for _ in range(300):
        trigger = EventTrigger(
            settings, v_min_pu=0.96, v_max_pu=1.04, n_meas=4, rating_kw=[10.0], period_s=30
        )
        expected = rng.uniform(0.955, 1.045, 4)
        expected[rng.random(4) < 0.3] = np.nan
        trigger.reset_reference(0, expected_vm_pu=expected, plant_p_kw=[1.0], regular=True)
        vm = rng.uniform(0.95, 1.05, (30, 5))
        vm[rng.random(vm.shape) < 0.1] = np.nan
        want = np.flatnonzero(_two_rules(trigger, vm[:, 1:]))
        found = trigger.first(np.arange(1, 31), vm, np.ones((30, 1)))
        if want.size:
            assert found is not None and found[0] == want[0]
        else:
            assert found is None


def test_limits_changed_after_the_reference_are_used() -> None:
    trigger = EventTrigger(
        TriggerSettings(output_jump=0.0),
        v_min_pu=0.96,
        v_max_pu=1.04,
        n_meas=1,
        rating_kw=[10.0],
        period_s=30,
    )
    trigger.reset_reference(0, expected_vm_pu=[np.nan], plant_p_kw=[1.0], regular=True)
    rows = np.full((3, 2), 1.03)
    assert trigger.first(np.arange(1, 4), rows, np.ones((3, 1))) is None
    trigger.v_max_pu = 1.03
    assert trigger.first(np.arange(1, 4), rows, np.ones((3, 1))) == (0, "overvoltage")
