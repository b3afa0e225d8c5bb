"""Closed-loop simulation on a short midday window (and one full default day, marked slow)."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest

from voltsense import ConfigError
from voltsense.cli.main import main
from voltsense.simulation.engine import prepare, simulate
from voltsense.simulation.outputs import COMPARISON_COLUMNS, comparison_table, write_run

MIDDAY = ["time.start_s=41400", "time.duration_s=1800"]  # 11:30-12:00 UTC
METRIC_KEYS = {"controller", "voltage", "voltage_no_control", "curtailment", "estimation", "timing"}
VOLTAGE_KEYS = {"max_pu", "min_pu", "seconds_above_max", "seconds_below_min", "violation_pu_s"}


@pytest.fixture(scope="module")
def midday():
    return prepare("desl-2022-07-18", overrides=MIDDAY)


def test_metrics_have_the_design_keys(midday):
    result = simulate(midday, "robust")
    m = result.metrics
    assert set(m) == METRIC_KEYS
    assert set(m["voltage"]) == VOLTAGE_KEYS == set(m["voltage_no_control"])
    assert set(m["curtailment"]) == {
        "available_kwh",
        "delivered_kwh",
        "curtailed_kwh",
        "curtailed_share",
    }
    assert set(m["timing"]) == {
        "cycles",
        "cycle_ms_mean",
        "cycle_ms_p50",
        "cycle_ms_p99",
        "cycle_ms_max",
        "fallbacks",
        "triggered_cycles",
        "wall_s",
    }
    for name in ("Kp[B09,B03]", "Kp[B09,B09]", "Kp[B11,B03]", "Kp[B11,B11]"):
        assert set(m["estimation"][name]) == {"rmse", "picp", "pinaw", "cwc"}
    assert m["timing"]["cycles"] == 1800 // 30 - 1


def test_robust_control_fixes_the_midday_overvoltage(midday):
    none = simulate(midday, "none")
    robust = simulate(midday, "robust")
    assert none.metrics["voltage"]["max_pu"] > 1.04
    assert none.metrics["voltage"]["seconds_above_max"] > 600
    # The window starts uncontrolled (setpoints come at the first cycle, 30 s in) and the
    # disturbance margin has no history yet: judge the violation integral and the peak after
    # the first period.
    assert (
        robust.metrics["voltage"]["violation_pu_s"]
        < 0.05 * none.metrics["voltage"]["violation_pu_s"]
    )
    assert np.nanmax(robust.vm_pu[30:]) < 1.0415
    assert robust.metrics["voltage"]["min_pu"] > 0.96
    assert robust.metrics["curtailment"]["curtailed_kwh"] > 0
    # The twin obeys min(setpoint, available) and the converter's limits.
    assert np.all(robust.p_pv_kw <= robust.p_mpp_kw + 1e-9)
    assert np.all(robust.p_pv_kw <= robust.p_set_kw + 1e-9)
    # The no-control counterfactual is the same in both runs.
    np.testing.assert_array_equal(none.vm_no_control_pu, robust.vm_no_control_pu)
    np.testing.assert_allclose(none.vm_pu, none.vm_no_control_pu, atol=1e-12)


def test_same_seed_same_day_bit_for_bit():
    a = simulate(prepare("desl-2022-07-18", overrides=MIDDAY), "nonrobust")
    b = simulate(prepare("desl-2022-07-18", overrides=MIDDAY), "nonrobust")
    np.testing.assert_array_equal(a.vm_pu, b.vm_pu)
    np.testing.assert_array_equal(a.vm_meas_pu, b.vm_meas_pu)
    np.testing.assert_array_equal(a.p_pv_kw, b.p_pv_kw)


def test_an_unfixable_day_reports_the_violation_not_a_crash():
    prep = prepare("desl-2022-07-18", overrides=[*MIDDAY, "slack.vm_pu=1.05"])
    result = simulate(prep, "robust")
    assert result.metrics["voltage"]["seconds_above_max"] > 0.9 * 1800
    assert result.details["controller_slack_cycles"] > 0
    # Everything that helps is curtailed.
    assert result.metrics["curtailment"]["curtailed_share"] > 0.5


def test_outputs_and_report_are_written(midday, tmp_path):
    result = simulate(midday, "oracle")
    written = write_run(tmp_path, result)
    names = {p.name for p in written}
    assert {
        "metrics.json",
        "timeseries.parquet",
        "report.html",
        "coefficients.png",
        "voltages.png",
        "pv.png",
        "uncontrollable.png",
        "cycle_time.png",
    } <= names
    metrics = json.loads((tmp_path / "metrics.json").read_text())
    assert metrics["controller"] == "oracle"
    frame = pd.read_parquet(tmp_path / "timeseries.parquet")
    assert len(frame) == 1800
    for col in (
        "vm_pu.B11",
        "vm_no_control_pu.B11",
        "p_pv_kw.PV1",
        "p_mpp_kw.PV1",
        "p_set_kw.PV1",
        "coef.Kp[B11,B11]",
        "half_width.Kp[B11,B11]",
        "true.Kp[B11,B11]",
    ):
        assert col in frame.columns
    html = (tmp_path / "report.html").read_text()
    assert html.count("data:image/png;base64,") >= 5
    assert "Table II" in html
    assert f"Identification: {result.details['probes']} probes" in html  # the oracle: 0


def test_comparison_table_columns(midday):
    results = {name: simulate(midday, name) for name in ("none", "local")}
    table = comparison_table(results)
    assert list(table.columns) == COMPARISON_COLUMNS
    assert list(table["controller"]) == ["none", "local"]


def test_unknown_controller_and_bad_override_are_clear_errors(midday):
    with pytest.raises(ConfigError, match="allowed"):
        simulate(midday, "optimal")
    with pytest.raises(ConfigError, match=r"slack\.vm_pu"):
        prepare("desl-2022-07-18", overrides=["slack.vm_pu=high"])


def test_cli_simulate_short_window(tmp_path, capsys):
    code = main(
        [
            "simulate",
            "--quiet",
            "--controller",
            "nonrobust",
            "--out",
            str(tmp_path),
            *[arg for item in MIDDAY for arg in ("--set", item)],
        ]
    )
    assert code == 0
    assert (tmp_path / "report.html").exists()
    assert '"controller": "nonrobust"' in capsys.readouterr().out


@pytest.mark.slow
def test_default_day_acceptance():
    """docs/simulation.md on the default day: the uncontrolled day violates, robust does not."""
    prep = prepare("desl-2022-07-18")
    robust = simulate(prep, "robust")
    m = robust.metrics
    assert m["voltage_no_control"]["max_pu"] > 1.04
    assert m["voltage_no_control"]["seconds_above_max"] > 3 * 3600
    assert m["voltage_no_control"]["min_pu"] > 0.96
    # A few seconds above the limit at most (linearisation and sensor error allowed for).
    assert m["voltage"]["seconds_above_max"] <= 60
    assert m["voltage"]["min_pu"] > 0.96
    assert m["timing"]["fallbacks"] == 0
    est = m["estimation"]
    assert est["Kp[B11,B11]"]["picp"] > 0.9
    assert est["Kp[B11,B11]"]["rmse"] < 0.5


def test_local_control_acts_at_the_inverter_with_tight_curves():
    # The standard's default volt-watt starts at 1.06 pu, above this day's peak; a tighter
    # curve set in the scenario must curtail at the inverters and lower the peak.
    prep = prepare(
        "desl-2022-07-18",
        overrides=[*MIDDAY, "control.local.volt_watt_v_pu=[1.03, 1.05]"],
    )
    none = simulate(prep, "none")
    local = simulate(prep, "local")
    assert local.metrics["curtailment"]["curtailed_kwh"] > 0
    assert local.metrics["voltage"]["violation_pu_s"] < none.metrics["voltage"]["violation_pu_s"]
    # The four-quadrant plant absorbs reactive power (volt-var) at high voltage.
    pv2 = local.plant_names.index("PV2")
    assert np.min(local.q_pv_kvar[:, pv2]) < 0


def test_parallel_runs_equal_serial_runs(midday):
    from voltsense.simulation.engine import simulate_many

    serial = simulate_many(midday, ["none", "nonrobust"], workers=1)
    parallel = simulate_many(midday, ["none", "nonrobust"], workers=2)
    assert list(parallel) == ["none", "nonrobust"]
    for name in serial:
        np.testing.assert_array_equal(serial[name].vm_pu, parallel[name].vm_pu)
        np.testing.assert_array_equal(serial[name].p_pv_kw, parallel[name].p_pv_kw)


def test_measurements_round_trip_through_voltsense_estimate(tmp_path):
    """The twin's PMU data, written as measurements.parquet, is what `estimate` reads; its
    coefficients match the twin's model-based ones at the end of the window."""
    prep = prepare("desl-2022-07-18", overrides=["time.start_s=36000", "time.duration_s=7200"])
    result = simulate(prep, "robust")
    write_run(tmp_path / "sim", result)
    code = main(
        [
            "estimate",
            str(tmp_path / "sim" / "measurements.parquet"),
            "--out",
            str(tmp_path / "est"),
            "--slack",
            "B01",
            "--method",  # simulate's own estimator (estimate's default is bc, without deadband)
            "sf",
            "--deadband",
            "0.002",
            "0.002",
            "--no-plots",
            "--no-progress",
            "--seed-hours",
            "1",
        ]
    )
    assert code == 0
    est = pd.read_parquet(tmp_path / "est" / "coefficients.parquet")
    last = est[est["timestamp"] == est["timestamp"].max()].set_index(["bus", "wrt_bus", "kind"])
    truth = result.coefficients
    truth = truth[truth["timestamp"] == truth["timestamp"].max()]
    truth = truth[truth["kind"] == "p"].set_index(["bus", "wrt_bus"])["true"]
    estimated = last.xs("p", level="kind")
    joined = estimated.join(truth, how="inner")
    assert len(joined) == 6 * 5
    # Every Kp is inside its 99 % interval ...
    assert np.all(np.abs(joined["coef"] - joined["true"]) <= joined["half_width"])
    # ... and the well-excited ones are pinned down (the curtailed PV1) ...
    for bus, wrt in (("B11", "B11"), ("B13", "B11")):
        row = joined.loc[(bus, wrt)]
        assert row["half_width"] < 0.3 * abs(row["true"]), (bus, wrt)
    # ... as is the load L2's combination Kp + t·Kq; its separate Kp is only bounded, by the
    # combination and the signs: [0, c+] (docs/estimation.md)
    combos = pd.read_parquet(tmp_path / "est" / "combinations.parquet")
    combo = combos[(combos["timestamp"] == combos["timestamp"].max())]
    combo = combo.set_index(["bus", "wrt_bus"]).loc[("B07", "B14")]
    kq_true = result.coefficients
    kq_true = kq_true[
        (kq_true["timestamp"] == kq_true["timestamp"].max()) & (kq_true["kind"] == "q")
    ]
    kq_true = kq_true.set_index(["bus", "wrt_bus"])["true"].loc[("B07", "B14")]
    combo_true = truth.loc[("B07", "B14")] + combo["q_weight"] * kq_true
    assert abs(combo["coef"] - combo_true) <= combo["half_width"] < 0.3 * combo_true
    sep = joined.loc[("B07", "B14")]
    upper = combo["coef"] + combo["half_width"]
    assert sep["coef"] == pytest.approx(upper / 2) and sep["half_width"] == pytest.approx(upper / 2)


def test_a_plant_sharing_its_bus_is_marked_so() -> None:
    """The default scenario's plants are alone on their buses; CIGRE LV's sit beside the
    residential loads of R15 and R18, whose PMU measures the sum (PlantSpec.shared_bus)."""
    assert [(p.name, p.shared_bus) for p in prepare("desl-2022-07-18").plants] == [
        ("PV1", False),
        ("PV2", False),
    ]
    cigre = prepare("cigre-lv-residential")
    assert {p.bus: p.shared_bus for p in cigre.plants} == {"Bus R18": True, "Bus R15": True}
