"""Scenario files: loading, validation that lists every problem, --set overrides, writing."""

from __future__ import annotations

import dataclasses
import datetime as dt
import math
import tomllib
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from voltsense.errors import ConfigError
from voltsense.scenario import (
    BUILTIN_SCENARIOS,
    NETWORK_BUSES,
    KeyInfo,
    Scenario,
    builtin_text,
    describe_keys,
    load_scenario,
    parse_scenario,
)

REQUIRED = {
    "seed",
    "grid.network",
    "time.date",
    "weather.sky",
    "slack.vm_pu",
    "control.v_min_pu",
    "control.v_max_pu",
    "control.period_s",
    "control.window_s",
    "estimation.method",
}


def _problems(exc: pytest.ExceptionInfo[ConfigError]) -> list[str]:
    return exc.value.problems


@pytest.mark.parametrize("name", BUILTIN_SCENARIOS)
def test_builtins_load_and_round_trip(name: str) -> None:
    s = load_scenario(name)
    assert s.name == name
    text = s.to_toml()
    again = parse_scenario(tomllib.loads(text))
    assert again == s
    # the writer without comments is valid TOML with the same content
    assert tomllib.loads(s.to_toml(comments=False)) == tomllib.loads(text)


def test_follow_tuned_comments_out_only_the_tuned_defaults() -> None:
    from voltsense.estimation.defaults import DEFAULTS

    s = load_scenario("desl-2022-07-18", overrides=["estimation.drift=0.3"])
    text = s.to_toml(follow_tuned=True)
    lines = {line.split("=")[0].strip() for line in text.splitlines() if "=" in line}
    # a tuned key left at its default is a comment; one pinned to another value is a key
    assert "# model_error" in lines and "model_error" not in lines
    assert "# probe_share" in lines and "# tau_max" in lines
    assert "drift" in lines and "# drift" not in lines
    # untuned keys are written as before
    assert "v_max_pu" in lines and "method" in lines
    again = parse_scenario(tomllib.loads(text))
    assert again == s
    assert again.estimation.drift == 0.3
    assert again.estimation.model_error == DEFAULTS.model_error
    assert again.control.probe_share == DEFAULTS.probe_share
    # without the flag every key is written, as for a run's record
    assert "# model_error" not in s.to_toml()


def test_default_scenario_matches_design(desl: Scenario) -> None:
    s = desl
    assert s.grid.network == "desl-microgrid"
    assert s.time.date == dt.date(2022, 7, 18)
    assert (s.site.latitude, s.site.longitude, s.site.altitude) == (46.518, 6.565, 400.0)
    assert (s.control.v_min_pu, s.control.v_max_pu) == (0.96, 1.04)
    assert (s.control.period_s, s.control.window_s, s.control.confidence) == (30, 300, 0.99)
    assert s.measurement.pmu_buses == ("B01", "B03", "B05", "B07", "B09", "B11", "B13")
    assert s.measurement.injection_buses == ("B03", "B05", "B09", "B11", "B14")
    pv = {p.name: p for p in s.pv}
    assert pv["PV1"].bus == "B11" and not pv["PV1"].q_control and pv["PV1"].controllable
    assert pv["PV2"].bus == "B09" and pv["PV2"].q_control
    for p in s.pv:
        assert 13 <= p.kwp <= 25 and p.kwp < p.s_kva < 1.2 * p.kwp
        assert (p.surface_tilt, p.surface_azimuth) == (20.0, 180.0)
    assert {ld.bus for ld in s.load} == {"B03", "B14"}
    assert [pr.bus for pr in s.prosumer] == ["B05"]
    assert s.measurement.voltage.ratio_limit_pct == 0.2
    assert s.measurement.voltage.phase_limit_min == 10.0
    assert s.measurement.current.ratio_limit_pct == 0.5
    assert s.measurement.current.phase_limit_min == 30.0


def test_cigre_scenario_has_two_controllable_plants_at_feeder_ends() -> None:
    s = load_scenario("cigre-lv-residential")
    assert s.bus_names == NETWORK_BUSES["cigre-lv-residential"]
    assert len(s.pv) > 2
    assert {p.bus for p in s.controllable_pv} == {"Bus R15", "Bus R18"}


def test_network_bus_names_match_the_network_library() -> None:
    networks = pytest.importorskip("voltsense.networks")
    assert networks.desl_microgrid().bus_names == NETWORK_BUSES["desl-microgrid"]
    assert networks.cigre_lv_residential().bus_names == NETWORK_BUSES["cigre-lv-residential"]


def test_empty_file_lists_every_required_key() -> None:
    with pytest.raises(ConfigError) as exc:
        parse_scenario({})
    keys = {p.split(":")[0] for p in _problems(exc)}
    assert keys == REQUIRED
    assert all("missing required key" in p for p in _problems(exc))
    # choices are named
    assert any("'clear', 'cloudy'" in p for p in _problems(exc))


def _desl_dict() -> dict:
    return tomllib.loads(builtin_text("desl-2022-07-18"))


def test_every_problem_is_listed_with_key_and_allowed_values() -> None:
    d = _desl_dict()
    d["weather"]["sky"] = "sunny"
    d["control"]["v_min_pu"] = 1.05  # above v_max: a cross-key problem
    d["control"]["period_s"] = "thirty"
    d["slack"]["vm_pu"] = 1.5
    d["grid"]["colour"] = "red"
    d["pv"][0]["bus"] = "B99"
    d["pv"][1]["name"] = "PV1"
    d["measurement"]["pmu_buses"] = ["B01", "B01"]
    d["estimation"]["method"] = 3
    with pytest.raises(ConfigError) as exc:
        parse_scenario(d, source="test.toml")
    text = str(exc.value)
    problems = _problems(exc)
    assert text.startswith("test.toml: ")
    expect = {
        "weather.sky": "allowed: 'clear', 'cloudy'",
        "control.v_min_pu": "must be below control.v_max_pu",
        "control.period_s": "expected a whole number",
        "slack.vm_pu": "allowed: [0.9, 1.1]",
        "grid.colour": "unknown key; allowed in [grid]: network",
        "pv[0].bus": "allowed: B01, B02",
        "pv[1].name": "already used",
        "measurement.pmu_buses[1]": "listed twice",
        "estimation.method": "allowed: 'sf', 'f'",
    }
    for key, fragment in expect.items():
        assert any(p.startswith(key + ":") and fragment in p for p in problems), (key, problems)
    assert len(problems) == len(expect)


def test_cross_checks_skip_keys_already_reported() -> None:
    d = _desl_dict()
    d["control"]["period_s"] = "x"  # broken: no 'window_s must be >= period_s' noise
    with pytest.raises(ConfigError) as exc:
        parse_scenario(d)
    assert len(_problems(exc)) == 1


def test_cross_key_rules() -> None:
    d = _desl_dict()
    d["control"]["window_s"] = 10
    d["control"]["deadline_s"] = 60.0
    d["control"]["xi"] = 5.0
    d["weather"]["temp_air_min_c"] = 40.0
    d["measurement"]["injection_buses"] = ["B03", "B05", "B09"]  # PV1 at B11 unmeasured
    d["measurement"]["pmu_buses"] = ["B03", "B11"]  # slack missing but slack_regressor
    d["control"]["local"] = {"volt_var_v_pu": [1.0, 0.9], "volt_var_q_pu": [0.1, 0.2, 0.3]}
    d["time"]["start_s"] = 80000
    d["time"]["duration_s"] = 10000
    d["site"]["timezone"] = "Mars/Olympus"
    d["pv"][0]["controllable"] = False
    d["pv"][0]["q_control"] = True
    with pytest.raises(ConfigError) as exc:
        parse_scenario(d)
    joined = "\n".join(_problems(exc))
    for fragment in (
        "control.window_s: must be at least control.period_s",
        "control.deadline_s: must not exceed control.period_s",
        "control.xi: 5.0 exceeds 2 x 1 controllable plants",
        "weather.temp_air_min_c: must not exceed",
        "control.local.volt_var_v_pu: voltages must increase strictly",
        "control.local.volt_var_q_pu: needs one value per point",
        "control.local.volt_var_q_pu: values must not increase",
        "time.duration_s: start_s + duration_s = 90000 exceeds the day",
        "site.timezone: 'Mars/Olympus' is not an IANA time zone",
        "pv[0].q_control: true needs pv[0].controllable = true",
    ):
        assert fragment in joined, fragment
    assert "slack_regressor" not in joined  # the slack is added to the PMUs instead
    d = _desl_dict()
    d["measurement"]["pmu_buses"] = ["B03", "B11"]
    assert parse_scenario(d).measurement.pmu_buses == ("B01", "B03", "B11")
    d = _desl_dict()
    d["measurement"]["injection_buses"] = ["B03", "B05", "B09"]
    with pytest.raises(ConfigError, match=r"pv\[0\].bus: controllable plant 'PV1' at 'B11'"):
        parse_scenario(d)


def test_automatic_bus_lists_are_filled_in() -> None:
    d = _desl_dict()
    del d["measurement"]["pmu_buses"]
    d["measurement"]["injection_buses"] = []
    s = parse_scenario(d)
    assert s.measurement.pmu_buses == NETWORK_BUSES["desl-microgrid"]
    assert s.measurement.injection_buses == ("B03", "B05", "B09", "B11", "B14")
    assert 'pmu_buses = ["B01",' in s.to_toml()


def test_types_are_strict() -> None:
    d = _desl_dict()
    d["seed"] = True  # a bool is not an int
    d["measurement"]["errors"] = "yes"  # a string is not a bool (in a file)
    d["time"]["date"] = "18.07.2022"
    d["slack"]["vm_pu"] = math.inf
    with pytest.raises(ConfigError) as exc:
        parse_scenario(d)
    keys = {p.split(":")[0] for p in _problems(exc)}
    assert keys == {"seed", "measurement.errors", "time.date", "slack.vm_pu"}
    d = _desl_dict()
    d["time"]["date"] = "2022-07-20"  # ISO text is a date
    d["control"]["period_s"] = 30.0  # an integral float is an int
    s = parse_scenario(d)
    assert s.time.date == dt.date(2022, 7, 20) and s.control.period_s == 30


# --- overrides --------------------------------------------------------------------------


def test_set_overrides_coerce_every_kind() -> None:
    s = load_scenario(
        overrides=[
            "weather.sky=cloudy",
            "slack.vm_pu=1.01",
            "control.period_s=60",
            "control.window_s=600",
            "estimation.slack_regressor=false",
            "time.date=2022-07-19",
            "measurement.pmu_buses=B01,B09, B11",
            'measurement.injection_buses=["B09", "B11", "B03"]',
            "name=my day",
            "pv.PV1.kwp=18",
            "pv.1.pf_min=0.95",
            "load.L2.shape=flat",
            "measurement.voltage.noise_share=1",
            "weather.linke_turbidity=3.2",
            "control.local.volt_watt_v_pu=1.05,1.09",
            "seed=7",
        ]
    )
    assert s.weather.sky == "cloudy"
    assert s.slack.vm_pu == 1.01
    assert (s.control.period_s, s.control.window_s) == (60, 600)
    assert s.estimation.slack_regressor is False
    assert s.time.date == dt.date(2022, 7, 19)
    assert s.measurement.pmu_buses == ("B01", "B09", "B11")
    assert s.measurement.injection_buses == ("B09", "B11", "B03")
    assert s.name == "my day"
    assert s.pv[0].kwp == 18.0 and s.pv[1].pf_min == 0.95
    assert s.load[1].shape == "flat"
    assert s.measurement.voltage.noise_share == 1.0
    assert s.weather.linke_turbidity == 3.2
    assert s.control.local.volt_watt_v_pu == (1.05, 1.09)
    assert s.seed == 7
    assert s.with_overrides(["seed=8"]).seed == 8


def test_set_problems_are_listed_with_the_others() -> None:
    with pytest.raises(ConfigError) as exc:
        load_scenario(
            overrides=[
                "weather.sky",
                "weather.skies=clear",
                "pv.PV9.kwp=3",
                "pv.PV1=3",
                "measurement.voltage=1",
                "slack.vm_pu=high",
                "control.v_max_pu=0.5",
            ]
        )
    joined = "\n".join(_problems(exc))
    for fragment in (
        "--set 'weather.sky': expected KEY=VALUE",
        "--set weather.skies: unknown key 'weather.skies'; allowed in [weather]: sky,",
        "--set pv.PV9.kwp: no item 'PV9' in pv; items: 'PV1', 'PV2'",
        "--set pv.PV1: address an item and a key",
        "--set measurement.voltage: 'measurement.voltage' is a table",
        "slack.vm_pu: expected a number, got 'high'",
        "control.v_min_pu: must be below control.v_max_pu",
    ):
        assert fragment in joined, fragment


FLOAT_KEYS = [
    k
    for k in describe_keys()
    if k.kind == "float"
    and any(isinstance(a, str) and a.startswith("[") for a in k.allowed)
    and "[]" not in k.key
]


@pytest.mark.parametrize("info", FLOAT_KEYS, ids=lambda k: k.key)
def test_every_bounded_float_rejects_out_of_range(info: KeyInfo) -> None:
    rng = next(a for a in info.allowed if isinstance(a, str) and a.startswith("["))
    lo, hi = (float(x) for x in rng.strip("[]()").split(","))
    for bad in (lo - 1.0, hi + 1.0):
        with pytest.raises(ConfigError) as exc:
            load_scenario(overrides=[f"{info.key}={bad!r}"])
        assert any(p.startswith(f"{info.key}: ") and "out of range" in p for p in _problems(exc))


@settings(max_examples=30, deadline=None)
@given(value=st.floats(min_value=0.9, max_value=1.1, allow_nan=False))
def test_set_slack_level_round_trips(value: float) -> None:
    s = load_scenario(overrides=[f"slack.vm_pu={value!r}"])
    assert s.slack.vm_pu == value
    assert parse_scenario(tomllib.loads(s.to_toml())).slack.vm_pu == value


def test_describe_keys_covers_every_written_key(desl: Scenario) -> None:
    keys = {k.key for k in describe_keys()}
    flat: set[str] = set()

    def walk(d: dict, prefix: str) -> None:
        for k, v in d.items():
            if isinstance(v, dict):
                walk(v, f"{prefix}{k}.")
            elif isinstance(v, list) and v and isinstance(v[0], dict):
                for item in v:
                    walk(item, f"{prefix}{k}[].")
            else:
                flat.add(prefix + k)

    walk(desl.to_dict(), "")
    assert flat == keys
    assert {k.key for k in describe_keys() if k.required and "[]" not in k.key} == REQUIRED


# --- files --------------------------------------------------------------------------------


def test_file_with_extends_and_relative_inputs(tmp_path: Path) -> None:
    (tmp_path / "w.csv").write_text("timestamp,ghi,temp_air\n")
    f = tmp_path / "mine.toml"
    f.write_text(
        'extends = "desl-2022-07-18"\nname = "mine"\n[weather]\nsky = "cloudy"\n'
        '[inputs]\nweather = "w.csv"\n'
    )
    s = load_scenario(f)
    assert s.name == "mine" and s.weather.sky == "cloudy"
    assert s.weather.temp_air_max_c == load_scenario().weather.temp_air_max_c  # from parent
    assert s.resolve_input(s.inputs.weather) == tmp_path / "w.csv"
    assert len(s.pv) == 2  # inherited array of tables
    child = tmp_path / "child.toml"
    child.write_text(
        'extends = "mine.toml"\n[[pv]]\nname = "X"\nbus = "B11"\nkwp = 5.0\ns_kva = 5.0\n'
    )
    c = load_scenario(child)
    assert [p.name for p in c.pv] == ["X"] and c.name == "mine"  # arrays replace


def test_file_errors(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=r"not a built-in .* and no such file"):
        load_scenario(tmp_path / "nope.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[grid\nnetwork = 1\n")
    with pytest.raises(ConfigError, match=r"bad.toml: not valid TOML: .*line 1"):
        load_scenario(bad)
    loop_a = tmp_path / "a.toml"
    loop_b = tmp_path / "b.toml"
    loop_a.write_text('extends = "b.toml"\n')
    loop_b.write_text('extends = "a.toml"\n')
    with pytest.raises(ConfigError, match="cycle"):
        load_scenario(loop_a)
    missing = tmp_path / "m.toml"
    missing.write_text(
        'extends = "desl-2022-07-18"\n[inputs]\nslack = "v.parquet"\nweather = "x.txt"\n'
    )
    with pytest.raises(ConfigError) as exc:
        load_scenario(missing)
    joined = "\n".join(_problems(exc))
    assert "inputs.slack: no such file" in joined and "inputs.weather: no such file" in joined


def test_scenario_is_frozen_and_hashable(desl: Scenario) -> None:
    with pytest.raises(dataclasses.FrozenInstanceError):
        desl.seed = 3  # type: ignore[misc]
    assert hash(desl) == hash(load_scenario())
