"""An upstream tap step inside the closed loop: its pair is left out and counted, and the
plants' coefficients do not move (docs/estimation.md, "The slack regressor")."""

from __future__ import annotations

import numpy as np

from voltsense.simulation.engine import prepare, simulate

#: Tuning day 101/clear/1.02 around its 04:56:07 UTC tap (-0.01 pu). Taps that lift a voltage
#: out of what the last cycle expected are often caught by the event trigger first (their row
#: becomes a gap); this one, in the middle of a period, is not.
TAP_DAY = [
    "seed=101",
    "weather.sky=clear",
    "slack.vm_pu=1.02",
    "time.start_s=17400",
    "time.duration_s=900",
]


def test_the_tap_steps_pair_is_dropped_counted_and_harmless() -> None:
    result = simulate(prepare("desl-2022-07-18", overrides=TAP_DAY), "robust")
    assert result.details["slack_step_pairs_dropped"] == 1
    assert not result.details["triggered_cycles"]
    coefs = result.coefficients
    tap = np.datetime64("2022-07-18T04:56:07")
    stamps = coefs["timestamp"].dt.tz_localize(None).to_numpy()
    # Before the fix the tap moved them by 0.12, 0.29 and 1.87 of their half-widths (Kq of
    # PV2, hardly excited at dawn, the most); with it by 0.009, 0.018 and 0.28 (the last is
    # the dawn's own wander: 0.001 at the end of the window).
    for name, most in (("Kp[B09,B09]", 0.05), ("Kp[B11,B11]", 0.05), ("Kq[B09,B09]", 0.6)):
        rows = coefs[coefs["name"] == name]
        at = stamps[coefs["name"] == name]
        before, after = rows[at < tap].iloc[-1], rows[at > tap + np.timedelta64(60, "s")].iloc[0]
        assert abs(after["coef"] - before["coef"]) < most * before["half_width"], name
