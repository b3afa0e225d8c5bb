"""``voltsense scenario list | show | keys``."""

from __future__ import annotations

import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

from voltsense.cli.main import SUBCOMMANDS, main
from voltsense.scenario import BUILTIN_SCENARIOS, load_scenario, parse_scenario


def test_registered() -> None:
    assert "scenario" in SUBCOMMANDS


def test_list(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["scenario", "list"]) == 0
    out = capsys.readouterr().out
    for name in BUILTIN_SCENARIOS:
        assert name in out
    assert "desl-2022-07-18 (default)" in out


def test_show_default_is_complete_and_valid(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["scenario", "show"]) == 0
    out = capsys.readouterr().out
    assert parse_scenario(tomllib.loads(out)) == load_scenario()
    assert "# [pu] lower voltage limit" in out  # units and meanings as comments


def test_show_with_set_and_file(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    args = [
        "scenario",
        "show",
        "cigre-lv-residential",
        "--set",
        "weather.sky=cloudy",
        "--set",
        "seed=3",
        "--no-comments",
    ]
    assert main(args) == 0
    out = capsys.readouterr().out
    assert "#" not in out
    s = parse_scenario(tomllib.loads(out))
    assert s.weather.sky == "cloudy" and s.seed == 3 and s.grid.network == "cigre-lv-residential"
    f = tmp_path / "mine.toml"
    f.write_text(out)
    assert main(["scenario", "show", str(f)]) == 0
    assert parse_scenario(tomllib.loads(capsys.readouterr().out)) == s


def test_show_lists_every_problem_and_fails(capsys: pytest.CaptureFixture[str]) -> None:
    code = main(
        [
            "scenario",
            "show",
            "--set",
            "weather.sky=rainy",
            "--set",
            "control.period_s=0",
            "--set",
            "nope=1",
        ]
    )
    assert code == 1
    err = capsys.readouterr().err
    assert "3 problems" in err
    assert "weather.sky: 'rainy' is not allowed; allowed: 'clear', 'cloudy'" in err
    assert "control.period_s: 0 is out of range; allowed: [1, 3600]" in err
    assert "unknown key 'nope'" in err
    assert main(["scenario", "show", "no-such-scenario"]) == 1
    assert "not a built-in" in capsys.readouterr().err


def test_keys(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["scenario", "keys"]) == 0
    out = capsys.readouterr().out
    assert "control.v_max_pu [pu]: float = (required)" in out
    assert "pv[].kwp [kW]" in out and "weather.sky: choice = (required)" in out


def test_help_has_examples() -> None:
    run = subprocess.run(
        [sys.executable, "-m", "voltsense", "scenario", "--help"],
        capture_output=True,
        text=True,
        check=False,
    )
    assert run.returncode == 0
    assert "examples:" in run.stdout and "--set weather.sky=cloudy" in run.stdout
    assert main(["scenario"]) == 2
