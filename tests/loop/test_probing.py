"""Probing (``control.probe_share``): a plant's P setpoint lowered now and then, never raised."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from voltsense.errors import ConfigError
from voltsense.loop import LoopSettings
from voltsense.simulation.engine import prepare, simulate

WINDOW = ["time.start_s=43200", "time.duration_s=1800"]


@pytest.fixture(scope="module")
def runs():
    plain = simulate(
        prepare("desl-2022-07-18", overrides=[*WINDOW, "control.probe_share=0"]), "robust"
    )
    probed = simulate(
        prepare("desl-2022-07-18", overrides=[*WINDOW, "control.probe_share=0.2"]), "robust"
    )
    return plain, probed


def test_probes_only_lower_the_setpoints_and_are_counted(runs) -> None:
    plain, probed = runs
    assert plain.details["probes"] == 0
    n_cycles, n_plants = len(probed.cycles), len(probed.plant_names)
    # a share of 0.2 of (cycle, plant) pairs with sun, within its binomial spread
    assert 0.1 * n_cycles * n_plants < probed.details["probes"] < 0.3 * n_cycles * n_plants
    # the delivered power never exceeds what the plant could give; probing costs energy
    assert np.all(probed.p_pv_kw <= probed.p_mpp_kw + 1e-9)
    assert (
        probed.metrics["curtailment"]["curtailed_kwh"]
        > plain.metrics["curtailment"]["curtailed_kwh"]
    )
    # and does not raise the voltage
    assert probed.metrics["voltage"]["max_pu"] <= plain.metrics["voltage"]["max_pu"] + 1e-4


def test_the_same_seed_probes_the_same_cycles() -> None:
    overrides = ["time.start_s=43200", "time.duration_s=600", "control.probe_share=0.3"]
    a = simulate(prepare("desl-2022-07-18", overrides=overrides), "robust")
    b = simulate(prepare("desl-2022-07-18", overrides=overrides), "robust")
    np.testing.assert_array_equal(a.p_set_kw, b.p_set_kw)
    assert a.details["probes"] == b.details["probes"] > 0


def test_probing_is_on_by_default_everywhere_from_one_place() -> None:
    """simulate, the live run and the Python API read the same default (docs/control.md)."""
    from voltsense.estimation.defaults import DEFAULTS
    from voltsense.loop.setup import LoopSetup
    from voltsense.scenario.config import ControlSettings

    assert DEFAULTS.probe_share > 0
    expected = (DEFAULTS.probe_share, DEFAULTS.probe_depth)
    assert (LoopSettings().probe_share, LoopSettings().probe_depth) == expected
    for cls in (LoopSetup, ControlSettings):  # the live setup and the scenario's [control]
        fields = {f.name: f.default for f in dataclasses.fields(cls)}
        assert (fields["probe_share"], fields["probe_depth"]) == expected


def test_bad_probe_settings_are_named() -> None:
    with pytest.raises(ConfigError) as err:
        LoopSettings(probe_share=0.9, probe_depth=0.0)
    text = str(err.value)
    assert "probe_share=0.9" in text and "probe_depth=0.0" in text
