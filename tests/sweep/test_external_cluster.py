"""A sweep on a cluster started by hand: ``dask scheduler`` and two ``dask worker`` processes
on 127.0.0.1 (ports below 32768). Same results as the LocalCluster; a worker killed in the
middle loses no finished run and the sweep completes."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import pandas as pd
import pytest

from voltsense.sweep import load_spec, read_runs, run_sweep
from voltsense.sweep.store import read_record, run_dir

from .conftest import THREAD_ENV, external_cluster, write_spec

pytestmark = [pytest.mark.live, pytest.mark.timeout(300)]


def _values(frame: pd.DataFrame) -> pd.DataFrame:
    """runs.parquet without the wall-clock columns (cycle times, wall_s), in run-id order."""
    keep = ("timing.cycles", "timing.fallbacks")
    cols = [c for c in frame.columns if not c.startswith("timing.") or c in keep]
    return frame[cols].sort_values("run_id").reset_index(drop=True)


def test_an_external_cluster_gives_the_same_runs(local_sweep, tmp_path):
    out = tmp_path / "external"
    with external_cluster(tmp_path) as cluster:
        assert int(cluster.address.rsplit(":", 1)[1]) < 32768
        summary = run_sweep(
            load_spec(local_sweep.spec), out, scheduler=cluster.address, progress=False
        )
    assert (summary.done, summary.failed) == (4, 4)
    external = _values(read_runs(out))
    local = _values(read_runs(local_sweep.out))
    assert len(external.columns) > 100
    pd.testing.assert_frame_equal(external, local, check_exact=True)
    # the work was done by the external workers, not in this process
    pids = {read_record(out, r)["pid"] for r in external["run_id"]}
    assert os.getpid() not in pids


def test_killing_a_worker_mid_sweep_loses_no_finished_run(tmp_path):
    spec = write_spec(
        tmp_path / "sweep.toml", controllers=["nonrobust", "none"], seeds=[1, 2, 3, 4, 5, 6]
    )
    out = tmp_path / "out"
    groups = load_spec(spec).groups()
    with external_cluster(tmp_path) as cluster:
        victim, survivor = cluster.workers
        command = [sys.executable, "-m", "voltsense", "sweep", str(spec), "--out", str(out)]
        sweep = subprocess.Popen(
            [*command, "--scheduler", cluster.address, "--quiet"],
            env={**os.environ, **THREAD_ENV},
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
        )
        try:
            # Wait until the victim has finished the first controller of a group and is
            # running the second: that task is then in flight when the worker dies.
            deadline = time.monotonic() + 180
            in_flight = None
            while in_flight is None:
                assert time.monotonic() < deadline, "the victim finished no first run"
                assert sweep.poll() is None, sweep.communicate()
                for g in groups:
                    first = read_record(out, g.runs[0].run_id)
                    second = read_record(out, g.runs[1].run_id)
                    if first and first["pid"] == victim.pid and second is None:
                        in_flight = g
                        break
                time.sleep(0.01)
            os.killpg(victim.pid, signal.SIGKILL)
            finished_before = {
                r.run_id: (run_dir(out, r.run_id) / "run.json").read_bytes()
                for g in groups
                for r in g.runs
                if read_record(out, r.run_id) is not None
            }
            stdout, stderr = sweep.communicate(timeout=240)
        finally:
            if sweep.poll() is None:
                sweep.kill()
        assert sweep.returncode == 0, stderr.decode()
    assert "12 runs: " in stdout.decode()
    runs = read_runs(out)
    assert len(runs) == 12 and set(runs["status"]) == {"ok"}
    assert len(finished_before) < 12  # the kill was in the middle of the sweep
    for rid, text in finished_before.items():  # nothing finished was lost or rewritten
        assert (run_dir(out, rid) / "run.json").read_bytes() == text
    # the task in flight was retried on the survivor, which skipped its finished first run
    first, second = (read_record(out, r.run_id) for r in in_flight.runs)
    assert first["pid"] == victim.pid
    assert second["pid"] == survivor.pid
    assert json.loads(finished_before[in_flight.runs[0].run_id]) == first
