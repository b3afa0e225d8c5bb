"""``estimation.model_error`` reaches every RLS the product builds: ``simulate``'s seeded
estimator, the live ``run``'s empty one, and their saved states."""

from __future__ import annotations

import pytest

from voltsense.errors import ConfigError
from voltsense.estimation import FeatureLayout, RecursiveLeastSquares
from voltsense.live.setup import empty_estimator_state
from voltsense.scenario import load_scenario
from voltsense.simulation.engine import prepare


def test_the_scenario_key_is_checked_and_names_itself() -> None:
    with pytest.raises(ConfigError, match="model_error"):
        load_scenario(overrides=["estimation.model_error=1.5"])
    assert load_scenario(overrides=["estimation.model_error=0.04"]).estimation.model_error == 0.04


def test_simulate_seeds_its_estimator_with_the_scenario_model_error() -> None:
    prep = prepare("desl-2022-07-18", overrides=["estimation.model_error=0.04"])
    est = RecursiveLeastSquares.from_state(prep.seed_state)
    assert est.model_error == 0.04


def test_the_live_empty_estimator_takes_drift_and_model_error() -> None:
    settings = load_scenario(
        overrides=["estimation.model_error=0.03", "estimation.drift=0.2"]
    ).estimation
    layout = FeatureLayout(output_buses=("B1",), p_buses=("B1",), q_buses=("B1",))
    est = RecursiveLeastSquares.from_state(empty_estimator_state(layout, settings, window_s=60))
    assert est.model_error == 0.03
    assert est.drift == 0.2
