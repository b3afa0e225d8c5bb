"""A scenario's grid.network may name a pandapower JSON file instead of a built-in network."""

from __future__ import annotations

import numpy as np
import pandapower as pp
import pandapower.networks as pn
import pytest

from voltsense import ConfigError
from voltsense.networks import desl_pandapower
from voltsense.scenario import load_scenario
from voltsense.simulation.engine import prepare, simulate

WINDOW = ["time.start_s=41400", "time.duration_s=600"]


def _scenario_file(tmp_path, network: str) -> str:
    path = tmp_path / "mine.toml"
    path.write_text(
        f'extends = "desl-2022-07-18"\nname = "mine"\n\n[grid]\nnetwork = "{network}"\n'
    )
    return str(path)


def test_a_pandapower_file_gives_the_same_day_as_the_builtin(tmp_path):
    pp.to_json(desl_pandapower(), str(tmp_path / "desl.json"))
    from_file = simulate(prepare(_scenario_file(tmp_path, "desl.json"), overrides=WINDOW), "none")
    builtin = simulate(prepare("desl-2022-07-18", overrides=WINDOW), "none")
    assert from_file.bus_names == builtin.bus_names
    np.testing.assert_allclose(from_file.vm_pu, builtin.vm_pu, atol=1e-12)


def test_missing_file_lists_the_allowed_values(tmp_path):
    with pytest.raises(ConfigError) as info:
        load_scenario(_scenario_file(tmp_path, "nowhere.json"))
    message = str(info.value)
    assert "grid.network" in message and "does not exist" in message
    assert "'desl-microgrid'" in message


def test_unsupported_network_file_is_refused_with_its_elements(tmp_path):
    pp.to_json(pn.example_multivoltage(), str(tmp_path / "multi.json"))
    with pytest.raises(ConfigError) as info:
        load_scenario(_scenario_file(tmp_path, "multi.json"))
    assert "trafo3w" in str(info.value)
