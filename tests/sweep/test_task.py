"""One task of a sweep, in process: outputs written atomically, failures recorded, reruns skip."""

from __future__ import annotations

import json

import pandas as pd
import pytest

from voltsense.errors import SolverError
from voltsense.sweep import flatten_metrics, parse_spec
from voltsense.sweep.store import read_record, run_dir, write_run_dir
from voltsense.sweep.task import run_group

from .conftest import SHORT


def _spec(controllers, **grid):
    return parse_spec(
        {"controllers": controllers, "seeds": [7], "grid": grid, "set": dict(SHORT)},
        source="<test>",
    )


def test_a_group_prepares_once_writes_each_run_and_skips_them_afterwards(tmp_path, monkeypatch):
    import voltsense.simulation.engine as engine

    calls = []
    real_prepare = engine.prepare

    def counting_prepare(*args, **kwargs):
        calls.append(args)
        return real_prepare(*args, **kwargs)

    monkeypatch.setattr(engine, "prepare", counting_prepare)
    group = _spec(["nonrobust", "none"]).groups()[0]
    records = run_group(group, str(tmp_path), "light")
    assert len(calls) == 1
    assert [r["status"] for r in records] == ["ok", "ok"]
    assert [r["controller"] for r in records] == ["nonrobust", "none"]
    for row, rec in zip(group.runs, records, strict=True):
        folder = run_dir(tmp_path, row.run_id)
        names = {p.name for p in folder.iterdir()}
        assert {"run.json", "metrics.json", "details.json", "cycles.parquet"} <= names
        assert {"coefficients.parquet", "report.html", "voltages.png"} <= names
        assert "timeseries.parquet" not in names and "measurements.parquet" not in names
        metrics = json.loads((folder / "metrics.json").read_text())
        assert metrics["controller"] == row.controller
        assert rec == read_record(tmp_path, row.run_id)
        assert rec["overrides"][-1] == "seed=7"
        for key in ("prepare_cpu_s", "simulate_cpu_s", "write_cpu_s"):
            assert 0 < rec[key] < 120
    assert not [p for p in (tmp_path / "runs").iterdir() if p.name.startswith(".tmp")]
    # A rerun of the task prepares nothing and returns the same records.
    again = run_group(group, str(tmp_path), "light")
    assert len(calls) == 1
    assert again == records


def test_a_failing_controller_fails_its_run_only(tmp_path, monkeypatch):
    import voltsense.simulation.engine as engine

    real_simulate = engine.simulate

    def flaky(prep, name, **kwargs):
        if name == "none":
            raise SolverError("no solution within 3 iterations")
        return real_simulate(prep, name, **kwargs)

    monkeypatch.setattr(engine, "simulate", flaky)
    group = _spec(["none", "nonrobust"]).groups()[0]
    failed, ok = run_group(group, str(tmp_path), "metrics")
    assert (failed["status"], failed["error_type"], failed["stage"]) == (
        "failed",
        "SolverError",
        "simulate",
    )
    assert failed["error"] == "no solution within 3 iterations"
    assert "SolverError" in failed["traceback"]
    assert ok["status"] == "ok"
    assert sorted(p.name for p in run_dir(tmp_path, group.runs[1].run_id).iterdir()) == [
        "details.json",
        "metrics.json",
        "run.json",
    ]
    assert [p.name for p in run_dir(tmp_path, group.runs[0].run_id).iterdir()] == ["run.json"]


def test_a_failing_preparation_fails_every_run_of_the_group(tmp_path, bad_weather):
    group = _spec(["nonrobust", "none"], **{"inputs.weather": [str(bad_weather)]}).groups()[0]
    records = run_group(group, str(tmp_path), "light")
    assert {(r["status"], r["error_type"], r["stage"]) for r in records} == {
        ("failed", "InputDataError", "prepare")
    }
    assert all("temp_air" in r["error"] for r in records)


def test_a_run_folder_appears_whole_or_not_at_all(tmp_path):
    row = _spec(["none"]).runs()[0]

    def broken(folder):
        (folder / "metrics.json").write_text("{}")
        raise OSError("disk full")

    with pytest.raises(OSError, match="disk full"):
        write_run_dir(tmp_path, row, {"status": "ok"}, broken)
    assert list((tmp_path / "runs").iterdir()) == []
    assert read_record(tmp_path, row.run_id) is None
    first = write_run_dir(tmp_path, row, {"status": "ok", "n": 1})
    # the same run written again (a retried task racing a lost one): the first one stays
    second = write_run_dir(tmp_path, row, {"status": "ok", "n": 2})
    assert first == second
    assert read_record(tmp_path, row.run_id) == {"status": "ok", "n": 1}
    assert [p.name for p in (tmp_path / "runs").iterdir()] == [row.run_id]


def test_flatten_metrics():
    flat = flatten_metrics(
        {
            "controller": "robust",
            "voltage": {"max_pu": 1.04, "seconds_above_max": 3},
            "estimation": {"Kp[B09,B09]": {"picp": 0.99}},
        }
    )
    assert flat == {
        "voltage.max_pu": 1.04,
        "voltage.seconds_above_max": 3,
        "estimation.Kp[B09,B09].picp": 0.99,
    }
    assert pd.Series(flat).index.is_unique
