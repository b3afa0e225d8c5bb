"""The log reader on a recorded log, on a log being written (WAL) and on one cut by kill -9."""

from __future__ import annotations

import json
import os
import signal
import sqlite3
import time
from pathlib import Path
from typing import Any

import pytest

from voltsense.dashboard.app import dumps
from voltsense.dashboard.reader import STATE_SCHEMA, LogReader
from voltsense.errors import VoltsenseError
from voltsense.live.log import RunLog

from .conftest import (
    LIMITS,
    OUTPUTS,
    PMU_BUSES,
    T0_S,
    clock_at,
    vm_of,
    write_recorded_log,
)


def test_state_of_a_recorded_log(recorded: tuple[Path, dict[str, Any]]) -> None:
    path, facts = recorded
    now = facts["last_second"] + 2.0
    reader = LogReader(path, clock=clock_at(now), limits=LIMITS)
    s = reader.state()
    assert s["schema"] == STATE_SCHEMA
    assert s["scenario"] == "desl-2022-07-18" and s["controller"] == "robust"
    c = s["cycle"]
    assert c["cycle"] == facts["cycles"] == 10
    assert c["timestamp"] == "2022-07-18T12:05:00.000Z"
    assert c["status"] == "optimal" and c["fallback"] is False
    assert c["duration_ms"] == pytest.approx(13.0) and c["solve_ms"] == pytest.approx(11.5)
    # Voltages of the last second, exactly as written; B13 missing there (silent).
    last_k = facts["last_second"] - T0_S
    vm = s["voltages"]["vm_pu"]
    assert set(vm) == set(PMU_BUSES) - {"B13"}
    for i, b in enumerate(PMU_BUSES[:-1]):
        assert vm[b] == vm_of(last_k, i)
    # The setpoints of the last cycle, the uncapped one as null + capped false.
    sp = {x["plant"]: x for x in s["setpoints"]}
    assert sp["PV1"]["p_kw"] == facts["last_p_pv1"] and sp["PV1"]["capped"] is True
    assert sp["PV1"]["p_mpp_kw"] == 15.0 and sp["PV1"]["status"] == "acked"
    assert sp["PV2"]["p_kw"] is None and sp["PV2"]["capped"] is False
    assert sp["PV2"]["q_kvar"] == -0.5 and sp["PV2"]["status"] is None  # cycle 10: not acked
    # Coefficients of the last cycle with their half-widths.
    rows = {r["name"]: r for r in s["coefficients"]["rows"]}
    assert len(rows) == len(OUTPUTS) * (5 + 4)
    assert rows["Kp[B09,B03]"]["coef"] == pytest.approx(1e-4 * 4 + 10e-6)
    assert rows["Kq[B13,B14]"]["half_width"] == 2e-5
    assert s["margins_upper_pu"] == {b: 2e-4 for b in OUTPUTS}
    # Counters from the log: cycles, fallbacks by reason, setpoints and acknowledgements,
    # the frame counters of the session's end.
    k = s["counters"]
    assert k["source"] == "log"
    assert k["cycles"] == 10 and k["fallbacks"] == 1 and k["fallback_reasons"] == {"stale": 1}
    assert k["setpoints_sent"] == 20 and k["setpoints_acked"] == 10 + 5
    assert k["frames_received"] == 21000 and k["frames_rejected"] == 7
    assert [e["message"] for e in s["events"]] == ["cycle 8 fell back (stale)"]
    # Stopped run: a banner says so; the strict JSON encoder accepts the document.
    assert s["status"]["level"] == "stopped" and s["run"]["running"] is False
    json.loads(dumps(s))


def test_staleness_and_silent_pmu(tmp_path: Path) -> None:
    path = tmp_path / "live.sqlite"
    facts = write_recorded_log(path, stop=False)
    last = facts["last_second"]
    reader = LogReader(path, clock=clock_at(last + 2.0), limits=LIMITS, silent_after_s=5.0)
    s = reader.state()
    ages = {p["bus"]: p for p in s["pmus"]}
    assert ages["B01"]["age_s"] == pytest.approx(1.0) and not ages["B01"]["silent"]
    assert ages["B13"]["age_s"] == pytest.approx(21.0) and ages["B13"]["silent"]
    assert ages["B13"]["last"] == "2022-07-18T12:04:39.000Z"
    assert s["status"]["level"] == "pmu_silent"
    kinds = [b["kind"] for b in s["status"]["banners"]]
    assert kinds == ["pmu_silent"] and "B13 for 21 s" in s["status"]["banners"][0]["message"]
    # Later, every bus is silent.
    reader.clock = clock_at(last + 60.0)
    assert all(p["silent"] for p in reader.state()["pmus"])


def test_fallback_banner(tmp_path: Path) -> None:
    path = tmp_path / "fb.sqlite"
    facts = write_recorded_log(path, seconds=240, fallback_at=240, stop=False)
    s = LogReader(path, clock=clock_at(facts["last_second"] + 1.5)).state()
    assert s["cycle"]["fallback"] is True and s["cycle"]["reason"] == "stale"
    assert s["status"]["level"] == "fallback"
    banner = {b["kind"]: b["message"] for b in s["status"]["banners"]}["fallback"]
    assert "cycle 8" in banner and "stale" in banner


def test_history_window_and_increments(recorded: tuple[Path, dict[str, Any]]) -> None:
    path, facts = recorded
    reader = LogReader(path, clock=clock_at(facts["last_second"] + 2), window_s=120, limits=LIMITS)
    h = reader.history()
    t = h["voltages"]["t"]
    assert t[-1] == facts["last_second"] and t[0] == facts["last_second"] - 120
    assert t == sorted(t) and len(t) == 121
    b01 = h["voltages"]["vm_pu"]["B01"]
    assert b01[-1] == vm_of(facts["last_second"] - T0_S, 0)
    assert h["voltages"]["vm_pu"]["B13"][-1] is None  # silent: a gap, not a value
    cyc = h["cycles"]
    assert cyc["t"] == [T0_S + 180, T0_S + 210, T0_S + 240, T0_S + 270, T0_S + 300]
    assert cyc["v_max_effective_pu"] == [pytest.approx(1.04 - 2e-4)] * 5
    assert cyc["fallback"] == [False, False, True, False, False]
    assert cyc["plants"]["PV1"]["p_kw"] == [16.0, 17.0, 18.0, 19.0, 20.0]
    assert cyc["plants"]["PV2"]["p_kw"] == [None] * 5  # no cap
    since = reader.history(int((facts["last_second"] - 5) * 1e9))
    assert since["voltages"]["t"] == list(range(facts["last_second"] - 5, facts["last_second"] + 1))


def test_missing_log_waits_then_reads(tmp_path: Path) -> None:
    path = tmp_path / "later.sqlite"
    reader = LogReader(path)
    s = reader.state()
    assert s["status"]["level"] == "waiting" and s["cycle"] is None
    json.loads(dumps(s))
    write_recorded_log(path, seconds=60)
    assert reader.state()["cycle"]["cycle"] == 2


def test_not_a_run_log_is_refused(tmp_path: Path) -> None:
    other = tmp_path / "other.sqlite"
    con = sqlite3.connect(other)
    con.execute("CREATE TABLE t (x)")
    con.commit()
    con.close()
    with pytest.raises(VoltsenseError, match="not a voltsense run log"):
        LogReader(other).state()
    junk = tmp_path / "junk.sqlite"
    junk.write_bytes(b"not sqlite at all" * 100)
    with pytest.raises(VoltsenseError, match="not a SQLite database"):
        LogReader(junk).state()


def test_reads_a_log_while_it_is_written(tmp_path: Path) -> None:
    """WAL: the writer holds the file open and commits; the reader sees each commit, never
    blocks the writer, and leaves no lock behind."""
    path = tmp_path / "wal.sqlite"
    reader = LogReader(path)
    with RunLog(path) as lg:
        seen = []
        for k in range(40):
            lg.add_measurement_row(T0_S + k, {"vm_pu.B01": 1.0 + k * 1e-4})
            t0 = time.perf_counter()
            lg.commit()
            assert time.perf_counter() - t0 < 1.0  # the reader never holds the writer up
            s = reader.state()
            seen.append(s["voltages"]["vm_pu"]["B01"])
        assert seen == [1.0 + k * 1e-4 for k in range(40)]
        assert os.path.exists(str(path) + "-wal")
        assert len(reader.history()["voltages"]["t"]) == 40
    reader.close()


def _writer(path: Path, ready_w: int) -> None:  # pragma: no cover - runs in a child
    with RunLog(path) as lg:
        k = 0
        while True:
            lg.add_measurement_row(T0_S + k, {f"vm_pu.{b}": 1.0 + k * 1e-5 for b in PMU_BUSES})
            if (k + 1) % 30 == 0:
                lg.add_cycle(T0_S + k + 1, cycle=(k + 1) // 30, duration_ms=3.0, status="optimal")
            lg.commit()
            os.write(ready_w, b"%d\n" % k)
            k += 1


def test_reads_a_log_cut_by_kill_9(tmp_path: Path) -> None:
    path = tmp_path / "killed.sqlite"
    r, w = os.pipe()
    pid = os.fork()
    if pid == 0:  # pragma: no cover - child
        try:
            os.close(r)
            _writer(path, w)
        finally:
            os._exit(0)
    os.close(w)
    acked = -1
    buf = b""
    deadline = time.monotonic() + 30
    reader = LogReader(path)
    while acked < 150 and time.monotonic() < deadline:
        buf += os.read(r, 4096)
        *lines, buf = buf.split(b"\n")
        if lines:
            acked = int(lines[-1])
        reader.state()  # read while it writes
    os.kill(pid, signal.SIGKILL)
    os.waitpid(pid, 0)
    buf += os.read(r, 65536)
    lines = [x for x in buf.split(b"\n") if x]
    if lines:
        acked = int(lines[-1])
    os.close(r)
    assert acked >= 150
    # The WAL is left behind by the killed writer; a fresh reader sees every acknowledged
    # commit.
    fresh = LogReader(path, clock=clock_at(T0_S + acked + 2))
    s = fresh.state()
    last = s["voltages"]["timestamp"]
    t_last = T0_S + len(fresh.history()["voltages"]["t"]) - 1
    assert t_last >= T0_S + acked
    assert last is not None and s["cycle"]["cycle"] >= acked // 30
    # The running reader picks up the rest too.
    assert len(reader.history()["voltages"]["t"]) == len(fresh.history()["voltages"]["t"])
    json.loads(dumps(s))


def test_frame_counters_from_a_counters_checkpoint(tmp_path: Path) -> None:
    """A writer that keeps a ``counters`` checkpoint gives live frame counts standalone."""
    path = tmp_path / "cp.sqlite"
    write_recorded_log(path, seconds=60, stop=False)
    assert LogReader(path).state()["counters"]["frames_received"] is None
    with RunLog(path) as lg:
        lg.set_checkpoint(
            "counters", {"frames_received": 600, "frames_rejected": 2}, timestamp=T0_S + 61
        )
        lg.commit()
    k = LogReader(path).state()["counters"]
    assert (k["frames_received"], k["frames_rejected"]) == (600, 2)
    assert k["frames_as_of"] == "2022-07-18T12:01:01.000Z"
