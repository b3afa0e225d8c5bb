"""Live on loopback: a voltage pushed above the trigger threshold runs an extra cycle.

The emulator's twin gets a 20-mV step of its slack voltage (a tap change) once the runner
has run its first regular cycle; the runner must run a triggered cycle at the next second,
logged as an event and in the cycle's detail, without moving its regular schedule.
"""

from __future__ import annotations

import asyncio
import json
from pathlib import Path
from typing import Any

import pytest

from voltsense.live.emulator import Emulator
from voltsense.live.log import RunLog
from voltsense.live.runner import Runner

from .conftest import setup_with_twin_seed
from .test_live_inprocess import WINDOW, make_site, prepared

PERIOD_S = 8


async def _run(prep: Any, site: Any, seconds: float) -> dict[str, Any]:
    emulator = Emulator(prep, site, start_s=43200 + 60)
    # the twin's sun, not the wall clock's (at night the PV model would forecast no power)
    runner = Runner(
        setup_with_twin_seed(prep, site), site, stale_after_s=3.0, sun_clock=emulator.sun_time
    )
    flow = prep.network.power_flow
    stepped: list[int] = []

    def tap_step(p: Any, q: Any, *, vm_slack_pu: Any, **kwargs: Any) -> Any:
        if runner.loop.counters.cycles >= 1:
            stepped.append(1)
            vm_slack_pu = vm_slack_pu + 0.02
        return flow(p, q, vm_slack_pu=vm_slack_pu, **kwargs)

    prep.network.power_flow = tap_step
    try:
        async with emulator:
            counters = await runner.run(duration_s=seconds)
            await asyncio.sleep(0.2)
    finally:
        del prep.network.power_flow
    assert stepped, "the step was never applied"
    return counters


@pytest.mark.live
@pytest.mark.timeout(120)
def test_a_voltage_pushed_above_the_threshold_triggers_a_logged_cycle(tmp_path: Path) -> None:
    site = make_site(
        tmp_path,
        {
            **WINDOW,
            "control.period_s": PERIOD_S,
            "control.deadline_s": 1.0,
            "measurement.errors": False,
            "control.trigger.min_interval_s": 1,
        },
    )
    prep = prepared(site)
    asyncio.run(_run(prep, site, 2.5 * PERIOD_S))

    with RunLog(site.log_path, readonly=True) as lg:
        cycles = lg.cycles()
        events = lg.events()
        counters = lg.checkpoint("counters")
    details = [json.loads(d) if isinstance(d, str) else d for d in cycles["detail"]]
    triggered = [
        (ts, d["triggered"])
        for ts, d in zip(cycles["timestamp"], details, strict=True)
        if d.get("triggered")
    ]
    assert triggered, f"no triggered cycle in {details}"
    assert triggered[0][1] == "overvoltage"
    assert int(triggered[0][0].timestamp()) % PERIOD_S != 0  # between the regular cycles
    regular = [
        ts for ts, d in zip(cycles["timestamp"], details, strict=True) if not d.get("triggered")
    ]
    assert all(int(ts.timestamp()) % PERIOD_S == 0 for ts in regular)
    # The session's counters are in the log for a dashboard started on the log alone.
    assert counters is not None and counters.state["triggered_cycles"] >= 1
    assert counters.state["cycles"] == len(cycles)
    messages = " ".join(str(m) for m in events["message"])
    assert "triggered between the regular cycles (overvoltage)" in messages
