"""Sweep specs: what they expand to, and every problem of a bad one reported at once."""

from __future__ import annotations

from pathlib import Path

import pytest

from voltsense.control import CONTROLLER_NAMES
from voltsense.errors import ConfigError
from voltsense.sweep import load_spec, parse_spec
from voltsense.sweep.spec import run_id


def _load(tmp_path: Path, text: str):
    path = tmp_path / "sweep.toml"
    path.write_text(text, encoding="utf-8")
    return load_spec(path)


def _problems(tmp_path: Path, text: str) -> tuple[str, list[str]]:
    with pytest.raises(ConfigError) as info:
        _load(tmp_path, text)
    return str(info.value), info.value.problems


def test_the_issue_example_expands_to_its_product(tmp_path):
    spec = _load(
        tmp_path,
        """
scenario = "desl-2022-07-18"
controllers = ["robust", "nonrobust", "oracle", "none"]
seeds = [1, 2, 3, 4]
[grid]
"weather.sky" = ["clear", "cloudy"]
"slack.vm_pu" = [1.02, 1.03]
[set]
"control.period_s" = 30
""",
    )
    assert len(spec) == 2 * 2 * 4 * 4 == len(spec.runs())
    groups = spec.groups()
    assert len(groups) == 2 * 2 * 4
    assert all(len(g.runs) == 4 for g in groups)
    first = groups[0]
    assert first.overrides == (
        "control.period_s=30",
        'weather.sky="clear"',
        "slack.vm_pu=1.02",
        "seed=1",
    )
    assert [r.controller for r in first.runs] == ["robust", "nonrobust", "oracle", "none"]
    ids = [r.run_id for r in spec.runs()]
    assert len(set(ids)) == len(ids)
    assert "64 runs" in repr(spec)


def test_seed_range_and_dotted_tables(tmp_path):
    spec = _load(
        tmp_path,
        """
controllers = ["nonrobust"]
seeds = {start = 5, count = 3}
[grid.weather]
sky = ["clear", "cloudy"]
[set]
control.period_s = 20
""",
    )
    assert spec.seeds == (5, 6, 7)
    assert spec.grid == (("weather.sky", ("clear", "cloudy")),)
    assert spec.fixed == (("control.period_s", 20),)
    assert spec.scenarios == ("desl-2022-07-18",)


def test_run_ids_are_stable_and_ignore_key_order(tmp_path):
    head = 'controllers = ["none"]\nseeds = [1]\n[set]\n'
    a = _load(tmp_path, head + '"slack.vm_pu" = 1.03\n"weather.sky" = "cloudy"\n')
    b = _load(tmp_path, head + '"weather.sky" = "cloudy"\n"slack.vm_pu" = 1.03\n')
    c = _load(tmp_path, 'controllers = ["none"]\nseeds = [1]\n[set]\n"slack.vm_pu" = 1.04\n')
    assert a.runs()[0].run_id == b.runs()[0].run_id != c.runs()[0].run_id
    # the hash is of the row, nothing else: the same row gives the same id anywhere
    row = a.runs()[0]
    assert row.run_id == run_id(row.scenario, row.controller, row.seed, row.overrides)
    assert len(row.run_id) == 16


def test_a_scenario_file_relative_to_the_spec(tmp_path):
    (tmp_path / "mine.toml").write_text('extends = "desl-2022-07-18"\n[slack]\nvm_pu = 1.01\n')
    spec = _load(tmp_path, 'scenario = ["mine.toml"]\ncontrollers = ["none"]\nseeds = [1]\n')
    assert spec.scenario_refs == (str((tmp_path / "mine.toml").resolve()),)


def test_every_problem_at_once_with_keys_and_allowed_values(tmp_path):
    message, problems = _problems(
        tmp_path,
        """
scenario = ["desl-2022-07-18", "no-such-scenario"]
controllers = ["robust", "fancy", "robust"]
seeds = {start = -1, count = 0}
colour = "red"
[grid]
"weather.sky" = ["clear", "foggy"]
"weather.skyy" = ["a"]
"slack.vm_pu" = []
[set]
"control.period_s" = "thirty"
""",
    )
    spec_path = str(tmp_path / "sweep.toml")
    assert message.startswith(f"{spec_path}: ")
    joined = "\n".join(problems)
    expected = [
        "colour: unknown key; allowed at the top level: scenario, controllers, seeds, grid, set",
        "controllers[1]: 'fancy' is not allowed; allowed: "
        + ", ".join(repr(c) for c in CONTROLLER_NAMES),
        'controllers: listed more than once: "robust"',
        "seeds.start: -1 is out of range; allowed: >= 0",
        "seeds.count: 0 is out of range; allowed: >= 1",
        'grid."slack.vm_pu": empty list',
        "scenario[1]: 'no-such-scenario' is neither a built-in scenario",
        "grid.\"weather.skyy\": unknown key 'weather.skyy'; allowed in [weather]: sky,",
        "set.\"control.period_s\": expected a whole number, got 'thirty'",
        "grid.\"weather.sky\": 'foggy' is not allowed; allowed: 'clear', 'cloudy'",
    ]
    for text in expected:
        assert text in joined, f"missing {text!r} in:\n{joined}"
    assert len(problems) == len(expected)


def test_missing_and_empty_keys(tmp_path):
    _, problems = _problems(tmp_path, "scenario = []\ngrid = 3\n[set]\nseed = 4\n")
    joined = "\n".join(problems)
    assert "controllers: missing; allowed: a list of " + ", ".join(CONTROLLER_NAMES) in joined
    assert "seeds: missing; allowed: a list of seeds >= 0 or {start = S, count = N}" in joined
    assert "scenario: empty; give at least one" in joined
    assert "grid: expected a table of KEY = [values]" in joined
    assert "seed: the seed is swept by the top-level key seeds" in joined


def test_a_seed_the_scenario_rejects_and_bad_seed_forms(tmp_path):
    _, problems = _problems(tmp_path, 'controllers = ["none"]\nseeds = [1, -3]\n')
    assert problems == ["seeds[1]: -3 is out of range; allowed: >= 0"]
    _, problems = _problems(tmp_path, 'controllers = ["none"]\nseeds = "all"\n')
    assert problems == ["seeds: expected a list of int, got 'all'"]
    _, problems = _problems(tmp_path, 'controllers = ["none"]\nseeds = {start = 1}\n')
    assert problems == ["seeds.count: missing required key (int)"]


def test_a_cross_key_problem_of_one_grid_row(tmp_path):
    _, problems = _problems(
        tmp_path,
        """
controllers = ["none"]
seeds = [1]
[grid]
"time.start_s" = [0, 80000]
"time.duration_s" = [600, 10000]
""",
    )
    assert problems == [
        'grid."time.duration_s": start_s + duration_s = 90000 exceeds the day (86400 s) '
        "(in 1 of 4 grid rows, such as time.start_s=80000, time.duration_s=10000)"
    ]


def test_not_toml_and_no_file(tmp_path):
    with pytest.raises(ConfigError, match="not valid TOML"):
        _load(tmp_path, "controllers = [\n")
    with pytest.raises(ConfigError, match="cannot read sweep spec"):
        load_spec(tmp_path / "absent.toml")


def test_parse_spec_from_python():
    spec = parse_spec(
        {"controllers": ["nonrobust", "none"], "seeds": [3], "grid": {"control.xi": [0.0, 2.0]}},
        source="<tuning>",
    )
    assert len(spec) == 4
    assert {r.overrides[-1] for r in spec.runs()} == {"seed=3"}
    with pytest.raises(ConfigError, match=r"^<tuning>: "):
        parse_spec({"controllers": ["x"], "seeds": [1]}, source="<tuning>")


def test_list_values_and_array_items_as_on_the_command_line():
    spec = parse_spec(
        {
            "controllers": ["none"],
            "seeds": [1],
            "grid": {"pv.PV1.kwp": [15, 20], "measurement.pmu_buses": [["B01", "B11"], []]},
        }
    )
    assert len(spec) == 4
    assert spec.groups()[0].overrides == (
        "pv.PV1.kwp=15",
        'measurement.pmu_buses=["B01", "B11"]',
        "seed=1",
    )
    with pytest.raises(ConfigError, match=r'grid\."pv\.PV9\.kwp": no item \'PV9\' in pv'):
        parse_spec({"controllers": ["none"], "seeds": [1], "grid": {"pv.PV9.kwp": [1.0]}})
