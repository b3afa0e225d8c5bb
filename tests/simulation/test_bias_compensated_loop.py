"""``estimation.method = "bc"``: the bias-compensated estimator in the closed loop, and the
reactive-power regressor of a P-only plant's bus that also carries a load."""

from __future__ import annotations

import numpy as np

from voltsense.estimation import BiasCompensatedLS, RecursiveLeastSquares
from voltsense.simulation.engine import build_loop, prepare, simulate

WINDOW = ["time.start_s=36000", "time.duration_s=5400"]


def test_bc_runs_the_closed_loop_on_raw_differences() -> None:
    prep = prepare("desl-2022-07-18", overrides=[*WINDOW, "estimation.method=bc"])
    loop = build_loop(prep, "robust")
    assert isinstance(loop.estimator, BiasCompensatedLS)
    # it estimates the noise from the raw rows: no deadband, no outer filter
    assert loop.settings.deadband_rel == 0.0 and loop.settings.deadband_kw == 0.0
    assert loop.prewhitener is None
    assert loop.estimator.n_updates > 1000  # seeded with the previous day's hour
    result = simulate(prep, "robust")
    assert result.metrics["timing"]["fallbacks"] == 0
    # the window opens in an overvoltage that the first cycles clear: as RLS-SF does
    rls = simulate(prepare("desl-2022-07-18", overrides=WINDOW), "robust")
    above = result.metrics["voltage"]["seconds_above_max"]
    assert above <= rls.metrics["voltage"]["seconds_above_max"] + 5
    coefs = result.coefficients
    # the plants' own coefficients (PV2 at B09, PV1 at B11) near the twin's over the window
    for bus in ("B09", "B11"):
        rows = coefs[(coefs["kind"] == "p") & (coefs["bus"] == bus) & (coefs["wrt_bus"] == bus)]
        rel = np.abs(rows["coef"] - rows["true"]) / np.abs(rows["true"])
        assert float(np.median(rel)) < 0.25, (bus, float(np.median(rel)))


def test_the_loop_state_of_bc_resumes_bit_for_bit() -> None:
    prep = prepare(
        "desl-2022-07-18",
        overrides=["time.start_s=43200", "time.duration_s=600", "estimation.method=bc"],
    )
    loop = build_loop(prep, "robust")
    state = loop.state()
    other = build_loop(prep, "robust")
    other.restore(state)
    assert isinstance(other.estimator, BiasCompensatedLS)
    np.testing.assert_array_equal(other.estimator.coef, loop.estimator.coef)
    # the default stays the paper's RLS-SF
    assert isinstance(build_loop(prepare("desl-2022-07-18", overrides=WINDOW), "robust")
                      .estimator, RecursiveLeastSquares)  # fmt: skip


def test_a_p_only_plant_beside_a_load_keeps_its_bus_q_regressor() -> None:
    prep = prepare("cigre-lv-residential", overrides=["time.start_s=43200", "time.duration_s=60"])
    # PV-R15 is P-only, but Load R15 moves the bus's Q with its power factor: leaving that Q
    # out put the plant's Kp off by twice its interval (PICP 0.07 on seed 1). The rule reads
    # the day's uncontrolled Q at the bus, so a pandapower net's own loads count too.
    assert "Bus R15" in prep.q_buses
    desl = prepare("desl-2022-07-18", overrides=["time.start_s=43200", "time.duration_s=60"])
    assert "B11" not in desl.q_buses  # PV1 alone at B11: P only, no Q regressor
