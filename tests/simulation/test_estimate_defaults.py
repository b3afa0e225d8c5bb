"""`simulate` marks the samples its controller decided on, and `voltsense estimate` (with its
defaults, the scenarios') bridges them (docs/estimation.md, "Closed-loop identification")."""

from __future__ import annotations

import json

import pandas as pd

from voltsense.cli.main import main
from voltsense.estimation.defaults import DEFAULTS
from voltsense.simulation.engine import prepare, simulate
from voltsense.simulation.outputs import write_run


def test_estimate_bridges_the_control_samples_simulate_marks(tmp_path):
    prep = prepare("desl-2022-07-18", overrides=["time.start_s=36000", "time.duration_s=7200"])
    result = simulate(prep, "nonrobust")
    write_run(tmp_path / "sim", result)
    meas = pd.read_parquet(tmp_path / "sim" / "measurements.parquet")
    flagged = pd.DatetimeIndex(meas.loc[meas["control_sample"], "timestamp"])
    cycles = pd.DatetimeIndex(result.cycles["timestamp"])
    # the flagged row is the second before each cycle
    assert list(flagged + pd.Timedelta(seconds=1)) == list(cycles)
    out = tmp_path / "est"
    # simulate's estimator (RLS-SF with the deadband); estimate's own default is bc
    code = main(["estimate", str(tmp_path / "sim" / "measurements.parquet"), "--out", str(out),
                 "--method", "sf", "--no-plots", "--no-progress"])  # fmt: skip
    assert code == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["options"]["control_samples_bridged"] == len(cycles)
    assert summary["options"]["deadband"] == [DEFAULTS.deadband_rel, DEFAULTS.deadband_kw]
    # differenced white noise: the residuals' lag-1 autocorrelation is near -0.5; by default
    # the rows are whitened with the MA(1) root of it
    assert DEFAULTS.prewhiten
    assert -0.6 < summary["options"]["residual_lag1_autocorrelation"] < -0.3
    assert summary["options"]["prewhiten_theta"] < -0.3
    # the constant-power-factor loads L1 (B03) and L2 (B14): Kp, Kq not separately identifiable
    flagged_buses = {c["wrt_bus"] for c in summary["not_identifiable_separately"]}
    assert flagged_buses == {"B03", "B14"}
    coefs = pd.read_parquet(out / "coefficients.parquet")
    blocked = coefs[~coefs["identifiable"]]
    assert set(blocked["wrt_bus"]) == {"B03", "B14"} and set(blocked["kind"]) == {"p", "q"}
    combos = pd.read_parquet(out / "combinations.parquet")
    assert set(combos["wrt_bus"]) == {"B03", "B14"}
    assert (combos["half_width"] > 0).all()
    # simulate reports the same combinations, scored against the twin
    assert {c["wrt_bus"] for c in result.details["not_identifiable_separately"]} == flagged_buses
    assert any(k.endswith(",B03]") for k in result.details["identifiable_combinations"])


def test_scenario_keys_reach_the_robust_controller():
    from voltsense.simulation.engine import build_loop

    prep = prepare(
        "desl-2022-07-18",
        overrides=[
            "time.start_s=36000",
            "time.duration_s=600",
            "control.sign_prior=false",
            "control.nominal_floor=false",
        ],
    )
    controller = build_loop(prep, "robust").controller
    assert controller.sign_prior is False and controller.nominal_floor is False
    default = build_loop(prepare("desl-2022-07-18", overrides=["time.duration_s=600"]), "robust")
    assert default.controller.sign_prior is True and default.controller.nominal_floor is True
