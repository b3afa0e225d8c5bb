"""Scenario settings: typed, frozen dataclasses, one per TOML table.

A scenario is a TOML document whose tables mirror the dataclasses below (``[grid]``,
``[site]``, ``[time]``, ``[weather]``, ``[slack]``, ``[[pv]]``, ``[[load]]``, ``[[prosumer]]``,
``[measurement]``, ``[control]``, ``[estimation]``, ``[inputs]``). Each field carries its
schema (default, range, unit, meaning) in its metadata and its allowed values in its type
(``Literal``), so the validator (:mod:`.validate`), the ``--set`` coercion (:mod:`.overrides`),
the TOML writer (:mod:`.toml_writer`) and the key reference (:func:`.schema.describe_keys`)
read one source and can never disagree.
"""

# ``_key`` returns ``dataclasses.field(...)``; ruff cannot see that.
# ruff: noqa: RUF009

from __future__ import annotations

import dataclasses
import datetime as dt
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from voltsense.estimation.defaults import DEFAULTS

__all__ = [
    "NETWORK_BUSES",
    "ControlSettings",
    "CurrentSensorSettings",
    "EstimationSettings",
    "GridSettings",
    "InputSettings",
    "LoadSettings",
    "LocalControlSettings",
    "MeasurementSettings",
    "NetworkName",
    "PVPlantSettings",
    "ProsumerSettings",
    "Scenario",
    "SiteSettings",
    "SlackSettings",
    "TimeSettings",
    "VoltageSensorSettings",
    "WeatherSensorSettings",
    "WeatherSettings",
]

NetworkName = Literal["desl-microgrid", "cigre-lv-residential"]

#: Bus names of each built-in network, the slack first (``voltsense.networks`` order).
NETWORK_BUSES: dict[str, tuple[str, ...]] = {
    "desl-microgrid": tuple(f"B{k:02d}" for k in range(1, 15)),
    "cigre-lv-residential": ("Bus 0", *(f"Bus R{k}" for k in range(1, 19))),
}


def _key(
    default: Any = dataclasses.MISSING,
    doc: str = "",
    *,
    lo: float | None = None,
    hi: float | None = None,
    lo_open: bool = False,
    hi_open: bool = False,
    unit: str = "",
    tuned: bool = False,
) -> Any:
    """A dataclass field carrying the schema of one scenario key.

    ``tuned`` marks a default kept in :data:`voltsense.estimation.defaults.DEFAULTS` (the
    estimator's and the probing defaults, the ones a release re-chooses on its tuning days):
    ``scenario new`` writes such a key commented out, so that a site's file follows the
    software's value until it pins one.
    """
    meta = {
        "doc": doc,
        "lo": lo,
        "hi": hi,
        "lo_open": lo_open,
        "hi_open": hi_open,
        "unit": unit,
        "tuned": tuned,
    }
    if default is dataclasses.MISSING:
        return field(metadata=meta)
    if isinstance(default, list | dict) or dataclasses.is_dataclass(default):
        return field(default_factory=lambda: default, metadata=meta)
    return field(default=default, metadata=meta)


# ----------------------------------------------------------------------------------------
# The settings, table by table
# ----------------------------------------------------------------------------------------


@dataclass(frozen=True, kw_only=True)
class GridSettings:
    """``[grid]``: which network the twin simulates."""

    network: str = _key(
        doc="built-in network ('desl-microgrid' | 'cigre-lv-residential') or a pandapower JSON "
        "file (pandapower.to_json; relative to this file); its bus names are what every 'bus' "
        "key refers to"
    )
    loads: Literal["network", "ignore"] = _key(
        "network",
        "'network': the net's own in-service loads (p_mw, q_mvar times scaling) are simulated, "
        "driven by grid.profiles, besides any [[load]]; 'ignore': only the [[load]] entries",
    )
    sgens: Literal["pv", "injection", "ignore"] = _key(
        "pv",
        "the net's in-service static generators: 'pv': each PV sgen (type PV or none) becomes a "
        "[[pv]] plant named after it (kwp = p_mw x scaling, s_kva = sn_mva, site weather), other "
        "types follow grid.profiles; 'injection': all follow grid.profiles; 'ignore': dropped",
    )
    sgen_controllable: bool = _key(
        False, "grid.sgens = 'pv': the plants made from the net's sgens are controllable (P only)"
    )
    storage: Literal["network", "ignore"] = _key(
        "network", "the net's in-service storage units: fixed p_mw, q_mvar (load sign) or dropped"
    )
    profiles: str = _key(
        "constant",
        "what drives the net's own elements: 'constant' (their p_mw, q_mvar all day), "
        "'simbench' (the net's SimBench profiles, the same month and day of the profile year, "
        "read on the site's clock), or a CSV/Parquet file of per-element multipliers, columns "
        "<table>.<name or index> such as load.Load 1, sgen.3, or kW p_kw.<table>.<name> "
        "(pandapower's sign; relative to this file)",
    )
    profile_variability: float = _key(
        0.03,
        "relative std of a seeded 1-s fluctuation (Ornstein-Uhlenbeck) on each profiled load "
        "between the profile's samples (0: the interpolated profile alone)",
        lo=0,
        hi=1,
    )
    profile_tau_s: float = _key(60.0, "correlation time of that fluctuation", lo=1, unit="s")


@dataclass(frozen=True, kw_only=True)
class SiteSettings:
    """``[site]``: where the PV plants are (solar geometry, clear sky, local clock)."""

    latitude: float = _key(46.518, "site latitude, north positive", lo=-90, hi=90, unit="°")
    longitude: float = _key(6.565, "site longitude, east positive", lo=-180, hi=180, unit="°")
    altitude: float = _key(400.0, "site altitude above sea level", lo=-500, hi=9000, unit="m")
    timezone: str = _key(
        "Europe/Zurich", "IANA time zone of the local clock that shapes the daily load profiles"
    )


@dataclass(frozen=True, kw_only=True)
class TimeSettings:
    """``[time]``: the simulated day (UTC) and the window of it that is simulated."""

    date: dt.date = _key(doc="the simulated day (UTC, 00:00 to 24:00); the day before seeds LS")
    start_s: int = _key(0, "first simulated second after 00:00 UTC", lo=0, hi=86399, unit="s")
    duration_s: int = _key(86400, "simulated seconds (1-s resolution)", lo=1, hi=86400, unit="s")


@dataclass(frozen=True, kw_only=True)
class WeatherSettings:
    """``[weather]``: clear sky at the site, optional cloud transients, air temperature."""

    sky: Literal["clear", "cloudy"] = _key(
        doc="'clear': pvlib clear sky; 'cloudy': seeded cloud transients on top of it"
    )
    clearsky_model: Literal["ineichen", "haurwitz", "simplified_solis"] = _key(
        "ineichen", "pvlib clear-sky model (Location.get_clearsky)"
    )
    linke_turbidity: float | Literal["climatology"] = _key(
        "climatology",
        "Linke turbidity for 'ineichen'; 'climatology' looks up pvlib's monthly maps at the site",
        lo=0.5,
        hi=10,
    )
    albedo: float = _key(0.25, "ground albedo for the transposition", lo=0, hi=1)
    wind_speed: float = _key(1.0, "wind speed for the cell temperature", lo=0, hi=40, unit="m/s")
    temp_air_min_c: float = _key(17.0, "daily minimum air temperature", lo=-40, hi=50, unit="°C")
    temp_air_max_c: float = _key(30.0, "daily maximum air temperature", lo=-40, hi=60, unit="°C")
    temp_air_min_hour: float = _key(
        5.5, "local hour of the minimum air temperature", lo=0, hi=24, hi_open=True, unit="h"
    )
    temp_air_max_hour: float = _key(
        15.5, "local hour of the maximum air temperature", lo=0, hi=24, hi_open=True, unit="h"
    )
    cloud_cover: float = _key(
        0.35, "'cloudy': long-run share of daylight seconds under a cloud", lo=0, hi=1, hi_open=True
    )
    cloud_duration_s: float = _key(
        240.0, "'cloudy': median duration of one cloud passage (log-normal)", lo=1, unit="s"
    )
    cloud_kt_min: float = _key(
        0.25, "'cloudy': lowest clear-sky index under a cloud", lo=0, hi=1, unit="1"
    )
    cloud_kt_max: float = _key(
        0.7, "'cloudy': highest clear-sky index under a cloud", lo=0, hi=1, unit="1"
    )
    edge_ramp_s_min: float = _key(
        8.0, "'cloudy': shortest transit of a cloud edge (sets the steepest ramp)", lo=1, unit="s"
    )
    edge_ramp_s_max: float = _key(60.0, "'cloudy': longest transit of a cloud edge", lo=1, unit="s")
    enhancement_max: float = _key(
        0.15, "'cloudy': largest cloud-enhancement overshoot of the clear-sky index", lo=0, hi=0.6
    )
    cloud_kt_noise: float = _key(
        0.03, "'cloudy': std of the clear-sky index fluctuation inside a cloud", lo=0, hi=0.3
    )


@dataclass(frozen=True, kw_only=True)
class SlackSettings:
    """``[slack]``: the voltage the upstream grid imposes at the slack bus."""

    vm_pu: float = _key(
        doc="level the upstream tap changer regulates to", lo=0.9, hi=1.1, unit="pu"
    )
    daily_swing_pu: float = _key(
        0.006,
        "rise of the upstream voltage with the sun (MV-level PV), peak",
        lo=-0.05,
        hi=0.05,
        unit="pu",
    )
    drift_pu: float = _key(
        0.003, "std of the slow random drift (Ornstein-Uhlenbeck)", lo=0, hi=0.05, unit="pu"
    )
    drift_tau_s: float = _key(5400.0, "correlation time of the slow drift", lo=1, unit="s")
    noise_pu: float = _key(
        2e-4, "std of the fast fluctuation (Ornstein-Uhlenbeck)", lo=0, hi=0.01, unit="pu"
    )
    noise_tau_s: float = _key(60.0, "correlation time of the fast fluctuation", lo=1, unit="s")
    tap_step_pu: float = _key(
        0.01, "voltage step of one upstream tap (0 disables taps)", lo=0, hi=0.05, unit="pu"
    )
    tap_deadband_pu: float = _key(
        0.0065, "deviation from vm_pu that the tap changer tolerates", lo=0, hi=0.1, unit="pu"
    )
    tap_delay_s: float = _key(
        120.0, "time the deviation must persist before a tap moves", lo=0, unit="s"
    )


@dataclass(frozen=True, kw_only=True)
class PVPlantSettings:
    """``[[pv]]``: one PV plant (PVWatts DC, converter AC limit); controllable or not."""

    name: str = _key(doc="unique name of the plant")
    bus: str = _key(doc="bus the plant injects into")
    kwp: float = _key(doc="DC nameplate at STC (PVWatts pdc0)", lo=0, lo_open=True, unit="kW")
    s_kva: float = _key(
        doc="converter rating (AC apparent power limit)", lo=0, lo_open=True, unit="kVA"
    )
    surface_tilt: float = _key(20.0, "panel tilt from horizontal", lo=0, hi=90, unit="°")
    surface_azimuth: float = _key(
        180.0, "panel azimuth, clockwise from north (180 = south)", lo=0, hi=360, unit="°"
    )
    controllable: bool = _key(
        True, "true: the controller sets its P (and Q); false: it injects its MPP at unity PF"
    )
    q_control: bool = _key(False, "true: four-quadrant converter (P and Q); false: P only (q = 0)")
    pf_min: float = _key(0.9, "minimum power factor when q_control", lo=0, hi=1, lo_open=True)
    gamma_pdc: float = _key(
        -0.0037, "PVWatts temperature coefficient of power", lo=-0.02, hi=0, unit="1/°C"
    )
    eta_inv_nom: float = _key(0.96, "PVWatts nominal inverter efficiency", lo=0.5, hi=1, unit="1")
    losses_pct: float = _key(
        3.0,
        "DC losses (soiling, wiring, mismatch) applied to PVWatts DC power",
        lo=0,
        hi=50,
        unit="%",
    )
    temperature_model: Literal[
        "open_rack_glass_polymer",
        "open_rack_glass_glass",
        "close_mount_glass_glass",
        "insulated_back_glass_polymer",
    ] = _key("open_rack_glass_polymer", "pvlib SAPM cell-temperature parameter set")


@dataclass(frozen=True, kw_only=True)
class LoadSettings:
    """``[[load]]``: an uncontrollable consumer with a daily shape and 1-s variability."""

    name: str = _key(doc="unique name of the load")
    bus: str = _key(doc="bus the load is connected to")
    p_peak_kw: float = _key(doc="peak of the daily shape (consumption)", lo=0, unit="kW")
    pf: float = _key(0.95, "power factor (lagging: the load absorbs Q)", lo=0, hi=1, lo_open=True)
    shape: Literal["residential", "commercial", "flat"] = _key(
        "residential", "daily shape (local clock)"
    )
    base_share: float = _key(0.3, "night-time level as a share of the peak", lo=0, hi=1)
    variability: float = _key(
        0.08, "relative std of the slow and fast random fluctuations", lo=0, hi=1
    )
    appliance_kw: float = _key(
        1.5, "mean size of switched appliances (rectangular pulses; 0: none)", lo=0, unit="kW"
    )
    appliance_rate_per_h: float = _key(
        6.0, "appliance switch-ons per hour at the peak of the shape", lo=0, unit="1/h"
    )
    appliance_duration_s: float = _key(
        180.0, "median appliance on-time (log-normal)", lo=1, unit="s"
    )


@dataclass(frozen=True, kw_only=True)
class ProsumerSettings:
    """``[[prosumer]]``: a battery imitating a prosumer: P and Q steps and ramps."""

    name: str = _key(doc="unique name of the prosumer")
    bus: str = _key(doc="bus the prosumer is connected to")
    p_max_kw: float = _key(doc="largest |P| setpoint (charge or discharge)", lo=0, unit="kW")
    q_max_kvar: float = _key(0.0, "largest |Q| setpoint", lo=0, unit="kvar")
    p_changes_per_day: float = _key(16.0, "P setpoint changes in the active hours", lo=0)
    q_changes_per_day: float = _key(6.0, "Q setpoint changes in the active hours", lo=0)
    idle_share: float = _key(0.3, "share of setpoints that are zero", lo=0, hi=1)
    ramp_share: float = _key(0.5, "share of changes that ramp (the others step)", lo=0, hi=1)
    ramp_s_min: float = _key(30.0, "shortest ramp", lo=1, unit="s")
    ramp_s_max: float = _key(600.0, "longest ramp", lo=1, unit="s")
    noise_kw: float = _key(0.05, "std of the converter's 1-s jitter on P and Q", lo=0, unit="kW")
    active_from_hour: float = _key(6.0, "local hour the schedule starts", lo=0, hi=24, unit="h")
    active_to_hour: float = _key(22.0, "local hour the schedule ends", lo=0, hi=24, unit="h")


@dataclass(frozen=True, kw_only=True)
class VoltageSensorSettings:
    """``[measurement.voltage]``: voltage transducer (IEC 61869-3 accuracy class)."""

    ratio_limit_pct: float = _key(0.2, "ratio-error limit of the class (= 3 sigma)", lo=0, unit="%")
    phase_limit_min: float = _key(
        10.0, "phase-displacement limit of the class (= 3 sigma)", lo=0, unit="min"
    )
    noise_share: float = _key(
        0.5,
        "share of the error variance that is white noise per report; the rest is a fixed "
        "per-sensor bias",
        lo=0,
        hi=1,
    )


@dataclass(frozen=True, kw_only=True)
class CurrentSensorSettings:
    """``[measurement.current]``: current transducer (IEC 61869-2 accuracy class)."""

    ratio_limit_pct: float = _key(0.5, "ratio-error limit of the class (= 3 sigma)", lo=0, unit="%")
    phase_limit_min: float = _key(
        30.0, "phase-displacement limit of the class (= 3 sigma)", lo=0, unit="min"
    )
    noise_share: float = _key(
        0.5,
        "share of the error variance that is white noise per report; the rest is a fixed "
        "per-sensor bias",
        lo=0,
        hi=1,
    )


@dataclass(frozen=True, kw_only=True)
class WeatherSensorSettings:
    """``[measurement.weather]``: pyranometer and air thermometer of the meteo box."""

    ghi_limit_pct: float = _key(2.0, "relative ghi error limit (= 3 sigma)", lo=0, unit="%")
    temp_air_limit_c: float = _key(0.3, "air temperature error limit (= 3 sigma)", lo=0, unit="°C")
    noise_share: float = _key(0.5, "share of the error variance that is white noise", lo=0, hi=1)


@dataclass(frozen=True, kw_only=True)
class MeasurementSettings:
    """``[measurement]``: what the controller sees, and how wrong it is."""

    pmu_buses: tuple[str, ...] = _key(
        (),
        "buses whose voltage phasor a PMU reports; [] = every bus; the slack is always "
        "measured (added first when missing)",
    )
    injection_buses: tuple[str, ...] = _key(
        (), "buses whose P, Q are measured; [] = every bus with a PV plant, load or prosumer"
    )
    errors: bool = _key(True, "false: ideal sensors (no transducer error, no dropouts)")
    reporting: Literal["average", "decimate"] = _key(
        "average", "PMU reports reduced to 1 s by averaging them or by keeping one per second"
    )
    report_rate_hz: int = _key(
        10, "PMU reporting rate (10 = every 100 ms)", lo=1, hi=200, unit="1/s"
    )
    dropout_rate: float = _key(
        0.0,
        "share of seconds in which a bus's device reports nothing (NaN)",
        lo=0,
        hi=1,
        hi_open=True,
    )
    dropout_mean_s: float = _key(1.0, "mean length of one dropout (geometric)", lo=1, unit="s")
    voltage: VoltageSensorSettings = _key(VoltageSensorSettings(), "voltage transducers")
    current: CurrentSensorSettings = _key(CurrentSensorSettings(), "current transducers")
    weather: WeatherSensorSettings = _key(WeatherSensorSettings(), "meteo box")


@dataclass(frozen=True, kw_only=True)
class LocalControlSettings:
    """``[control.local]``: IEEE 1547-2018 volt-var and volt-watt curves (the 'local' baseline)."""

    volt_var_v_pu: tuple[float, ...] = _key(
        (0.92, 0.98, 1.02, 1.08), "volt-var breakpoints V1..V4", unit="pu"
    )
    volt_var_q_pu: tuple[float, ...] = _key(
        (0.44, 0.0, 0.0, -0.44), "volt-var Q at V1..V4, share of s_kva (+ = inject)", unit="pu"
    )
    volt_watt_v_pu: tuple[float, ...] = _key(
        (1.06, 1.10), "volt-watt breakpoints V1, V2", unit="pu"
    )
    volt_watt_p_pu: tuple[float, ...] = _key(
        (1.0, 0.2),
        "volt-watt P limit at V1, V2, share of the rated active power (s_kva)",
        unit="pu",
    )
    volt_var_response_s: float = _key(5.0, "volt-var open-loop response time", lo=0, unit="s")
    volt_watt_response_s: float = _key(10.0, "volt-watt open-loop response time", lo=0, unit="s")


@dataclass(frozen=True, kw_only=True)
class TriggerScenarioSettings:
    """``[control.trigger]``: extra cycles between the regular ones (docs/control.md)."""

    enabled: bool = _key(
        True, "run an extra cycle when the grid leaves what the last cycle expected"
    )
    band_pu: float = _key(
        0.002,
        "delta: a voltage outside [v_min + delta, v_max - delta] may trigger",
        lo=0,
        hi=0.1,
        unit="pu",
    )
    rise_pu: float = _key(
        0.002,
        "and only if it is this far beyond the last cycle's prediction",
        lo=0,
        hi=0.1,
        unit="pu",
    )
    output_jump: float = _key(
        0.25, "a plant's P moving by this share of its rating triggers (0 = off)", lo=0, hi=1
    )
    min_interval_s: int = _key(5, "least time between two triggered cycles", lo=0, unit="s")
    max_per_period: int = _key(2, "most triggered cycles between two regular ones", lo=0)


@dataclass(frozen=True, kw_only=True)
class SafetyNetSettings:
    """``[control.safety_net]``: local IEEE 1547 curves just above the central limits."""

    enabled: bool = _key(
        True,
        "inverters keep a volt-watt (and, four-quadrant, volt-var) curve that can only lower "
        "the central setpoint (robust, nonrobust, oracle)",
    )
    offset_pu: float = _key(
        0.0005, "the curves start this far above v_max (V1)", lo=0, hi=0.1, unit="pu"
    )
    width_pu: float = _key(
        0.004,
        "volt-watt reaches 0 and volt-var its limit this far above V1",
        lo=0,
        hi=0.2,
        lo_open=True,
        unit="pu",
    )
    volt_var: bool = _key(True, "four-quadrant plants also absorb reactive power")
    q_share: float = _key(
        0.44, "volt-var absorption at V1 + width, share of s_kva (1547 default)", lo=0, hi=1
    )


@dataclass(frozen=True, kw_only=True)
class ControlSettings:
    """``[control]``: limits, timing and the robust controller's settings."""

    v_min_pu: float = _key(doc="lower voltage limit", lo=0.5, hi=1.5, unit="pu")
    v_max_pu: float = _key(doc="upper voltage limit", lo=0.5, hi=1.5, unit="pu")
    period_s: int = _key(doc="control period", lo=1, hi=3600, unit="s")
    window_s: int = _key(
        doc="estimation window (noise variance, margins)", lo=1, hi=86400, unit="s"
    )
    confidence: float = _key(
        0.99, "confidence of the coefficient intervals", lo=0, hi=1, lo_open=True, hi_open=True
    )
    deadline_s: float = _key(
        0.0,
        "cycle deadline; a late cycle keeps the previous setpoints (0 = the period)",
        lo=0,
        unit="s",
    )
    xi: float = _key(2.0, "robust budget (Bertsimas-Sim), 0 to 2 x controllable plants", lo=0)
    sign_prior: bool = _key(
        True,
        "robust: cut the coefficient intervals at 0 (an injection never lowers a voltage in a "
        "radial feeder; an interval entirely below 0 is read as [0, |K| + dK], no lever, "
        "counted)",
    )
    nominal_floor: bool = _key(
        True,
        "robust: the nominal (non-robust) prediction must meet the limits too; the "
        "controller minimises its violation plus the worst case's, so it acts where no "
        "action provably helps, and a move only the nominal estimate supports must pay for "
        "its worst case (docs/control.md)",
    )
    margin: Literal["learned", "none"] = _key(
        "learned", "tighten the limits by a margin learned from recent voltage changes"
    )
    margin_quantile: float = _key(
        0.995, "quantile of one-period voltage changes", lo=0, hi=1, lo_open=True, hi_open=True
    )
    margin_window_s: int = _key(3600, "history the margin is learned from", lo=1, unit="s")
    margin_max_pu: float = _key(0.01, "largest margin", lo=0, unit="pu")
    capability: Literal["cone", "polygon"] = _key(
        "cone", "converter capability p^2 + q^2 <= s^2: exact cone or inner polygon"
    )
    polygon_sides: int = _key(16, "sides of the polygon for 'polygon'", lo=4, hi=1024)
    slack_penalty: float = _key(
        1e6, "weight of the voltage slack in the objective", lo=0, lo_open=True, unit="1/pu"
    )
    local: LocalControlSettings = _key(LocalControlSettings(), "IEEE 1547 local curves")
    sensor_margin_pu: float = _key(
        0.001,
        "tighten both limits by this allowance for the voltage transducers' ratio error "
        "(the loop holds the measured voltage at the limit; chosen on the tuning days, "
        "docs/control.md)",
        lo=0,
        hi=0.1,
        hi_open=True,
        unit="pu",
    )
    probe_share: float = _key(
        DEFAULTS.probe_share,
        "share of the cycles in which each controllable plant is probed, drawn per plant: "
        "its P setpoint lowered by probe_depth of its forecast MPP for one period, so that "
        "plants the controller holds still or moves together stay identifiable (0 = off)",
        lo=0,
        hi=0.5,
        tuned=True,
    )
    probe_depth: float = _key(
        DEFAULTS.probe_depth,
        "how far a probe lowers the plant's P setpoint, as a share of its forecast MPP",
        lo=0,
        hi=0.5,
        lo_open=True,
        tuned=True,
    )
    probe_q_depth: float = _key(
        DEFAULTS.probe_q_depth,
        "reactive probes (four-quadrant plants; 0 = off): in probe_share of the cycles, drawn "
        "apart from the P probes, the plant's Q setpoint moved towards absorption by this "
        "share of its reactive capability for one period (docs/control.md)",
        lo=0,
        hi=1,
        tuned=True,
    )
    mpp_forecast: Literal["persistence", "clearsky"] = _key(
        "persistence",
        "the MPP the controller caps at: smart persistence of the measured GHI over the "
        "period, or its clear-sky bound (an upper forecast a cloud edge cannot exceed)",
    )
    trigger: TriggerScenarioSettings = _key(
        TriggerScenarioSettings(), "event-triggered cycles between the regular ones"
    )
    safety_net: SafetyNetSettings = _key(
        SafetyNetSettings(), "local curves under the central setpoints"
    )


@dataclass(frozen=True, kw_only=True)
class EstimationSettings:
    """``[estimation]``: the coefficient estimator (LS seed, RLS-F or RLS-SF, or
    bias-compensated least squares)."""

    method: Literal["sf", "f", "bc"] = _key(
        doc="'sf': RLS with selective forgetting; 'f': RLS with a forgetting factor; 'bc': "
        "bias-compensated least squares (errors in variables, the sensor noise estimated "
        "from the data; the deadband, prewhiten, decouple and drift keys do not apply, the "
        "bias_compensation_* keys do)"
    )
    forgetting: float = _key(
        DEFAULTS.forgetting, "forgetting factor mu of RLS-F", lo=0, hi=1, lo_open=True, tuned=True
    )
    tau_min: float = _key(
        DEFAULTS.tau_min, "lower eigenvalue bound of RLS-SF", lo=0, lo_open=True, tuned=True
    )
    tau_max: float = _key(
        DEFAULTS.tau_max,
        "upper eigenvalue bound of RLS-SF (scaled features; bounds the interval growth "
        "without excitation)",
        lo=0,
        lo_open=True,
        tuned=True,
    )
    slack_regressor: bool = _key(True, "use the slack voltage change as one more regressor")
    regularization: float = _key(
        DEFAULTS.regularization, "ridge term lambda of the LS seed", lo=0, tuned=True
    )
    deadband_rel: float = _key(
        DEFAULTS.deadband_rel,
        "noise deadband: a 1-s change of P or Q below deadband_kw + deadband_rel*|P| is set "
        "to 0 before regression (about 3 sigma of the class 0.2/0.5 PMU power noise; 0 = off)",
        lo=0,
        hi=0.1,
        tuned=True,
    )
    deadband_kw: float = _key(
        DEFAULTS.deadband_kw, "absolute part of the noise deadband", lo=0, unit="kW", tuned=True
    )
    decouple: bool = _key(
        DEFAULTS.decouple,
        "regress on P, Q divided by their bus's measured voltage: removes the voltage "
        "transducer noise they share with the output (errors in variables)",
        tuned=True,
    )
    bridge_control_samples: bool = _key(
        DEFAULTS.bridge_control_samples,
        "leave the sample each control decision used out of the difference chain "
        "(closed-loop identification)",
        tuned=True,
    )
    prewhiten: bool = _key(
        DEFAULTS.prewhiten,
        "whiten the MA(1) residuals of first differences before the estimator",
        tuned=True,
    )
    ma1_intervals: bool = _key(
        DEFAULTS.ma1_intervals,
        "without prewhiten: intervals exact under the MA(1) residuals of first differences "
        "(lag-1 correlation from the seed)",
        tuned=True,
    )
    drift: float = _key(
        DEFAULTS.drift,
        "random-walk allowance of the coefficients in their intervals, as a share of the "
        "forgetting (0: sensor noise only; 1: the forgetting's own covariance P)",
        lo=0,
        hi=1,
        tuned=True,
    )
    model_error: float = _key(
        DEFAULTS.model_error,
        "methods 'sf' and 'f': relative error of the linear model itself, added to every "
        "interval in quadrature (0 = the noise model alone; 'bc' has its own key)",
        lo=0,
        hi=1,
        hi_open=True,
        tuned=True,
    )
    bias_compensation_forgetting: float = _key(
        DEFAULTS.bias_compensation_forgetting,
        "method 'bc': weight decay per 1-s row (memory 1/(1 - mu))",
        lo=0,
        hi=1,
        lo_open=True,
        tuned=True,
    )
    bias_compensation_theta: float = _key(
        DEFAULTS.bias_compensation_theta,
        "method 'bc': MA(1) coefficient of its prewhitening filter",
        lo=-0.99,
        hi=0.99,
        tuned=True,
    )
    bias_compensation_max_noise_share: float = _key(
        DEFAULTS.bias_compensation_max_noise_share,
        "method 'bc': largest share of a direction's energy removed as sensor noise",
        lo=0,
        hi=1,
        hi_open=True,
        tuned=True,
    )
    bias_compensation_drift: float = _key(
        DEFAULTS.bias_compensation_drift,
        "method 'bc': share of the forgetting's covariance in the intervals",
        lo=0,
        hi=1,
        tuned=True,
    )
    bias_compensation_model_error: float = _key(
        DEFAULTS.bias_compensation_model_error,
        "method 'bc': relative error of the linear model itself, added to every interval in "
        "quadrature (tangent against the secants the rows measure; 0 = sensor noise only)",
        lo=0,
        hi=1,
        hi_open=True,
        tuned=True,
    )
    bias_compensation_jackknife_blocks: int = _key(
        DEFAULTS.bias_compensation_jackknife_blocks,
        "method 'bc': every interval at least the delete-one-group jackknife's over this "
        "many 20-min blocks and the older rows (0 = off)",
        lo=0,
        hi=64,
        tuned=True,
    )
    seed_probe_share: float = _key(
        0.05,
        "previous day (LS seed): each controllable plant's cap is lowered by this share of "
        "its MPP in random periods, so that the seed sees the plants move (0 = no probing)",
        lo=0,
        hi=0.5,
    )
    seed_probe_q_depth: float = _key(
        DEFAULTS.seed_probe_q_depth,
        "previous day (LS seed): in random periods, drawn apart from the P probes, each "
        "four-quadrant plant absorbs this share of its reactive capability at its P, so that "
        "the seed sees its Q move (0 = Q stays 0)",
        lo=0,
        hi=1,
        tuned=True,
    )


@dataclass(frozen=True, kw_only=True)
class InputSettings:
    """``[inputs]``: series read from files instead of generated ('' = generate).

    Paths are relative to the scenario file. CSV or Parquet with a ``timestamp`` column
    (ISO 8601; naive = UTC) or a datetime index; resampled to 1 s. Each file must cover the
    simulated window of the day and of the previous day.
    """

    weather: str = _key("", "columns ghi [W/m2], temp_air [°C], optional wind_speed [m/s]")
    injections: str = _key(
        "", "columns p_kw.<bus>, q_kvar.<bus> (generator sign); replace the generated buses"
    )
    slack: str = _key("", "column vm_pu (slack voltage magnitude)")


@dataclass(frozen=True, kw_only=True)
class Scenario:
    """A complete, validated scenario. Build one with :func:`voltsense.scenario.load_scenario`.

    Every key has a value (defaults filled in); :meth:`to_toml` writes them all.
    """

    name: str = _key("scenario", "short name of the scenario")
    description: str = _key("", "one line on what the scenario is")
    seed: int = _key(doc="root seed of every random stream of the scenario", lo=0)
    grid: GridSettings = _key(doc="the network")
    site: SiteSettings = _key(SiteSettings(), "the site")
    time: TimeSettings = _key(doc="the day")
    weather: WeatherSettings = _key(doc="weather")
    slack: SlackSettings = _key(doc="slack voltage")
    pv: tuple[PVPlantSettings, ...] = _key((), "PV plants")
    load: tuple[LoadSettings, ...] = _key((), "uncontrollable loads")
    prosumer: tuple[ProsumerSettings, ...] = _key((), "uncontrollable prosumers (batteries)")
    measurement: MeasurementSettings = _key(MeasurementSettings(), "sensors")
    control: ControlSettings = _key(doc="control")
    estimation: EstimationSettings = _key(doc="estimation")
    inputs: InputSettings = _key(InputSettings(), "series read from files")
    source: str = field(default="<dict>", compare=False, repr=False, metadata={"internal": True})
    base_dir: str = field(default=".", compare=False, repr=False, metadata={"internal": True})
    #: Names of the [[pv]] plants made from the net's sgens (``grid.sgens = "pv"``).
    network_plants: tuple[str, ...] = field(
        default=(), compare=False, repr=False, metadata={"internal": True}
    )

    # -- convenience ----------------------------------------------------------------------

    @property
    def bus_names(self) -> tuple[str, ...]:
        """Bus names of the scenario's network, the slack first."""
        if self.grid.network in NETWORK_BUSES:
            return NETWORK_BUSES[self.grid.network]
        from voltsense.grid.catalog import load_network

        return load_network(self.grid.network, self.base_dir).bus_names

    @property
    def slack_bus(self) -> str:
        """Name of the slack bus."""
        return self.bus_names[0]

    @property
    def controllable_pv(self) -> tuple[PVPlantSettings, ...]:
        """The plants the controller steers, in scenario order."""
        return tuple(p for p in self.pv if p.controllable)

    def to_dict(self) -> dict[str, Any]:
        """Every key with its value, as plain TOML-ready Python values."""
        from voltsense.scenario.schema import to_plain

        return to_plain(self)

    def to_toml(self, *, comments: bool = True, follow_tuned: bool = False) -> str:
        """The complete scenario as TOML (every key, defaults filled in).

        Parameters
        ----------
        comments : bool
            Write each key's unit and meaning as a comment.
        follow_tuned : bool
            Write a key whose value is its tuned default (the estimator's and the probing
            defaults, :data:`voltsense.estimation.defaults.DEFAULTS`) commented out, so that
            the file follows the software's default (``scenario new``).
        """
        from voltsense.scenario.toml_writer import write_toml

        return write_toml(self, comments=comments, follow_tuned=follow_tuned)

    def with_overrides(self, overrides: Sequence[str]) -> Scenario:
        """A copy with ``KEY=VALUE`` overrides applied and validated again."""
        from voltsense.scenario.validate import parse_scenario

        data = self.to_dict()
        if self.network_plants:
            # made from the net's sgens: made again (or not) from the overridden [grid]
            data["pv"] = [p for p in data.get("pv", []) if p["name"] not in self.network_plants]
        return parse_scenario(data, overrides=overrides, source=self.source, base_dir=self.base_dir)

    def resolve_input(self, path: str) -> Path:
        """An ``[inputs]`` path resolved against the scenario file's directory."""
        p = Path(path).expanduser()
        return p if p.is_absolute() else Path(self.base_dir) / p
