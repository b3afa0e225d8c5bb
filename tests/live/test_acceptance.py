"""Issue 10, acceptance: the model-less start-up end to end on loopback, three processes.

1. ``voltsense emulate`` runs the twin of the DESL day at noon at ``--speed 4`` (without
   transducer errors, so that the logged voltages are the twin's);
2. ``voltsense record --probe`` records the site's PMUs for 42 s (a shortened "hour": under
   3 minutes of the twin's day) with random curtailment steps every 2 s;
3. ``voltsense run --seed`` on that recording controls the twin for 25 s; every voltage it
   measures after its first setpoints took effect stays within the limits, where the
   uncontrolled twin reaches 1.05 pu at B11.

``run`` and ``record`` start with :mod:`voltsense.simulation`, :mod:`voltsense.grid` and
pandapower unimportable. ``run`` goes through the command's own code
(:func:`voltsense.cli.run.run`) with one addition: its PV model is shown the twin's sun
(the emulator's clock at ``--speed 4``, from its ready line), not the wall clock's
(docs/live.md, "Against the emulator"). Each step prints its counters.
"""

from __future__ import annotations

import datetime as dt
import json
import re
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from voltsense.live.log import RunLog

from .conftest import BLOCKER, Proc
from .test_live_inprocess import free_ports, site_text

pytestmark = [pytest.mark.live, pytest.mark.slow]

SPEED = 4.0
SETTINGS = {
    "time.start_s": 43200,
    "time.duration_s": 1800,
    "control.period_s": 5,
    "control.deadline_s": 4.0,
    "measurement.errors": False,
}
V_MAX = 1.04

#: ``run`` with the model blocked and the twin's sun: argv[1] is the twin clock as JSON,
#: the rest the command line (``run --site ...``).
_RUN = (
    BLOCKER
    + """
import json
from voltsense.cli.main import build_parser
from voltsense.cli.run import run
from voltsense.live.clock import TwinClock
twin = json.loads(sys.argv[1])
clock = TwinClock.starting_at(
    twin["start_s"], anchor_soc=twin["anchor"], window_start_s=twin["window_start_s"],
    n_steps=twin["n_steps"], speed=twin["speed"],
)
def sun(soc):
    return float(twin["midnight"] + clock.second_of_day(soc))
args = build_parser(only="run").parse_args(sys.argv[2:])
code = run(args, sun_clock=sun)
loaded = sorted(m for m in sys.modules if any(m == b or m.startswith(b + ".") for b in BLOCKED))
print(json.dumps({"code": code, "loaded": loaded}))
"""
)
_RECORD = (
    BLOCKER
    + """
import json
from voltsense.cli.main import main
code = main(sys.argv[1:])
loaded = sorted(m for m in sys.modules if any(m == b or m.startswith(b + ".") for b in BLOCKED))
print(json.dumps({"code": code, "loaded": loaded}))
"""
)


def _twin_clock(ready_line: str) -> dict[str, float]:
    m = re.search(r"twin at (\d\d):(\d\d):(\d\d) of (\S+), speed (\S+), anchor (\d+)", ready_line)
    assert m is not None, ready_line
    h, mi, s = (int(m.group(k)) for k in (1, 2, 3))
    date = dt.date.fromisoformat(m.group(4).rstrip(","))
    midnight = dt.datetime(date.year, date.month, date.day, tzinfo=dt.UTC).timestamp()
    return {
        "start_s": h * 3600 + mi * 60 + s,
        "anchor": int(m.group(6)),
        "window_start_s": SETTINGS["time.start_s"],
        "n_steps": SETTINGS["time.duration_s"],
        "speed": float(m.group(5).rstrip(",")),
        "midnight": int(midnight),
    }


@pytest.mark.timeout(150)
def test_emulate_record_with_probing_then_run_seeded_holds_the_limits(tmp_path: Path) -> None:
    ports = free_ports(9)
    site = tmp_path / "site.toml"
    site.write_text(site_text(ports, tmp_path / "run.sqlite", SETTINGS))
    emulator = Proc("emulate", "--site", str(site), "--start", "12:00:00", "--speed", str(SPEED))
    try:
        emulator.ready(90)
        twin = _twin_clock(next(line for line in emulator.err if ": ready" in line))

        recording = tmp_path / "recording.parquet"
        record = Proc(
            "record",
            "--site",
            str(site),
            "--duration",
            "42",
            "--out",
            str(recording),
            "--probe",
            "--probe-period",
            "2",
            "--probe-share",
            "0.3",
            code=_RECORD,
        )
        recorded = record.finish(90)
        print("record:", json.dumps(record.json_lines()[0]))
        assert recorded["code"] == 0 and recorded["loaded"] == []
        counters = record.json_lines()[0]
        assert counters["rows"] >= 35 and counters["probe_steps"] >= 10
        rec = pd.read_parquet(recording)
        vm_rec = rec[[c for c in rec.columns if c.startswith("vm_pu.")]].to_numpy(float)
        print(f"record: {len(rec)} rows, max |V| {np.nanmax(vm_rec):.4f} pu while probing")
        assert np.nanmax(vm_rec) > V_MAX  # without control the twin leaves its limits

        run = Proc(
            json.dumps(twin),
            "run",
            "--site",
            str(site),
            "--seed",
            str(recording),
            "--duration",
            "25",
            "--stale-after",
            "3",
            code=_RUN,
        )
        ran = run.finish(90)
        counters = run.json_lines()[0]
        print("run:", json.dumps(counters))
        assert ran["code"] == 0 and ran["loaded"] == []
        assert counters["safe_mode"] is False and counters["safe_cycles"] == 0
        assert counters["cycles"] >= 4 and counters["setpoints_acked"] >= 4
        assert counters["log_errors"] == counters["estimates_rejected"] == 0
    finally:
        if emulator.p.poll() is None:
            emulator.p.send_signal(2)
            print("emulate:", json.dumps(emulator.finish(30)))
        emulator.kill()

    with RunLog(tmp_path / "run.sqlite", readonly=True) as lg:
        meas = lg.measurements()
        setpoints = lg.setpoints()
        events = lg.events()
    assert any("estimator seeded from" in m or "seeded by LS on" in m for m in events["message"])
    acked = setpoints[setpoints["status"] == "acked"]
    first = acked["timestamp"].min()
    # the setpoints apply from the second after their arrival; one more for the row
    held = meas[meas.index >= first + np.timedelta64(2, "s")]
    vm = held[[c for c in held.columns if c.startswith("vm_pu.")]].to_numpy(float)
    print(
        f"run: {len(held)} rows after the first setpoints, max |V| {np.nanmax(vm):.4f} pu "
        f"(limit {V_MAX})"
    )
    assert len(held) >= 15
    assert np.nanmax(vm) <= V_MAX + 5e-4
