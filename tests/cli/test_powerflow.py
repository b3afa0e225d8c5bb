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


def test_base_network_adds_and_none_replaces(tmp_path, capsys):
    """--p adds to the net's own loads by default; --base none solves --p alone."""
    import pandapower.networks as pn

    net = pn.panda_four_load_branch()
    path = tmp_path / "four.json"
    pp.to_json(net, str(path))
    name = str(net.bus.name.iloc[-1])
    args = ["powerflow", "--network", str(path), "--p", f"{name}=5"]
    assert main(args) == 0
    added = capsys.readouterr().out
    assert main([*args, "--base", "none"]) == 0
    alone = capsys.readouterr().out
    assert "own loads and generators included" in added
    assert "left out (--base none)" in alone
    row_added = next(line for line in added.splitlines() if line.startswith(name))
    row_alone = next(line for line in alone.splitlines() if line.startswith(name))
    load_kw = -1000.0 * float(net.load.p_mw[net.load.bus == net.bus.index[-1]].sum())
    assert float(row_alone.split()[1]) == pytest.approx(5.0)
    assert float(row_added.split()[1]) == pytest.approx(5.0 + load_kw)
    assert "[pu/kW]" in added and "[pu/MW]" not in added
