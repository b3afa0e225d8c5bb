"""Shared fixtures: the default scenario and its built day (built once per session)."""

from __future__ import annotations

import pytest

from voltsense.scenario import DayInputs, Scenario, build_day, load_scenario


@pytest.fixture(scope="session")
def desl() -> Scenario:
    return load_scenario("desl-2022-07-18")


@pytest.fixture(scope="session")
def desl_day(desl: Scenario) -> DayInputs:
    return build_day(desl)


@pytest.fixture(scope="session")
def cigre_day() -> DayInputs:
    return build_day(load_scenario("cigre-lv-residential"))
