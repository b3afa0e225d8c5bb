"""The run log: round trips, atomic batches, schema checks, one writer, and kill -9 safety."""

from __future__ import annotations

import io
import multiprocessing
import os
import signal
import sqlite3
import time
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import pandas as pd
import pytest

from voltsense.actuation import Setpoint
from voltsense.errors import ConfigError, InputDataError, VoltsenseError
from voltsense.live.log import SCHEMA_VERSION, LogBusyError, RunLog, decode_state, encode_state

T0 = pd.Timestamp("2022-07-18 10:00:00", tz="UTC")


def _frame(n: int = 5, start: pd.Timestamp = T0) -> pd.DataFrame:
    idx = pd.date_range(start, periods=n, freq="1s", tz="UTC")
    return pd.DataFrame(
        {
            "vm_pu.B03": 1.0 + np.arange(n) * 1e-4,
            "p_kw.B03": np.where(np.arange(n) == 2, np.nan, np.arange(n) * 0.5),
            "q_kvar.B03": -np.arange(n) / 3.0,
        },
        index=idx,
    )


def test_tables_round_trip(tmp_path: Path) -> None:
    with RunLog(tmp_path / "run.sqlite") as log:
        frame = _frame()
        assert log.add_measurements(frame) == 14  # one NaN not stored
        log.add_measurement_row(T0 + pd.Timedelta(seconds=5), {"vm_pu.B03": 1.5, "p_kw.B11": 2.0})
        log.add_estimates(
            T0,
            bus=["B09", "B09", "B11"],
            wrt_bus=["B03", "B09", "B01"],
            kind=["p", "q", "v0"],
            coef=[1e-4, 2e-4, 0.9],
            half_width=[1e-5, np.nan, 0.01],
        )
        vu = (T0 + pd.Timedelta(seconds=90)).timestamp()
        log.add_setpoints(
            T0, [Setpoint("PV1", 5.0, 0.0, valid_until=vu), Setpoint("PV2", np.inf, -1.5)]
        )
        log.set_setpoint_status(T0, "PV1", "acked")
        log.add_cycle(T0, cycle=3, duration_ms=2.5, status="ok", detail={"slack_pu": 0.0})
        log.add_event(T0, "warning", "PMU B05 silent", source="pdc", data={"idcode": 5})
        log.add_event(T0, "info", "cycle done")
        assert log.pending > 0
        assert log.measurements().empty  # nothing committed yet
        log.commit()
        assert log.pending == 0

        m = log.measurements()
        assert list(m.columns) == ["p_kw.B03", "p_kw.B11", "q_kvar.B03", "vm_pu.B03"]
        assert str(m.index.tz) == "UTC" and m.index.name == "timestamp"
        pd.testing.assert_series_equal(
            m["vm_pu.B03"].iloc[:5],
            frame["vm_pu.B03"],
            check_names=False,
            check_freq=False,
            check_index_type=False,
        )
        assert np.isnan(m["p_kw.B03"].iloc[2])
        assert m["q_kvar.B03"].iloc[1] == -1.0 / 3.0  # exact float round trip
        assert list(
            log.measurements(T0 + pd.Timedelta(seconds=4), channels=["vm_pu.B03"]).iloc[:, 0]
        ) == [1.0004, 1.5]

        e = log.estimates()
        assert list(e.columns) == ["timestamp", "bus", "wrt_bus", "kind", "coef", "half_width"]
        assert e.set_index("kind").loc["v0", "coef"] == 0.9 and np.isnan(
            e.set_index("kind").loc["q", "half_width"]
        )

        s = log.setpoints()
        assert list(s["plant"]) == ["PV1", "PV2"] and list(s["status"]) == ["acked", None]
        assert s["p_kw"].iloc[1] == np.inf
        assert s["valid_until"].iloc[0] == T0 + pd.Timedelta(seconds=90) and pd.isna(
            s["valid_until"].iloc[1]
        )

        c = log.cycles()
        assert c["detail"].iloc[0] == {"slack_pu": 0.0} and c["cycle"].iloc[0] == 3
        assert list(log.events(min_severity="warning")["message"]) == ["PMU B05 silent"]
        assert len(log.events()) == 2
        assert log.last_time() == T0 + pd.Timedelta(seconds=5)
        assert log.last_time("cycles") == T0
        assert log.integrity_check() == "ok"


def test_same_second_written_twice_is_replaced_not_duplicated(tmp_path: Path) -> None:
    with RunLog(tmp_path / "run.sqlite") as log:
        log.add_measurements(_frame())
        log.commit()
        again = _frame() * 2.0
        log.add_measurements(again)
        log.commit()
        m = log.measurements()
        assert len(m) == 5
        assert m["vm_pu.B03"].tolist() == again["vm_pu.B03"].tolist()


def test_commit_is_atomic(tmp_path: Path) -> None:
    with RunLog(tmp_path / "run.sqlite") as log:
        log.add_measurements(_frame())
        bad = SimpleNamespace(plant="PV1", p_kw=float("nan"), q_kvar=0.0, valid_until=None)
        log.add_setpoints(T0, [bad])  # NaN -> NULL violates NOT NULL at commit
        log.set_checkpoint("loop", {"i": 1}, timestamp=T0)
        with pytest.raises(sqlite3.IntegrityError):
            log.commit()
        assert log.measurements().empty  # nothing of the failed batch
        assert log.checkpoint("loop") is None
        log._ops = [op for op in log._ops if "setpoints" not in op[0]]  # drop the bad row
        log.commit()
        assert len(log.measurements()) == 5 and log.checkpoint("loop") is not None


def test_checkpoint_state_round_trips_exactly(tmp_path: Path) -> None:
    rng = np.random.default_rng(1)
    state = {
        "coef": rng.normal(size=(11, 6)),
        "cov": np.eye(11) * 1e-3,
        "mask": np.array([True, False]),
        "n": np.int64(42),
        "mu": 0.999,
        "last": T0,
        "nested": {"x": [1.0, float("inf"), float("nan")]},
    }
    with RunLog(tmp_path / "run.sqlite") as log:
        log.set_checkpoint("estimator", state, timestamp=T0)
        log.commit()
        log.set_checkpoint("estimator", {**state, "n": 43}, timestamp=T0 + pd.Timedelta(seconds=30))
        log.commit()
        cp = log.checkpoint("estimator")
    assert cp is not None and cp.timestamp == T0 + pd.Timedelta(seconds=30)
    np.testing.assert_array_equal(cp.state["coef"], state["coef"])  # bit for bit
    assert cp.state["coef"].dtype == np.float64 and cp.state["mask"].dtype == np.bool_
    assert cp.state["n"] == 43 and cp.state["last"] == T0
    assert np.isnan(cp.state["nested"]["x"][2])
    with pytest.raises(TypeError, match="cannot store"):
        encode_state({"f": object()})
    with pytest.raises(InputDataError):
        decode_state("[1, 2]")


def test_durability_settings(tmp_path: Path) -> None:
    path = tmp_path / "run.sqlite"
    with RunLog(path) as log:
        assert log._con.execute("PRAGMA synchronous").fetchone()[0] == 2  # FULL
        assert log.session_id == 1
    with RunLog(path, synchronous="normal") as log:
        assert log._con.execute("PRAGMA synchronous").fetchone()[0] == 1
    con = sqlite3.connect(path)
    assert con.execute("PRAGMA journal_mode").fetchone()[0] == "wal"  # persistent in the file
    assert con.execute("PRAGMA user_version").fetchone()[0] == SCHEMA_VERSION
    assert dict(con.execute("SELECT key, value FROM meta"))["schema_version"] == str(SCHEMA_VERSION)
    con.close()
    with pytest.raises(ConfigError, match="allowed"):
        RunLog(path, synchronous="off")  # type: ignore[arg-type]


def test_one_writer_many_readers(tmp_path: Path) -> None:
    path = tmp_path / "run.sqlite"
    with RunLog(path) as writer:
        with pytest.raises(LogBusyError, match="another process"):
            RunLog(path)
        writer.add_measurements(_frame())
        reader = RunLog(path, readonly=True)
        assert reader.measurements().empty  # buffered rows are not visible
        writer.commit()
        assert len(reader.measurements()) == 5
        with pytest.raises(VoltsenseError, match="read-only"):
            reader.add_measurements(_frame())
        reader.close()
    with RunLog(path) as again:  # the lock is released on close
        assert again.session_id == 2
        assert len(again.sessions()) == 2


def test_foreign_files_and_future_schemas_are_refused(tmp_path: Path) -> None:
    other = tmp_path / "other.sqlite"
    con = sqlite3.connect(other)
    con.execute("CREATE TABLE t (x)")
    con.commit()
    con.close()
    with pytest.raises(VoltsenseError, match="not a voltsense run log"):
        RunLog(other)
    newer = tmp_path / "newer.sqlite"
    RunLog(newer).close()
    con = sqlite3.connect(newer)
    con.execute(f"PRAGMA user_version={SCHEMA_VERSION + 1}")
    con.commit()
    con.close()
    with pytest.raises(VoltsenseError, match="schema version"):
        RunLog(newer, readonly=True)
    garbage = tmp_path / "garbage.sqlite"
    garbage.write_bytes(b"this is not a database" * 100)
    with pytest.raises(VoltsenseError, match="not a SQLite database"):
        RunLog(garbage)
    with pytest.raises(VoltsenseError, match="does not exist"):
        RunLog(tmp_path / "missing.sqlite", readonly=True)


def test_bad_inputs_are_named(tmp_path: Path) -> None:
    with RunLog(tmp_path / "run.sqlite") as log:
        with pytest.raises(InputDataError, match="tz-aware"):
            log.add_measurements(_frame().tz_localize(None))
        with pytest.raises(InputDataError, match="time zone"):
            log.add_event(pd.Timestamp("2022-07-18"), "info", "naive")
        with pytest.raises(InputDataError, match="equal lengths"):
            log.add_estimates(T0, bus=["B09"], wrt_bus=[], kind=["p"], coef=[1.0], half_width=[1.0])
        with pytest.raises(ConfigError, match="severity"):
            log.add_event(T0, "fatal", "x")  # type: ignore[arg-type]
        with pytest.raises(ConfigError, match="table"):
            log.last_time("sqlite_master")


# -- kill -9 --------------------------------------------------------------------------------
N_CHANNELS, ROWS = 42, 10  # each transaction writes about 450 rows
CHANNELS = [f"{q}.B{b:02d}" for q in ("vm_pu", "p_kw", "q_kvar") for b in range(1, 15)]
UNIX_T0 = T0.timestamp()


def _writer(path: str, stop: int, fd: int) -> None:
    """The child: write batches forever (or until ``stop``), acknowledging each commit."""
    log = RunLog(path)
    cp = log.checkpoint("writer")
    batch = 0 if cp is None else cp.state["batch"] + 1
    while stop < 0 or batch < stop:
        for r in range(ROWS):
            i = batch * ROWS + r
            log.add_measurement_row(UNIX_T0 + i, {c: i + k / 64 for k, c in enumerate(CHANNELS)})
        t = UNIX_T0 + batch * ROWS + ROWS - 1
        log.add_cycle(t, cycle=batch, duration_ms=1.0, status="ok")
        log.add_event(t, "info", f"batch {batch}")
        log.set_checkpoint("writer", {"batch": batch, "x": np.full(3, batch / 7)}, timestamp=t)
        log.commit()
        os.write(fd, f"{batch}\n".encode())  # acknowledged: committed
        batch += 1
    log.close()


def _spawn(path: Path, stop: int) -> tuple[multiprocessing.process.BaseProcess, io.TextIOWrapper]:
    """A separate process (forked, so it starts at once) writing to ``path``."""
    r, w = os.pipe()
    proc = multiprocessing.get_context("fork").Process(target=_writer, args=(str(path), stop, w))
    proc.start()
    os.close(w)
    return proc, os.fdopen(r, "r")


def _kill_after(path: Path, acks: int, delay_s: float = 0.0, limit_s: float = 20.0) -> list[int]:
    proc, pipe = _spawn(path, -1)
    got: list[int] = []
    deadline = time.monotonic() + limit_s
    while len(got) < acks and time.monotonic() < deadline:
        line = pipe.readline()
        if not line:
            break
        got.append(int(line))
    assert len(got) >= acks, f"writer acknowledged only {len(got)} batches"
    time.sleep(delay_s)
    os.kill(proc.pid, signal.SIGKILL)  # kill -9, in the middle of whatever it is doing
    proc.join(5)
    got += [int(x) for x in pipe.read().split()]  # acks already in the pipe
    pipe.close()
    assert proc.exitcode == -signal.SIGKILL
    return got


def _check(path: Path, acked: list[int]) -> int:
    """Every acknowledged batch is there, complete and exact; return the checkpointed batch."""
    with RunLog(path, readonly=True) as log:
        assert log.integrity_check() == "ok"
        m = log.measurements()
        cp = log.checkpoint("writer")
        assert cp is not None
        last = cp.state["batch"]
        assert last >= max(acked)  # at most one batch committed but not yet acknowledged
        assert last <= max(acked) + 1
        n_seconds = (last + 1) * ROWS
        assert m.shape == (n_seconds, N_CHANNELS)  # nothing missing, nothing extra
        i = np.arange(n_seconds)
        np.testing.assert_array_equal(m["vm_pu.B01"].to_numpy(), i)
        np.testing.assert_array_equal(m["q_kvar.B14"].to_numpy(), i + 41 / 64)
        assert log.cycles()["cycle"].tolist() == list(range(last + 1))
        np.testing.assert_array_equal(cp.state["x"], np.full(3, last / 7))
    return int(last)


@pytest.mark.live
@pytest.mark.timeout(60)
def test_kill_minus_nine_loses_nothing_committed_and_a_restart_appends(tmp_path: Path) -> None:
    path = tmp_path / "run.sqlite"
    rng = np.random.default_rng(20220718)
    last = -1
    rounds = 5
    for _ in range(rounds):  # kill, check, resume, kill again ... at random moments
        acked = _kill_after(
            path, acks=int(rng.integers(3, 12)), delay_s=float(rng.uniform(0, 0.02))
        )
        assert min(acked) == last + 1  # resumed right after the checkpoint, appending
        last = _check(path, acked)
    # a final writer runs to completion
    proc, pipe = _spawn(path, last + 6)
    proc.join(30)
    assert proc.exitcode == 0
    assert [int(x) for x in pipe.read().split()] == list(range(last + 1, last + 6))
    pipe.close()
    assert _check(path, [last + 5]) == last + 5
    with RunLog(path, readonly=True) as log:
        sessions = log.sessions()
        assert len(sessions) == rounds + 1
        assert sessions["resumed_from"].isna().tolist() == [True] + [False] * rounds


def test_a_log_path_that_cannot_be_a_log_is_one_clear_error(tmp_path: Path) -> None:
    """Issue 15: a directory or an unwritable place used to end in a raw traceback."""
    from voltsense.errors import VoltsenseError

    with pytest.raises(VoltsenseError, match=r"is a directory; set \[log\] path"):
        RunLog(tmp_path)
    blocker = tmp_path / "file"
    blocker.write_text("x")
    with pytest.raises(VoltsenseError, match=r"cannot open it for writing"):
        RunLog(blocker / "sub" / "run.sqlite")  # a parent that is a file


def test_json_columns_are_strict_json(tmp_path: Path) -> None:
    """Issue 15: NaN in cycles.detail and events.data broke SQLite's json_extract."""
    import sqlite3

    import numpy as np

    path = tmp_path / "run.sqlite"
    with RunLog(path) as lg:
        lg.add_cycle(
            1.0,
            cycle=1,
            duration_ms=1.0,
            status="ok",
            detail={"solve_ms": float("nan"), "p_kw": np.array([1.0, np.nan])},
        )
        lg.add_event(1.0, "info", "x", data={"v": float("inf")})
        lg.commit()
    con = sqlite3.connect(path)
    assert con.execute("select json_extract(detail, '$.solve_ms') from cycles").fetchone() == (
        None,
    )
    assert con.execute("select json_valid(data) from events").fetchone() == (1,)
    con.close()
    with RunLog(path, readonly=True) as lg:
        detail = lg.cycles()["detail"][0]
    assert detail["solve_ms"] is None
    assert np.isnan(detail["p_kw"][1]) and detail["p_kw"][0] == 1.0


def test_a_failed_commit_keeps_the_channel_map_and_is_retried(tmp_path: Path) -> None:
    """Issue 15, defect 4, in one process: the first commit (with new channels) fails;
    the next one succeeds and writes everything once."""
    import sqlite3

    lg = RunLog(tmp_path / "run.sqlite")
    lg.add_measurement_row(1.0, {"vm_pu.B03": 1.01})
    real = lg._con
    fail = {"n": 1}

    class Failing:
        def __getattr__(self, name: str) -> Any:
            return getattr(real, name)

        def executemany(self, sql: str, rows: Any) -> Any:
            if fail["n"]:
                fail["n"] -= 1
                raise sqlite3.OperationalError("database or disk is full")
            return real.executemany(sql, rows)

    lg._con = Failing()  # type: ignore[assignment]
    with pytest.raises(sqlite3.OperationalError):
        lg.commit()
    lg.add_measurement_row(2.0, {"vm_pu.B03": 1.02, "vm_pu.B05": 1.03})
    lg.commit()
    lg._con = real
    lg.close()
    with RunLog(tmp_path / "run.sqlite", readonly=True) as ro:
        meas = ro.measurements()
    assert meas["vm_pu.B03"].tolist() == [1.01, 1.02]
    assert meas["vm_pu.B05"].dropna().tolist() == [1.03]


def test_the_log_stamps_its_creation_and_sessions_with_its_clock(tmp_path: Path) -> None:
    """Issue 10: ``run`` and ``record`` pass their injected clock to the log."""
    t0 = 1_797_552_000 * 1_000_000_000
    with RunLog(tmp_path / "clocked.sqlite", clock=lambda: t0) as lg:
        lg.commit()
    with RunLog(tmp_path / "clocked.sqlite", readonly=True) as lg:
        sessions = lg.sessions()
    assert sessions["started"].iloc[0] == pd.Timestamp(t0, unit="ns", tz="UTC")
