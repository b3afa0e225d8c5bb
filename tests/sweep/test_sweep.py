"""A sweep on the default LocalCluster: runs.parquet, failures recorded, resumable, report."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from voltsense.cli.main import main
from voltsense.simulation.engine import prepare, simulate
from voltsense.sweep import load_spec, read_runs, run_sweep
from voltsense.sweep.store import read_record, run_dir

pytestmark = pytest.mark.live  # a LocalCluster listens on loopback sockets


def test_a_sweep_writes_one_row_per_run_and_records_failures(local_sweep):
    s = local_sweep.summary
    assert (s.total, s.done, s.failed, s.skipped) == (8, 4, 4, 0)
    assert s.runs_path == local_sweep.out.resolve() / "runs.parquet"
    runs = read_runs(local_sweep.out)
    assert len(runs) == 8
    assert list(runs.columns[:8]) == [
        "run_id",
        "scenario",
        "controller",
        "seed",
        "inputs.weather",
        "status",
        "error_type",
        "error",
    ]
    for col in (
        "voltage.seconds_above_max",
        "voltage.max_pu",
        "voltage_no_control.seconds_above_max",
        "curtailment.curtailed_share",
        "estimation.Kp[B09,B09].picp",
        "estimation.Kp[B11,B11].pinaw",
        "timing.cycle_ms_p99",
    ):
        assert col in runs.columns
    assert runs["run_id"].is_unique
    ok = runs[runs["status"] == "ok"]
    failed = runs[runs["status"] == "failed"]
    assert set(ok["inputs.weather"]) == {""}
    assert set(failed["inputs.weather"]) == {str(local_sweep.bad_weather)}
    assert set(failed["error_type"]) == {"InputDataError"}
    assert all("missing column(s) temp_air" in e for e in failed["error"])
    assert failed["voltage.max_pu"].isna().all()
    assert ok["error"].isna().all()
    # the row's metrics are its metrics.json, and the run is the pure function of its row
    row = ok[(ok["controller"] == "nonrobust") & (ok["seed"] == 2)].iloc[0]
    metrics = json.loads((run_dir(local_sweep.out, row["run_id"]) / "metrics.json").read_text())
    assert row["voltage.max_pu"] == metrics["voltage"]["max_pu"]
    assert row["curtailment.curtailed_share"] == metrics["curtailment"]["curtailed_share"]
    record = read_record(local_sweep.out, row["run_id"])
    direct = simulate(prepare("desl-2022-07-18", overrides=record["overrides"]), "nonrobust")
    assert direct.metrics["voltage"] == metrics["voltage"]
    assert direct.metrics["curtailment"] == metrics["curtailment"]
    # different seeds are different days
    by_seed = ok[ok["controller"] == "none"].set_index("seed")["voltage_no_control.max_pu"]
    assert by_seed[1] != by_seed[2]
    # a light run folder: no 1-s series
    names = {p.name for p in run_dir(local_sweep.out, row["run_id"]).iterdir()}
    assert "cycles.parquet" in names and "timeseries.parquet" not in names


def test_a_rerun_does_nothing_and_says_so(local_sweep, capsys):
    runs_file = local_sweep.out / "runs.parquet"
    before = runs_file.stat().st_mtime_ns
    folders = {p.name: p.stat().st_mtime_ns for p in (local_sweep.out / "runs").iterdir()}
    code = main(["sweep", str(local_sweep.spec), "--out", str(local_sweep.out), "--quiet"])
    assert code == 0
    out = capsys.readouterr().out
    assert "nothing to do: all 8 runs are finished" in out
    assert runs_file.stat().st_mtime_ns == before
    assert {p.name: p.stat().st_mtime_ns for p in (local_sweep.out / "runs").iterdir()} == folders


def test_an_interrupted_sweep_resumes_where_it_stopped(local_sweep, tmp_path):
    out = tmp_path / "copy"
    shutil.copytree(local_sweep.out, out)
    runs = read_runs(out)
    gone = runs[(runs["status"] == "ok") & (runs["controller"] == "none")]["run_id"].iloc[0]
    kept = runs[runs["run_id"] != gone]["run_id"]
    before = {r: read_record(out, r) for r in kept}
    shutil.rmtree(run_dir(out, gone))
    (out / "runs.parquet").unlink()
    (out / "runs" / ".tmp-left-by-a-dead-worker").mkdir()
    summary = run_sweep(load_spec(local_sweep.spec), out, workers=1, progress=False)
    assert (summary.done, summary.failed, summary.skipped) == (1, 0, 7)
    assert {r: read_record(out, r) for r in kept} == before
    assert read_record(out, gone)["status"] == "ok"
    again = read_runs(out)
    ref = read_runs(local_sweep.out)
    cols = [c for c in ref.columns if not c.startswith("timing.")]
    assert again[cols].equals(ref[cols])
    assert not [p for p in (out / "runs").iterdir() if p.name.startswith(".tmp")]


def test_retry_failed_runs_the_failed_again(local_sweep, tmp_path):
    out = tmp_path / "retry"
    shutil.copytree(local_sweep.out, out)
    # the weather file is still bad: the retried runs fail again, with the same error
    summary = run_sweep(
        load_spec(local_sweep.spec), out, workers=1, progress=False, retry_failed=True
    )
    assert (summary.done, summary.failed, summary.skipped) == (0, 4, 4)
    runs = read_runs(out)
    assert (runs["status"] == "failed").sum() == 4
    assert set(runs.loc[runs["status"] == "failed", "error_type"]) == {"InputDataError"}


def test_the_report(local_sweep, capsys):
    assert main(["sweep", "report", str(local_sweep.out)]) == 0
    assert "report.html" in capsys.readouterr().out
    page = (local_sweep.out / "report.html").read_text()
    assert page.count("data:image/png;base64,") >= 2
    for header in ("time above v_max [s]", "max voltage [pu]", "curtailed share [%]"):
        assert f"<th>{header}</th>" in page
    assert "PICP" in page and "Failed runs (4)" in page
    runs = read_runs(local_sweep.out)
    worst = runs[(runs["status"] == "ok") & (runs["controller"] == "nonrobust")]
    worst = worst.sort_values("voltage.violation_pu_s", ascending=False)["run_id"].iloc[0]
    assert f'href="runs/{worst}/report.html"' in page
    assert np.isfinite(runs["voltage.violation_pu_s"].dropna()).all()


def test_cli_errors(tmp_path, capsys):
    assert main(["sweep", str(tmp_path / "absent.toml"), "--out", str(tmp_path)]) == 1
    assert "cannot read sweep spec" in capsys.readouterr().err
    spec = tmp_path / "s.toml"
    spec.write_text('controllers = ["none"]\nseeds = [1]\n')
    assert main(["sweep", str(spec)]) == 1
    assert "--out DIR is required" in capsys.readouterr().err
    assert main(["sweep", "report"]) == 1
    assert "voltsense sweep report DIR" in capsys.readouterr().err
    assert main(["sweep", "report", str(tmp_path)]) == 1
    assert "no such file" in capsys.readouterr().err


def test_cluster_options_are_checked(local_sweep, tmp_path):
    from voltsense.errors import ConfigError
    from voltsense.sweep.cluster import open_client

    from .conftest import free_port

    spec = load_spec(local_sweep.spec)
    with pytest.raises(ConfigError, match="give --scheduler or --workers, not both"):
        run_sweep(spec, tmp_path / "a", scheduler="tcp://127.0.0.1:1", workers=2)
    with pytest.raises(ConfigError, match="workers: 0 is out of range; allowed: >= 1"):
        run_sweep(spec, tmp_path / "b", workers=0)
    with pytest.raises(ConfigError, match="outputs: 'all' is not allowed; allowed: full, light"):
        run_sweep(spec, tmp_path / "c", outputs="all")
    address = f"tcp://127.0.0.1:{free_port()}"  # nothing listens there
    with (
        pytest.raises(ConfigError, match="scheduler: cannot reach"),
        open_client(scheduler=address, timeout_s=1.0),
    ):
        pass


def test_a_subset_of_a_finished_sweep_runs_nothing_and_lists_its_own_runs(local_sweep, tmp_path):
    out = tmp_path / "subset"
    shutil.copytree(local_sweep.out, out)
    text = local_sweep.spec.read_text().replace('"nonrobust",', "")
    assert text != local_sweep.spec.read_text()
    subset = tmp_path / "subset.toml"
    subset.write_text(text)
    summary = run_sweep(load_spec(subset), out, progress=False)
    assert summary.nothing_to_do and summary.skipped == 4
    runs = read_runs(out)
    assert len(runs) == 4 and set(runs["controller"]) == {"none"}
    assert (out / "spec.toml").read_text() == text
