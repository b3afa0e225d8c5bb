"""Bad input gets a one-line error, not a traceback (issue 15, "Also")."""

from __future__ import annotations

import pandapower as pp
import pandapower.networks as pn
import pytest

from voltsense.cli.main import main


def test_a_zero_length_line_is_named(tmp_path, capsys):
    net = pn.create_kerber_landnetz_kabel_1()
    net.line.loc[net.line.index[3], "length_km"] = 0.0
    path = tmp_path / "zero.json"
    pp.to_json(net, str(path))
    assert main(["powerflow", "--network", str(path)]) == 1
    err = capsys.readouterr().err
    assert "line 3" in err and "zero series impedance" in err and "length_km=0.0" in err
    assert "Traceback" not in err


@pytest.mark.parametrize("kind", ["file", "unwritable"])
def test_estimate_out_that_cannot_be_written(tmp_path, capsys, kind):
    out = tmp_path / "taken"
    if kind == "file":
        out.write_text("not a directory")
    else:
        out = tmp_path / "taken" / "below"
        (tmp_path / "taken").write_text("a file, so nothing can be created below it")
    code = main(["estimate", str(tmp_path / "never-read.csv"), "--out", str(out)])
    assert code == 1
    err = capsys.readouterr().err
    assert f"--out {out}" in err and "Traceback" not in err


def test_a_deeply_nested_scenario_is_a_config_error(tmp_path, capsys):
    path = tmp_path / "deep.toml"
    path.write_text('extends = "desl-2022-07-18"\nx = ' + "[" * 5000 + "]" * 5000 + "\n")
    assert main(["scenario", "show", str(path)]) == 1
    assert "nested too deeply" in capsys.readouterr().err
