"""``voltsense powerflow`` on a built-in network and on a pandapower JSON file."""

from __future__ import annotations

import pandapower as pp
import pytest

from voltsense import ConfigError
from voltsense.cli.main import main
from voltsense.cli.powerflow import parse_injections
from voltsense.networks import desl_microgrid, desl_pandapower


def test_builtin_and_file_give_the_same_table(tmp_path, capsys):
    assert main(["powerflow", "--p", "B11=20", "--vm-slack", "1.02"]) == 0
    builtin = capsys.readouterr().out
    path = tmp_path / "desl.json"
    pp.to_json(desl_pandapower(), str(path))
    assert main(["powerflow", "--network", str(path), "--p", "B11=20", "--vm-slack", "1.02"]) == 0
    from_file = capsys.readouterr().out
    assert "B11" in builtin
    # Same voltages and coefficients; only the network's name in the first line differs.
    assert builtin.splitlines()[1:] == from_file.splitlines()[1:]


def test_bad_injections_are_all_reported():
    with pytest.raises(ConfigError) as info:
        parse_injections(desl_microgrid(), ["B99=1", "B11", "B03=lots"], "p")
    assert len(info.value.problems) == 3


def test_unknown_network_is_a_clear_error(capsys):
    assert main(["powerflow", "--network", "nowhere"]) == 1
    assert "neither a built-in network nor a pandapower JSON file" in capsys.readouterr().err
