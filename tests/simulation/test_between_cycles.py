"""Between the cycles: a slack step triggers one extra cycle; the safety net caps the peak."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from voltsense.simulation.engine import prepare, simulate

# 08:58-09:01 on the day where the slack steps by 10 mV at 08:59:12 (docs/control.md).
STEP = ["slack.vm_pu=1.03", "seed=5", "time.start_s=32280", "time.duration_s=180"]
STEP_AT = pd.Timestamp("2022-07-18 08:59:12", tz="UTC")


@pytest.fixture(scope="module")
def step_runs():
    on = prepare("desl-2022-07-18", overrides=STEP)
    off = prepare(
        "desl-2022-07-18",
        overrides=[*STEP, "control.trigger.enabled=false", "control.safety_net.enabled=false"],
    )
    return {"on": simulate(on, "robust"), "off": simulate(off, "robust")}


def test_the_slack_step_is_there(step_runs):
    r = step_runs["off"]
    k = r.index.get_loc(STEP_AT)
    assert r.vm_slack_pu[k] - r.vm_slack_pu[k - 1] > 0.009
    # Without either, the feeder sits ~9 mV above the limit until the next cycle (18 s).
    vmax = np.nanmax(r.vm_pu, axis=1)
    assert vmax[k] > 1.048 and np.all(vmax[k : k + 17] > 1.045)
    assert r.metrics["timing"]["triggered_cycles"] == 0


def test_a_slack_step_triggers_exactly_one_extra_cycle(step_runs):
    r = step_runs["on"]
    cycles = r.cycles
    triggered = cycles[cycles["triggered"] != ""]
    assert list(triggered["timestamp"]) == [STEP_AT + pd.Timedelta(seconds=1)]
    assert list(triggered["triggered"]) == ["overvoltage"]
    assert r.metrics["timing"]["triggered_cycles"] == 1
    assert r.details["triggered_cycles"] == {"overvoltage": 1}
    # The regular schedule is unchanged: every multiple of 30 s is still a cycle.
    regular = cycles[cycles["triggered"] == ""]["timestamp"]
    assert all(t.second % 30 == 0 for t in regular) and len(regular) == 180 // 30 - 1


def test_the_safety_net_and_the_extra_cycle_hold_the_step(step_runs):
    r = step_runs["on"]
    vmax = np.nanmax(r.vm_pu, axis=1)
    k = r.index.get_loc(STEP_AT)
    # The curves act within the second of the step; the extra cycle takes over after it.
    assert vmax[k] <= 1.043
    assert np.all(vmax[k + 1 : k + 18] <= 1.041)
    assert r.details["safety_net_seconds"] > 0
    # The curves only ever lowered what the central setpoints allowed.
    assert np.all(r.p_pv_kw <= np.minimum(r.p_set_kw, r.p_mpp_kw) + 1e-6)


def test_the_clear_sky_bound_is_above_the_persistence_forecast_under_clouds():
    from voltsense.simulation.twin_sensors import mpp_forecaster

    window = ["weather.sky=cloudy", "seed=99", "time.start_s=43200", "time.duration_s=1800"]
    persist = prepare("desl-2022-07-18", overrides=window)
    bound = prepare("desl-2022-07-18", overrides=[*window, "control.mpp_forecast=clearsky"])
    f_persist = mpp_forecaster(persist.inputs, period_s=30)
    f_bound = mpp_forecaster(bound.inputs, period_s=30)
    day = persist.inputs.day
    above = 0
    for second in range(30, day.n_steps, 30):
        ghi, temp = day.ghi[second - 30 : second], day.temp_air[second - 30 : second]
        a, b = f_persist(ghi, temp, second), f_bound(ghi, temp, second)
        assert np.all(b >= a - 1e-9)
        above += bool(np.any(b > a + 0.5))
    assert above > 0  # clouds in the window: the bound lets the plants give more
