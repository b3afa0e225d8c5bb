"""``voltsense log export``: a run log as Parquet, read-only, while written or after kill -9."""

from __future__ import annotations

import json
import multiprocessing
import os
import signal
import sqlite3
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pyarrow.parquet as pq
import pytest

from tests.dashboard.conftest import INJECTIONS, N_SECONDS, OUTPUTS, PMU_BUSES, write_recorded_log
from voltsense.actuation.base import Setpoint
from voltsense.cli.main import main
from voltsense.errors import ConfigError, VoltsenseError
from voltsense.live.export import EXPORT_FILES, export_log
from voltsense.live.log import RunLog

T0_S = 1658145600


@pytest.fixture(scope="module")
def exported(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, dict[str, Any]]:
    """The dashboard tests' recorded log (300 s, 10 cycles, one ``stale`` fallback) and
    its export through the CLI."""
    base = tmp_path_factory.mktemp("export")
    log = base / "run.sqlite"
    facts = write_recorded_log(log)
    out = base / "exp"
    assert main(["log", "export", str(log), "--out", str(out)]) == 0
    return log, out, facts


def test_every_table_is_exported_with_its_rows(exported) -> None:
    _, out, facts = exported
    assert sorted(p.name for p in out.iterdir()) == sorted(EXPORT_FILES)  # no .tmp left
    meas = pd.read_parquet(out / "measurements.parquet")
    assert len(meas) == N_SECONDS
    assert list(meas.columns) == [
        "timestamp",
        *(f"vm_pu.{b}" for b in PMU_BUSES),  # the log's order: the slack B01 first
        *(f"p_kw.{b}" for b in INJECTIONS),
        *(f"q_kvar.{b}" for b in INJECTIONS),
        "control_sample",
    ]
    assert str(meas["timestamp"].dt.tz) == "UTC"
    assert meas["timestamp"].iloc[0] == pd.Timestamp(T0_S, unit="s", tz="UTC")
    assert meas["vm_pu.B13"].isna().sum() == 20  # B13 silent for the last 20 s
    # control_sample: the second before each cycle (cycles at :00 and :30).
    flagged = meas.loc[meas["control_sample"], "timestamp"]
    assert len(flagged) == facts["cycles"]
    assert all(t.second in (29, 59) for t in flagged)
    schema = pq.read_schema(out / "measurements.parquet")
    assert str(schema.field("vm_pu.B03").type) == "float"  # float32, as simulate's
    assert (
        pq.ParquetFile(out / "measurements.parquet").metadata.row_group(0).column(1).compression
        == "ZSTD"
    )

    coef = pd.read_parquet(out / "coefficients.parquet")
    assert list(coef.columns) == [
        "timestamp", "name", "kind", "bus", "wrt_bus", "coef", "half_width"
    ]  # fmt: skip
    per_cycle = len(OUTPUTS) * (len(INJECTIONS) + 4)
    assert len(coef) == facts["cycles"] * per_cycle
    first = coef[coef["timestamp"] == coef["timestamp"].min()]
    assert first["name"].iloc[0] == "Kp[B03,B03]" and first["kind"].iloc[-1] == "q"
    row = first.set_index("name").loc["Kp[B09,B03]"]
    assert row["coef"] == pytest.approx(1e-4 * 4 + 1e-6, rel=1e-6)  # B09 is output 4

    sp = pd.read_parquet(out / "setpoints.parquet")
    assert len(sp) == facts["setpoints"]
    assert list(sp.columns) == [
        "timestamp", "plant", "p_kw", "q_kvar", "valid_until", "source", "status"
    ]  # fmt: skip
    assert np.isinf(sp.loc[sp["plant"] == "PV2", "p_kw"]).all()  # uncapped
    assert (sp["source"] == "fallback").sum() == 2

    cyc = pd.read_parquet(out / "cycles.parquet")
    assert len(cyc) == facts["cycles"]
    for col in ("timestamp", "cycle", "duration_ms", "status", "fallback", "reason", "solve_ms"):
        assert col in cyc.columns, col
    assert cyc["fallback"].dtype == bool and int(cyc["fallback"].sum()) == facts["fallbacks"]
    assert cyc.loc[cyc["fallback"], "reason"].tolist() == ["stale"]
    assert cyc["p_kw.PV1"].tolist() == [10.0 + n for n in range(1, facts["cycles"] + 1)]
    assert cyc["p_mpp_kw.PV2"].tolist() == [19.0] * facts["cycles"]
    assert cyc["margin_upper_max_pu"].tolist() == pytest.approx([2e-4] * facts["cycles"])
    assert f"margin_upper_pu.{OUTPUTS[0]}" in cyc.columns

    ev = pd.read_parquet(out / "events.parquet")
    assert ev["message"].iloc[-1] == "run stopped"
    assert json.loads(ev["data"].iloc[-1])["frames_received"] == 21000


def test_the_cli_says_what_it_wrote(tmp_path, capsys) -> None:
    log = tmp_path / "run.sqlite"
    write_recorded_log(log, seconds=40, fallback_at=None, stop=False)
    capsys.readouterr()
    assert main(["log", "export", str(log), "--out", str(tmp_path / "exp")]) == 0
    err = capsys.readouterr().err.splitlines()
    assert err == [
        f"log export: {tmp_path / 'exp' / name} ({rows} rows)"
        for name, rows in zip(EXPORT_FILES, (40, 54, 2, 1, 1), strict=True)
    ]


def _excited_log(path: Path, *, rows: int = 1800, seed: int = 3) -> np.ndarray:
    """A log whose measurements follow a linear model with known Kp (pu/kW), as ``run``
    writes them (one row per second, a cycle every 30 s); returns Kp (out × inj)."""
    rng = np.random.default_rng(seed)
    buses = ("B03", "B05")
    kp = 1e-3 * (np.eye(2) * 2.0 + 0.5)
    p = np.cumsum(rng.normal(size=(rows, 2)), axis=0)
    q = np.cumsum(rng.normal(0, 0.5, size=(rows, 2)), axis=0)
    v0 = 1.02 + np.cumsum(rng.normal(0, 2e-5, rows))
    v = 1.0 + p @ kp.T + q @ (0.3 * kp).T + (v0 - 1.02)[:, None] + rng.normal(0, 3e-5, (rows, 2))
    with RunLog(path) as lg:
        for k in range(rows):
            values = {"vm_pu.B01": v0[k]}
            values.update({f"vm_pu.{b}": v[k, i] for i, b in enumerate(buses)})
            values.update({f"p_kw.{b}": p[k, i] for i, b in enumerate(buses)})
            values.update({f"q_kvar.{b}": q[k, i] for i, b in enumerate(buses)})
            lg.add_measurement_row(T0_S + k, values)
            if (k + 1) % 30 == 0:
                lg.add_cycle(T0_S + k + 1, cycle=(k + 1) // 30, duration_ms=2.0, status="optimal")
                lg.add_setpoints(T0_S + k + 1, [Setpoint("PV1", 20.0, 0.0)])
            if k % 300 == 299:
                lg.commit()
    return kp


def test_voltsense_estimate_reads_the_exported_measurements(tmp_path, capsys) -> None:
    kp = _excited_log(tmp_path / "run.sqlite")
    assert main(["log", "export", str(tmp_path / "run.sqlite"), "--out", str(tmp_path / "x")]) == 0
    code = main(
        [
            "estimate",
            str(tmp_path / "x" / "measurements.parquet"),
            "--out",
            str(tmp_path / "est"),
            "--no-plots",
            "--no-progress",
            "--seed-hours",
            "0.1",
        ]
    )
    assert code == 0, capsys.readouterr().err
    summary = json.loads((tmp_path / "est" / "summary.json").read_text())
    assert summary["input"]["rows_read"] == summary["input"]["rows_usable"] == 1800
    assert summary["input"]["ignored_columns"] == [] and summary["slack_bus"] == "B01"
    assert summary["options"]["control_samples_bridged"] > 0  # control_sample was read
    est = pd.read_parquet(tmp_path / "est" / "coefficients.parquet")
    last = est[(est["timestamp"] == est["timestamp"].max()) & (est["kind"] == "p")]
    got = last.set_index(["bus", "wrt_bus"])["coef"]
    for i, b in enumerate(("B03", "B05")):
        for j, w in enumerate(("B03", "B05")):
            assert got[(b, w)] == pytest.approx(kp[i, j], rel=0.1), (b, w)


def test_an_open_writer_is_read_as_committed(tmp_path) -> None:
    """Export while the writer is open with rows buffered: only what was committed."""
    path = tmp_path / "run.sqlite"
    with RunLog(path) as lg:
        for k in range(30):
            lg.add_measurement_row(T0_S + k, {"vm_pu.B01": 1.0, "p_kw.B03": float(k)})
        lg.add_cycle(T0_S + 30, cycle=1, duration_ms=1.0, status="optimal")
        lg.add_event(T0_S + 30, "info", "x", data={"v": np.array([1.5, np.nan]), "n": np.int64(2)})
        lg.commit()
        for k in range(30, 45):  # buffered, not committed
            lg.add_measurement_row(T0_S + k, {"vm_pu.B01": 1.0, "p_kw.B03": float(k)})
        rows = {e.path.name: e.rows for e in export_log(path, tmp_path / "x")}
        assert rows["measurements.parquet"] == 30 and rows["cycles.parquet"] == 1
        text = pd.read_parquet(tmp_path / "x" / "events.parquet")["data"].iloc[0]
        assert json.loads(text, parse_constant=_no_constant) == {"n": 2, "v": [1.5, None]}
        lg.commit()
        rows = {e.path.name: e.rows for e in export_log(path, tmp_path / "x")}
        assert rows["measurements.parquet"] == 45  # rewritten, not appended


def _no_constant(name: str) -> None:
    raise AssertionError(f"not strict JSON: {name}")


ROWS = 10  # measurement rows per committed batch, with one cycle


def _writer(path: str, fd: int) -> None:
    """The child: commit batches of ROWS seconds and one cycle forever, acknowledging each."""
    lg = RunLog(path)
    batch = 0
    while True:
        for r in range(ROWS):
            t = T0_S + batch * ROWS + r
            lg.add_measurement_row(t, {f"vm_pu.B{b:02d}": 1.0 + r / 100 for b in range(1, 15)})
        lg.add_cycle(T0_S + (batch + 1) * ROWS, cycle=batch, duration_ms=1.0, status="optimal")
        lg.commit()
        os.write(fd, b"1\n")
        batch += 1


@pytest.mark.timeout(60)
def test_export_during_a_run_and_after_kill_minus_nine(tmp_path) -> None:
    """A forked writer commits batches (10 s of measurements and their cycle each) as fast
    as it can; every export taken meanwhile is one consistent snapshot (10 rows per cycle,
    never a half batch); after kill -9 the export has every committed row."""
    path = tmp_path / "run.sqlite"
    r, w = os.pipe()
    proc = multiprocessing.get_context("fork").Process(target=_writer, args=(str(path), w))
    proc.start()
    os.close(w)
    pipe = os.fdopen(r, "r")
    try:
        assert pipe.readline()  # the log exists with one batch
        seen = []
        for k in range(5):
            rows = {e.path.name: e.rows for e in export_log(path, tmp_path / f"x{k}")}
            assert rows["measurements.parquet"] == ROWS * rows["cycles.parquet"], rows
            seen.append(rows["cycles.parquet"])
        assert seen[-1] > seen[0]  # the writer went on meanwhile
    finally:
        os.kill(proc.pid, signal.SIGKILL)
        proc.join(5)
        pipe.close()
    assert proc.exitcode == -signal.SIGKILL
    rows = {e.path.name: e.rows for e in export_log(path, tmp_path / "after")}
    with RunLog(path, readonly=True) as lg:
        assert lg.integrity_check() == "ok"
        assert rows["measurements.parquet"] == len(lg.measurements())
        assert rows["cycles.parquet"] == len(lg.cycles())
    assert rows["measurements.parquet"] == ROWS * rows["cycles.parquet"]
    meas = pd.read_parquet(tmp_path / "after" / "measurements.parquet")
    assert meas["timestamp"].is_monotonic_increasing and meas["timestamp"].is_unique


@pytest.mark.parametrize(
    "kind", ["missing", "not-sqlite", "other-sqlite", "out-is-file", "out-below-file"]
)
def test_bad_input_is_one_error_line(tmp_path, capsys, kind) -> None:
    log = tmp_path / "run.sqlite"
    out = tmp_path / "x"
    if kind == "missing":
        log = tmp_path / "nothing.sqlite"
        expected = "no such file"
    elif kind == "not-sqlite":
        log.write_text("a text file, not a database\n" * 100)
        expected = "not a SQLite database"
    elif kind == "other-sqlite":
        con = sqlite3.connect(log)
        con.execute("CREATE TABLE t (x)")
        con.commit()
        con.close()
        expected = "not a voltsense run log"
    else:
        write_recorded_log(log, seconds=40, fallback_at=None)
        (tmp_path / "taken").write_text("a file")
        out = tmp_path / "taken" if kind == "out-is-file" else tmp_path / "taken" / "below"
        expected = f"--out {out}"
    capsys.readouterr()
    assert main(["log", "export", str(log), "--out", str(out)]) == 1
    err = capsys.readouterr().err
    assert err.startswith("voltsense log: error: ") and expected in err, err
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err
    if kind not in ("out-is-file", "out-below-file"):
        assert not out.exists() or not any(out.iterdir())


def test_an_unwritable_out_directory(tmp_path) -> None:
    log = tmp_path / "run.sqlite"
    write_recorded_log(log, seconds=40, fallback_at=None)
    out = tmp_path / "ro"
    out.mkdir()
    out.chmod(0o500)
    try:
        if os.access(out, os.W_OK):  # root ignores the mode
            pytest.skip("running as root: a read-only directory is writable")
        with pytest.raises(ConfigError, match="not writable"):
            export_log(log, out)
    finally:
        out.chmod(0o700)


def test_the_library_raises_typed_errors(tmp_path) -> None:
    with pytest.raises(ConfigError, match="no such file"):
        export_log(tmp_path / "none.sqlite", tmp_path / "x")
    (tmp_path / "bad.sqlite").write_bytes(b"\0" * 4096)
    with pytest.raises(VoltsenseError):
        export_log(tmp_path / "bad.sqlite", tmp_path / "x")


def test_an_empty_log_exports_empty_files(tmp_path) -> None:
    RunLog(tmp_path / "run.sqlite").close()
    rows = {e.path.name: e.rows for e in export_log(tmp_path / "run.sqlite", tmp_path / "x")}
    assert rows == dict.fromkeys(EXPORT_FILES, 0)
    assert "timestamp" in pd.read_parquet(tmp_path / "x" / "measurements.parquet").columns


def test_export_never_imports_the_model(tmp_path) -> None:
    """Like ``run`` and ``record`` (test_import_boundary.py): no simulation, grid or
    pandapower in ``log export``, statically and in a child whose imports refuse them."""
    from .conftest import BLOCKED, BLOCKER
    from .test_import_boundary import SRC, _imports

    found = [n for n in _imports(SRC / "live" / "export.py") if n.startswith(BLOCKED)]
    assert found == []
    log = tmp_path / "run.sqlite"
    write_recorded_log(log, seconds=40, fallback_at=None)
    code = (
        BLOCKER
        + "from voltsense.cli.main import main\n"
        + "code = main(sys.argv[1:])\n"
        + "bad = [m for m in sys.modules if m.startswith(BLOCKED)]\n"
        + "assert code == 0 and bad == [], (code, bad)\n"
    )
    proc = subprocess.run(
        [sys.executable, "-c", code, "log", "export", str(log), "--out", str(tmp_path / "x")],
        capture_output=True,
        text=True,
        timeout=120,
        env={**os.environ, "OMP_NUM_THREADS": "1"},
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "measurements.parquet (40 rows)" in proc.stderr
