"""Validate a scenario mapping: every problem at once, each with its key and allowed values."""

from __future__ import annotations

import dataclasses
import itertools
import zoneinfo
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from voltsense.errors import ConfigError
from voltsense.scenario.config import NETWORK_BUSES, Scenario
from voltsense.scenario.elements import (
    check_profiles,
    network_plants,
    raw_network_plants,
    scenario_source,
)
from voltsense.scenario.overrides import apply_override, deepcopy_plain
from voltsense.scenario.refit import fit_to_network, override_child
from voltsense.scenario.schema import parse_table

__all__ = ["parse_scenario"]


def _validate(s: Scenario, problems: list[str], *, skip_buses: bool = False) -> Scenario:
    """Cross-key checks; returns the scenario with automatic bus lists filled in."""
    try:
        buses = s.bus_names
    except ConfigError as exc:  # grid.network names no built-in and no usable file
        problems.extend(exc.problems)
        buses, skip_buses = ("",), True
    bus_set = set(buses)
    slack = buses[0]
    allowed_buses = ", ".join(buses)
    first_unknown: list[str] = []
    if not skip_buses and s.grid.network in NETWORK_BUSES:
        # Built-in nets carry no sgens and no SimBench profiles (CIGRE's loads are read at
        # build time): nothing to load here, so validating stays cheap.
        check_profiles(s, None, problems)
    elif not skip_buses:
        # The net's own sgens become plants (grid.sgens = "pv"); profiles must fit the net.
        try:
            source = scenario_source(s)
        except ConfigError as exc:
            problems.extend(exc.problems)
        else:
            extra = network_plants(s, source)
            if extra:
                s = dataclasses.replace(
                    s, pv=(*s.pv, *extra), network_plants=tuple(p.name for p in extra)
                )
            check_profiles(s, source, problems)

    def check_bus(key: str, bus: str, *, not_slack: bool = False) -> None:
        if skip_buses:
            return
        if bus not in bus_set:
            # The allowed buses once, in the first such problem; the others point there.
            if first_unknown:
                allowed = f"the buses listed under {first_unknown[0]}"
            else:
                allowed = allowed_buses
                first_unknown.append(key)
            problems.append(
                f"{key}: unknown bus {bus!r} of network {s.grid.network!r}; allowed: {allowed}"
            )
        elif not_slack and bus == slack:
            problems.append(f"{key}: {bus!r} is the slack bus; allowed: any other bus")

    # time
    if s.time.start_s + s.time.duration_s > 86400:
        problems.append(
            f"time.duration_s: start_s + duration_s = {s.time.start_s + s.time.duration_s} "
            "exceeds the day (86400 s)"
        )
    # site
    try:
        zoneinfo.ZoneInfo(s.site.timezone)
    except (zoneinfo.ZoneInfoNotFoundError, ValueError):
        problems.append(
            f"site.timezone: {s.site.timezone!r} is not an IANA time zone "
            "(for example 'Europe/Zurich', 'UTC')"
        )
    # weather
    w = s.weather
    if w.temp_air_min_c > w.temp_air_max_c:
        problems.append(
            "weather.temp_air_min_c: must not exceed weather.temp_air_max_c "
            f"({w.temp_air_min_c} > {w.temp_air_max_c})"
        )
    if w.temp_air_min_hour >= w.temp_air_max_hour:
        problems.append(
            "weather.temp_air_min_hour: must be earlier than "
            f"weather.temp_air_max_hour ({w.temp_air_min_hour} >= "
            f"{w.temp_air_max_hour})"
        )
    if w.cloud_kt_min > w.cloud_kt_max:
        problems.append(
            f"weather.cloud_kt_min: must not exceed weather.cloud_kt_max "
            f"({w.cloud_kt_min} > {w.cloud_kt_max})"
        )
    if w.edge_ramp_s_min > w.edge_ramp_s_max:
        problems.append(
            f"weather.edge_ramp_s_min: must not exceed weather.edge_ramp_s_max "
            f"({w.edge_ramp_s_min} > {w.edge_ramp_s_max})"
        )
    sl = s.slack
    if sl.tap_step_pu > 0 and sl.tap_deadband_pu <= sl.tap_step_pu / 2:
        problems.append(
            f"slack.tap_deadband_pu: must exceed half of slack.tap_step_pu "
            f"({sl.tap_deadband_pu} <= {sl.tap_step_pu / 2}), or the tap changer hunts"
        )
    # devices
    names: dict[str, str] = {}
    controllable_buses: dict[str, str] = {}
    devices: list[tuple[str, str, str]] = [
        *((f"pv[{i}]", p.name, p.bus) for i, p in enumerate(s.pv)),
        *((f"load[{i}]", ld.name, ld.bus) for i, ld in enumerate(s.load)),
        *((f"prosumer[{i}]", pr.name, pr.bus) for i, pr in enumerate(s.prosumer)),
    ]
    for key, name, bus in devices:
        if name in names:
            problems.append(
                f"{key}.name: {name!r} is already used by {names[name]}; "
                "names must be unique across pv, load and prosumer"
            )
        else:
            names[name] = key
        check_bus(f"{key}.bus", bus, not_slack=True)
    for i, p in enumerate(s.pv):
        key = f"pv[{i}]"
        if p.q_control and not p.controllable:
            problems.append(f"{key}.q_control: true needs {key}.controllable = true")
        if p.controllable:
            if p.bus in controllable_buses:
                problems.append(
                    f"{key}.bus: {p.bus!r} already hosts controllable plant "
                    f"{controllable_buses[p.bus]!r}; one controllable plant per bus"
                )
            controllable_buses[p.bus] = p.name
    for i, pr in enumerate(s.prosumer):
        key = f"prosumer[{i}]"
        if pr.ramp_s_min > pr.ramp_s_max:
            problems.append(
                f"{key}.ramp_s_min: must not exceed {key}.ramp_s_max "
                f"({pr.ramp_s_min} > {pr.ramp_s_max})"
            )
        if pr.active_from_hour >= pr.active_to_hour:
            problems.append(
                f"{key}.active_from_hour: must be earlier than "
                f"{key}.active_to_hour ({pr.active_from_hour} >= "
                f"{pr.active_to_hour})"
            )
    # measurement
    m = s.measurement
    pmu = m.pmu_buses or buses
    device_buses = {bus for _, _, bus in devices}
    injection_default = tuple(b for b in buses if b in device_buses)
    inj = m.injection_buses or injection_default
    for key, lst in (("measurement.pmu_buses", pmu), ("measurement.injection_buses", inj)):
        seen: set[str] = set()
        for i, b in enumerate(lst):
            check_bus(f"{key}[{i}]", b)
            if b in seen:
                problems.append(f"{key}[{i}]: {b!r} is listed twice")
            seen.add(b)
    if not skip_buses and slack not in pmu:
        # The slack is always measured (the loop's reference and, with
        # estimation.slack_regressor, a regressor); on a net whose slack is the MV side of
        # the substation, that PMU stands for the substation's MV voltage measurement.
        pmu = (slack, *pmu)
    if not skip_buses and slack in inj:
        problems.append(
            f"measurement.injection_buses: {slack!r} is the slack bus, whose "
            "injection is not an input; allowed: any other bus"
        )
    for i, p in enumerate(s.pv):
        if p.controllable and p.bus in bus_set and p.bus not in inj:
            problems.append(
                f"pv[{i}].bus: controllable plant {p.name!r} at {p.bus!r} needs "
                f"{p.bus!r} in measurement.injection_buses (the controller uses its "
                "measured P and Q)"
            )
    # control
    c = s.control
    if c.v_min_pu >= c.v_max_pu:
        problems.append(
            f"control.v_min_pu: must be below control.v_max_pu ({c.v_min_pu} >= {c.v_max_pu})"
        )
    if c.window_s < c.period_s:
        problems.append(
            f"control.window_s: must be at least control.period_s ({c.window_s} < {c.period_s})"
        )
    if c.deadline_s > c.period_s:
        problems.append(
            f"control.deadline_s: must not exceed control.period_s ({c.deadline_s} > {c.period_s})"
        )
    n_ctrl = len(s.controllable_pv)
    if c.xi > 2 * n_ctrl and n_ctrl > 0:
        problems.append(
            f"control.xi: {c.xi} exceeds 2 x {n_ctrl} controllable plants; "
            f"allowed: [0, {2 * n_ctrl}]"
        )
    loc = c.local
    _check_curve(
        problems, "control.local.volt_var", loc.volt_var_v_pu, loc.volt_var_q_pu, lo=-1.0, hi=1.0
    )
    _check_curve(
        problems, "control.local.volt_watt", loc.volt_watt_v_pu, loc.volt_watt_p_pu, lo=0.0, hi=1.0
    )
    # estimation
    e = s.estimation
    if e.tau_min >= e.tau_max:
        problems.append(
            f"estimation.tau_min: must be below estimation.tau_max ({e.tau_min} >= {e.tau_max})"
        )
    # inputs
    for name in ("weather", "injections", "slack"):
        path = getattr(s.inputs, name)
        if path:
            resolved = s.resolve_input(path)
            if not resolved.is_file():
                problems.append(f"inputs.{name}: no such file {str(resolved)!r}")
            elif resolved.suffix.lower() not in (".csv", ".parquet", ".pq"):
                problems.append(f"inputs.{name}: {path!r} must be .csv or .parquet")
    if m.pmu_buses != pmu or m.injection_buses != inj:
        s = dataclasses.replace(
            s, measurement=dataclasses.replace(m, pmu_buses=tuple(pmu), injection_buses=inj)
        )
    return s


def _check_curve(
    problems: list[str],
    key: str,
    v: tuple[float, ...],
    y: tuple[float, ...],
    *,
    lo: float,
    hi: float,
) -> None:
    ykey = key + ("_q_pu" if "var" in key else "_p_pu")
    vkey = key + "_v_pu"
    if len(v) < 2:
        problems.append(f"{vkey}: needs at least 2 points, got {len(v)}")
    if len(v) != len(y):
        problems.append(f"{ykey}: needs one value per point of {vkey} ({len(y)} != {len(v)})")
    if any(b <= a for a, b in itertools.pairwise(v)):
        problems.append(f"{vkey}: voltages must increase strictly, got {list(v)}")
    if any(b > a for a, b in itertools.pairwise(y)):
        problems.append(f"{ykey}: values must not increase with the voltage, got {list(y)}")
    if any(not lo <= val <= hi for val in y):
        problems.append(f"{ykey}: values must lie in [{lo:g}, {hi:g}], got {list(y)}")


def parse_scenario(
    data: Mapping[str, Any],
    *,
    overrides: Sequence[str] = (),
    source: str = "<dict>",
    base_dir: str | Path = ".",
) -> Scenario:
    """Validate a scenario given as a (TOML-like) mapping, after applying overrides.

    Parameters
    ----------
    data : mapping
        The scenario's tables and keys (as :func:`tomllib.loads` returns them).
    overrides : sequence of str
        ``KEY=VALUE`` items, for example ``"weather.sky=cloudy"`` or ``"pv.PV1.kwp=20"``
        (array-of-tables items by name or by index, ``pv.0.kwp``).
    source : str
        Where the data came from, for error messages.
    base_dir : str or path
        Directory that relative ``[inputs]`` paths are resolved against.

    Raises
    ------
    ConfigError
        Listing every problem (unknown keys, wrong types, values out of range, missing
        required keys, inconsistent keys).
    """
    problems: list[str] = []
    raw = deepcopy_plain(dict(data))
    raw.pop("extends", None)
    child = override_child(overrides)
    if "grid" in child:
        raw = fit_to_network(raw, child, base_dir=base_dir, source=source)
    # The net's own PV sgens as [[pv]] tables before the --set items, which may address them
    # (whether they exist depends on the [grid] the --set items leave).
    trial = deepcopy_plain(raw)
    for item in overrides:
        apply_override(trial, item, [], root=Scenario)
    made = raw_network_plants(trial, base_dir=base_dir)
    if made and isinstance(raw.get("pv", []), list):
        raw["pv"] = [*raw.get("pv", []), *made]
    for item in overrides:
        apply_override(raw, item, problems, root=Scenario)
    invalid: set[str] = set()
    parsed = parse_table(Scenario, raw, "", problems, invalid)
    scenario = dataclasses.replace(parsed, source=source, base_dir=str(base_dir))
    cross: list[str] = []
    scenario = _validate(scenario, cross, skip_buses="grid.network" in invalid or "grid" in invalid)
    if made:
        kept = {p.name for p in scenario.pv}
        scenario = dataclasses.replace(
            scenario,
            network_plants=tuple(
                dict.fromkeys(
                    [*(p["name"] for p in made if p["name"] in kept), *scenario.network_plants]
                )
            ),
        )
    # a cross-key problem that mentions a key already reported as broken adds nothing
    problems += [c for c in cross if not any(_mentions(c, k) for k in invalid)]
    if problems:
        raise ConfigError(problems, source=source)
    return scenario


def _mentions(message: str, key: str) -> bool:
    """Whether ``message`` names ``key`` (as a whole key, not as a prefix of a longer one)."""
    start = 0
    while (i := message.find(key, start)) >= 0:
        end = i + len(key)
        before_ok = i == 0 or not (message[i - 1].isalnum() or message[i - 1] in "_.[")
        after_ok = end == len(message) or not (message[end].isalnum() or message[end] == "_")
        if before_ok and after_ok:
            return True
        start = end
    return False
