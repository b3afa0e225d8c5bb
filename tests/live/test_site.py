"""Site files: the loopback example, and validation that lists every problem at once."""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Any

import pytest

from voltsense.errors import ConfigError
from voltsense.live.site import check_site_against, load_site, parse_site

EXAMPLE = Path(__file__).resolve().parents[2] / "examples" / "site-loopback.toml"
KEY_HEX = "00112233445566778899aabbccddeeff"


def _minimal(**top: Any) -> dict[str, Any]:
    data: dict[str, Any] = {
        "security": {"key": KEY_HEX},
        "pmu": [{"bus": "B01", "port": 47001, "idcode": 1}],
        "inverter": [{"plant": "PV1", "bus": "B11", "protocol": "udp", "port": 47111}],
    }
    data.update(top)
    return data


def test_example_site_describes_the_desl_microgrid_on_loopback() -> None:
    site = load_site(EXAMPLE, environ={})
    assert site.scenario == "desl-2022-07-18"
    assert [p.bus for p in site.pmus] == ["B01", "B03", "B05", "B07", "B09", "B11", "B13"]
    assert len({p.idcode for p in site.pmus}) == 7 and len({p.port for p in site.pmus}) == 7
    assert all(p.host == "127.0.0.1" for p in site.pmus + site.inverters)  # type: ignore[operator]
    pv1, pv2 = site.inverter("PV1"), site.inverter("PV2")
    assert (pv1.bus, pv1.protocol, pv1.unit_id) == ("B11", "udp", None)
    assert (pv2.bus, pv2.protocol, pv2.unit_id) == ("B09", "sunspec", 1)
    assert site.allow_non_loopback is False
    assert site.key is not None and len(site.key) >= 16
    assert "key" not in repr(site).split("actuation")[1]  # the key is not printed
    assert site.log_path.is_absolute() and site.log_path.name == "site-loopback.sqlite"
    assert site.override_items == ("control.period_s=30",)
    assert site.sequence_path.name == "site-loopback.sqlite.seq"


def test_example_site_matches_its_scenario() -> None:
    from voltsense.scenario.loader import load_scenario

    site = load_site(EXAMPLE, environ={})
    scenario = load_scenario(site.scenario, overrides=site.override_items)
    check_site_against(
        site,
        bus_names=scenario.bus_names,
        controllable_plants=[p.name for p in scenario.controllable_pv],
        pmu_buses=scenario.measurement.pmu_buses,
    )


def test_cross_check_lists_unknown_buses_and_uncovered_plants() -> None:
    site = parse_site(_minimal())
    with pytest.raises(ConfigError) as info:
        check_site_against(
            site,
            bus_names=["B01", "B02"],
            controllable_plants=["PV1", "PV2"],
            pmu_buses=["B01", "B03"],
        )
    text = str(info.value)
    assert "inverter[0].bus: 'B11' is not a bus" in text
    assert "'PV2' has no [[inverter]]" in text
    assert "bus 'B03' but no [[pmu]]" in text
    assert len(info.value.problems) == 3


def test_every_problem_is_listed_with_file_and_key(tmp_path: Path) -> None:
    bad = tmp_path / "bad-site.toml"
    bad.write_text(
        """
colour = "blue"
scenario = "no-such-scenario"
[network]
allow_non_loopback = "yes"
[log]
synchronous = "off"
[security]
key = "zz"
[actuation]
timeout_s = 0
retries = -1
speed = 3
[[pmu]]
bus = "B01"
host = "192.168.1.20"
port = 70000
idcode = 1
rate = 7
[[pmu]]
bus = "B01"
port = 47002
idcode = 1
extra = true
[[pmu]]
name = "no bus"
[[inverter]]
plant = "PV1"
bus = "B11"
protocol = "modbus-rtu"
port = 47111
[[inverter]]
plant = "PV2"
bus = "B09"
protocol = "udp"
port = 47002
unit_id = 3
[[inverter]]
plant = "PV3"
bus = "B07"
protocol = "sunspec"
port = 47002
unit_id = 0
"""
    )
    with pytest.raises(ConfigError) as info:
        load_site(bad, environ={})
    problems = info.value.problems
    text = str(info.value)
    assert str(bad) in text  # the file
    expected = [
        "colour: unknown key; allowed: scenario, set, network, log, security",
        "scenario: 'no-such-scenario' is neither a built-in scenario",
        "network.allow_non_loopback: 'yes' is not allowed; allowed: true, false",
        "log.synchronous: 'off' is not allowed; allowed: 'full', 'normal'",
        "security.key: is not hexadecimal",
        "actuation.timeout_s: 0 is out of range",
        "actuation.retries: -1 is out of range; allowed: integer 0..100",
        "actuation.speed: unknown key",
        "pmu[0].host: '192.168.1.20' is not a loopback address",
        "pmu[0].port: 70000 is out of range; allowed: integer 1..65535",
        "pmu[0].rate: 7 is not allowed; allowed: 1, 2, 5, 10",
        "pmu[1].extra: unknown key",
        "pmu[1].idcode: 1 duplicates pmu[0].idcode",
        "pmu[1].bus: 'B01' duplicates pmu[0].bus",
        "pmu[2].bus: missing (required)",
        "pmu[2].port: missing (required)",
        "pmu[2].idcode: missing (required)",
        "pmu[2].name: 'no bus' is not allowed",
        "inverter[0].protocol: 'modbus-rtu' is not allowed; allowed: 'udp', 'sunspec'",
        "inverter[1].unit_id: only applies to protocol 'sunspec'",
        "inverter[2].unit_id: 0 is out of range; allowed: integer 1..247",
    ]
    for item in expected:
        assert any(p.startswith(item) for p in problems), f"missing: {item}\n{text}"
    assert len(problems) == len(expected)


def test_port_clashes_are_per_transport() -> None:
    data = _minimal(
        pmu=[
            {"bus": "B01", "port": 47001, "idcode": 1},
            {"bus": "B03", "port": 47001, "idcode": 3},
        ],
        inverter=[
            {"plant": "PV1", "bus": "B11", "protocol": "udp", "port": 47001},  # UDP: no clash
            {
                "plant": "PV2",
                "bus": "B09",
                "protocol": "sunspec",
                "port": 47001,
                "host": "localhost",
            },
        ],
    )
    with pytest.raises(ConfigError) as info:
        parse_site(data)
    assert len(info.value.problems) == 2
    assert all(
        "TCP 127.0.0.1:47001 is also used by pmu PMU-B01" in p or "TCP localhost:47001" in p
        for p in info.value.problems
    )


def test_non_loopback_only_when_the_site_says_so() -> None:
    pmu = [{"bus": "B01", "host": "10.0.0.5", "port": 4712, "idcode": 1}]
    with pytest.raises(ConfigError, match="allow_non_loopback = true"):
        parse_site(_minimal(pmu=pmu))
    site = parse_site(_minimal(pmu=pmu, network={"allow_non_loopback": True}))
    assert site.pmus[0].host == "10.0.0.5" and site.allow_non_loopback


@pytest.mark.parametrize(
    ("security", "environ", "message"),
    [
        ({"key_env": "VS_KEY"}, {}, "environment variable VS_KEY is not set"),
        ({"key_env": "VS_KEY"}, {"VS_KEY": "abcd"}, "2 bytes is too short"),
        ({"key": KEY_HEX, "key_env": "VS_KEY"}, {}, "either key or key_env"),
        ({}, {}, "a shared key is needed"),
        ({"key": 1234}, {}, "allowed: a hex string"),
        ({"secret": "x", "key": KEY_HEX}, {}, "security.secret: unknown key"),
    ],
)
def test_key_problems(security: dict[str, Any], environ: dict[str, str], message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        parse_site(_minimal(security=security), environ=environ)


def test_key_from_environment_and_no_key_needed_without_udp() -> None:
    site = parse_site(_minimal(security={"key_env": "VS_KEY"}), environ={"VS_KEY": KEY_HEX})
    assert site.key == bytes.fromhex(KEY_HEX)
    sunspec_only = _minimal(
        security={}, inverter=[{"plant": "PV2", "bus": "B09", "protocol": "sunspec", "port": 502}]
    )
    site = parse_site(sunspec_only)
    assert site.key is None and site.inverters[0].unit_id == 1


def test_defaults_paths_and_overrides(tmp_path: Path) -> None:
    scenario = tmp_path / "my-scenario.toml"
    scenario.write_text('extends = "desl-2022-07-18"\n')
    data = _minimal(
        scenario="my-scenario.toml",
        log={"path": "logs/run.sqlite"},
        set={
            "control": {"period_s": 5, "window_s": 60},
            "weather.sky": "cloudy",
            "measurement": {"pmu_buses": ["B01", "B11"]},
        },
    )
    site = parse_site(data, base_dir=tmp_path)
    assert site.scenario == str(scenario)
    assert site.log_path == (tmp_path / "logs" / "run.sqlite").resolve()
    assert site.overrides == {
        "control.period_s": 5,
        "control.window_s": 60,
        "weather.sky": "cloudy",
        "measurement.pmu_buses": ["B01", "B11"],
    }
    # every KEY=VALUE text parses back to the same TOML value
    for item in site.override_items:
        key, value = item.split("=", 1)
        assert tomllib.loads(f"v = {value}")["v"] == site.overrides[key]
    pmu = site.pmus[0]
    assert (pmu.name, pmu.host, pmu.rate) == ("PMU-B01", "127.0.0.1", 10)
    assert site.actuation.retries == 2 and site.actuation.ack is True
    assert site.inverters[0].name == "PV1"


def test_file_errors(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="cannot read site file"):
        load_site(tmp_path / "missing.toml")
    broken = tmp_path / "broken.toml"
    broken.write_text("[[pmu]\nbus = 1\n")
    with pytest.raises(ConfigError, match=r"invalid TOML.*line 1"):
        load_site(broken)
    with pytest.raises(ConfigError, match="at least one"):
        parse_site(_minimal(pmu=[]))
    with pytest.raises(ConfigError, match=r"expected an array of tables \[\[pmu\]\]"):
        parse_site(_minimal(pmu={"bus": "B01"}))
