"""``--outputs full|light|metrics`` and the compact Parquet files (float32, zstd)."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pyarrow.parquet as pq
import pytest

from voltsense.cli.main import main
from voltsense.errors import ConfigError
from voltsense.simulation.engine import prepare, simulate
from voltsense.simulation.outputs import write_all, write_run

from .conftest import SHORT

WINDOW = [f"{k}={v}" for k, v in SHORT.items()]
ONE_SECOND = {"timeseries.parquet", "measurements.parquet"}
LIGHT = {
    "metrics.json",
    "details.json",
    "cycles.parquet",
    "coefficients.parquet",
    "report.html",
    "voltages.png",
    "coefficients.png",
}


@pytest.fixture(scope="module")
def results():
    prep = prepare("desl-2022-07-18", overrides=WINDOW)
    return {name: simulate(prep, name) for name in ("nonrobust", "none")}


def _names(folder):
    return {p.name for p in folder.iterdir() if p.is_file()}


def test_the_three_modes(results, tmp_path):
    result = results["nonrobust"]
    for mode in ("full", "light", "metrics"):
        written = write_run(tmp_path / mode, result, outputs=mode)
        assert {p.name for p in written} == _names(tmp_path / mode)
    assert _names(tmp_path / "full") >= LIGHT | ONE_SECOND
    assert _names(tmp_path / "light") >= LIGHT
    assert not ONE_SECOND & _names(tmp_path / "light")
    assert _names(tmp_path / "metrics") == {"metrics.json", "details.json"}
    with pytest.raises(ConfigError, match="outputs: 'everything' is not allowed; allowed: full"):
        write_run(tmp_path / "x", result, outputs="everything")


def test_float32_keeps_what_the_metrics_need(results, tmp_path):
    result = results["nonrobust"]
    write_run(tmp_path, result, outputs="full")
    schema = pq.read_schema(tmp_path / "timeseries.parquet")
    floats = {
        str(schema.field(n).type) for n in schema.names if "float" in str(schema.field(n).type)
    }
    assert floats == {"float"}  # float32
    frame = pd.read_parquet(tmp_path / "timeseries.parquet")
    ref = result.timeseries()
    # What the sensors reported is written once, to measurements.parquet.
    assert list(frame.columns) == list(result.timeseries(measured=False).columns)
    assert not any("_meas_" in c for c in frame.columns)
    assert frame.index.equals(ref.index)
    vm = frame[[c for c in frame.columns if c.startswith("vm_pu.")]].to_numpy(dtype=float)
    # float32: half an ulp at 1 pu is 6e-8 pu, far below the 1e-4 pu a violation is judged at
    assert np.nanmax(np.abs(vm - result.vm_pu)) <= 6e-8
    for col in ("p_pv_kw.PV1", "vm_no_control_pu.B11", "coef.Kp[B11,B11]"):
        np.testing.assert_allclose(frame[col], ref[col], rtol=6e-8, atol=1e-30)
    meas = pd.read_parquet(tmp_path / "measurements.parquet")
    assert list(meas.columns) == list(result.measurements().columns)
    np.testing.assert_allclose(meas["p_kw.B11"], ref["p_meas_kw.B11"], rtol=6e-8, atol=1e-30)
    coef = pd.read_parquet(tmp_path / "coefficients.parquet")
    np.testing.assert_allclose(coef["true"], result.coefficients["true"], rtol=6e-8)


def test_all_controllers_do_not_repeat_the_main_run_at_the_top(results, tmp_path):
    write_all(tmp_path, results, main="nonrobust")
    top = _names(tmp_path)
    assert {"report.html", "comparison.csv", "comparison.png", "metrics.json"} <= top
    assert not ONE_SECOND & top and "coefficients.parquet" not in top
    assert _names(tmp_path / "nonrobust") >= ONE_SECOND
    assert _names(tmp_path / "none") >= ONE_SECOND


def test_all_controllers_write_the_shared_day_once(results, tmp_path):
    write_all(tmp_path, results, main="nonrobust")
    day = pd.read_parquet(tmp_path / "day.parquet")
    ref = results["none"].day_series()
    assert list(day.columns) == list(ref.columns) and day.index.equals(ref.index)
    np.testing.assert_allclose(day.to_numpy(), ref.to_numpy(), rtol=6e-8, atol=1e-30)
    for name, result in results.items():
        frame = pd.read_parquet(tmp_path / name / "timeseries.parquet")
        assert not set(day.columns) & set(frame.columns)
        # Joined back, the two files hold every column of the run's own series.
        joined = frame.join(day)
        full = result.timeseries(measured=False)
        assert set(joined.columns) == set(full.columns)
        np.testing.assert_allclose(
            joined[full.columns].to_numpy(dtype=float),
            full.to_numpy(dtype=float),
            rtol=6e-8,
            atol=1e-30,
        )


def test_runs_that_do_not_share_a_day_keep_their_own_columns(results, tmp_path):
    other = prepare("desl-2022-07-18", overrides=[*WINDOW, "seed=7"])
    mixed = {"nonrobust": results["nonrobust"], "none": simulate(other, "none")}
    write_all(tmp_path, mixed, main="nonrobust")
    assert not (tmp_path / "day.parquet").exists()
    frame = pd.read_parquet(tmp_path / "none" / "timeseries.parquet")
    assert "vm_no_control_pu.B11" in frame.columns


def test_simulate_cli_outputs_metrics(tmp_path, capsys):
    out = tmp_path / "m"
    code = main(
        ["simulate", "--controller", "none", "--out", str(out), "--outputs", "metrics", "--quiet"]
        + [arg for item in WINDOW for arg in ("--set", item)]
    )
    assert code == 0
    assert _names(out) == {"metrics.json", "details.json"}
    assert "report:" not in capsys.readouterr().out
