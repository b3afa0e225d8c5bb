"""The site file: which PMUs and inverters a live run talks to, and how.

A site file is TOML (example: ``examples/site-loopback.toml``)::

    scenario = "desl-2022-07-18"     # optional, for `emulate` only: built-in scenario
                                     # name, or a scenario file (relative to the site file)
    [set]                            # scenario overrides, like --set KEY=VALUE (`run`
    control.period_s = 30            #   takes its control.* and estimation.* keys)

    [control]                        # what `run` controls to: the scenario's [control]
    v_min_pu = 0.96                  #   keys, ranges and defaults (v_min_pu, v_max_pu,
    v_max_pu = 1.04                  #   period_s, window_s required)
    period_s = 30
    window_s = 300
    [estimation]                     # optional: the scenario's [estimation] keys
    [location]                       # where the PV plants are (their sun; `run` needs
    latitude = 46.518                #   latitude and longitude [°], altitude [m])
    longitude = 6.565
    [forecast]
    mpp_source = "pv_model"          # the only one: the plants' PV model
    [measurement]
    reporting = "average"            # or "decimate": one row per second from the reports

    [network]
    allow_non_loopback = false       # default: every host must be a loopback address

    [log]
    path = "run.sqlite"              # relative to the site file
    synchronous = "full"             # or "normal"

    [security]
    key_env = "VOLTSENSE_SETPOINT_KEY"   # or: key = "<hex, >= 32 digits>"

    [actuation]                      # all optional (defaults shown)
    sender_id = 1
    ack = true
    timeout_s = 0.5
    retries = 2
    validity_s = 90.0
    max_age_s = 5.0
    max_future_s = 1.0

    [limits]                         # plausibility bounds, all optional (defaults shown)
    vm_min_pu = 0.5                  # a PMU report with a |V| outside [min, max] of its
    vm_max_pu = 1.5                  #   bus's base voltage is rejected (implausible)
    current_max_a = 5000.0           # ... or a current magnitude above this [A]
    freq_dev_max_hz = 5.0            # ... or a frequency this far from nominal [Hz]
    max_step_pu = 0.05               # a bus voltage that jumps more than this in a second
                                     #   (relative to the slack) is held out of the window
    step_reanchor_s = 10             #   unless the new level persists this long [s]
    max_coefficient = 0.1            # an estimate beyond [pu/kW, pu/kvar], or a half-width
                                     #   that one cycle grew tenfold past it,
                                     #   is refused: the estimator is rolled back

    [safety_net]                     # the curves run writes to each SunSpec inverter; all
    enabled = true                   #   optional: a key not given takes the scenario's
    offset_pu = 0.0005               #   [control.safety_net] value (defaults shown)
    width_pu = 0.004
    volt_var = true
    q_share = 0.44

    [[pmu]]
    name = "PMU-B01"                 # optional, default "PMU-<bus>"
    bus = "B01"
    host = "127.0.0.1"               # optional, default 127.0.0.1
    port = 27001
    idcode = 1
    rate = 10                        # frames per second, optional, default 10
    # what each stream carries (``record`` and ``run`` need them; the first [[pmu]] is the
    # reference bus):
    base_kv = 0.4                    # line-to-line base voltage of its buses [kV]
    voltage_buses = ["B01"]          # its voltage phasors V_<bus>, its own bus first
    current_buses = []               # its current phasors I_<bus> (injection buses)

    [[inverter]]
    name = "INV-PV1"                 # optional, default the plant name
    plant = "PV1"                    # a controllable PV plant of the scenario
    bus = "B11"
    protocol = "udp"                 # "udp" or "sunspec"
    host = "127.0.0.1"
    port = 27101
    # unit_id = 1                    # sunspec only (1..247, default 1)
    s_kva = 21.0                     # `run`: the plant, as a scenario's [[pv]]: rating
    kwp = 20.0                       #   [kVA], DC nameplate [kW], P only or four-quadrant,
    q_control = false                #   pf_min, surface_tilt, surface_azimuth, gamma_pdc,
                                     #   eta_inv_nom, losses_pct, temperature_model
    # shared_bus = false             # true: a load or another generator shares the bus, so
                                     #   its Q stays a regressor when the inverter is P only,
                                     #   and the controller starts from the plant's setpoint
                                     #   (not the bus's measured P, Q: docs/control.md)

:func:`load_site` checks everything and raises one :class:`~voltsense.errors.ConfigError`
listing every problem with its file, key and the allowed values. Loopback by default:
unless ``[network] allow_non_loopback = true``, a host that is not ``127.0.0.0/8``,
``::1`` or ``localhost`` is an error, so neither ``emulate`` (which listens on these
addresses) nor ``run`` leaves the machine by accident.
"""

from __future__ import annotations

import dataclasses
import math
import os
import re
import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from datetime import date, datetime, time
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

import tomli_w

from voltsense.actuation.base import is_loopback_host
from voltsense.actuation.messages import MIN_KEY_BYTES, PLANT_NAME_BYTES
from voltsense.errors import ConfigError

if TYPE_CHECKING:
    from voltsense.scenario.config import SafetyNetSettings

__all__ = [
    "PMU_RATES",
    "ActuationSettings",
    "InverterEndpoint",
    "Limits",
    "PmuEndpoint",
    "SiteConfig",
    "check_site_against",
    "load_site",
    "parse_site",
]

Protocol = Literal["udp", "sunspec"]
PROTOCOLS: tuple[str, ...] = ("udp", "sunspec")
#: Reporting rates [frames/s] accepted for a PMU (C37.118.1 rates for 50 and 60 Hz
#: systems, plus 1, 2, 5 frames/s).
PMU_RATES: tuple[int, ...] = (1, 2, 5, 10, 12, 15, 20, 25, 30, 50, 60, 100, 120)

_TOP_KEYS = (
    "scenario",
    "set",
    "network",
    "log",
    "security",
    "actuation",
    "limits",
    "safety_net",
    "pmu",
    "inverter",
    "location",
    "control",
    "estimation",
    "forecast",
    "measurement",
)
#: Tables ``run`` reads through the scenario schema (:mod:`voltsense.live.setup`), so that
#: their keys, ranges and defaults are the scenario's: ``[control]`` and ``[estimation]``
#: (as in a scenario), ``[location]`` (the scenario's ``[site]``).
MODEL_TABLES: tuple[str, ...] = ("location", "control", "estimation")
#: Keys of an ``[[inverter]]`` that describe its PV plant (the scenario's ``[[pv]]`` keys).
PLANT_KEYS: tuple[str, ...] = (
    "s_kva",
    "q_control",
    "pf_min",
    "kwp",
    "surface_tilt",
    "surface_azimuth",
    "gamma_pdc",
    "eta_inv_nom",
    "losses_pct",
    "temperature_model",
)
MPP_SOURCES: tuple[str, ...] = ("pv_model",)
REPORTINGS: tuple[str, ...] = ("average", "decimate")
_PMU_KEYS = (
    "name",
    "bus",
    "host",
    "port",
    "idcode",
    "rate",
    "base_kv",
    "voltage_buses",
    "current_buses",
)
_INVERTER_KEYS = (
    "name",
    "plant",
    "bus",
    "protocol",
    "host",
    "port",
    "unit_id",
    "shared_bus",
    *PLANT_KEYS,
)
_NAME_RE = re.compile(r"^[A-Za-z0-9_.:-]{1,32}$")
_DEFAULT_SCENARIO = "desl-2022-07-18"


@dataclass(frozen=True, slots=True)
class PmuEndpoint:
    """One ``[[pmu]]`` entry: a C37.118.2 PMU on TCP."""

    name: str
    bus: str
    host: str
    port: int
    idcode: int
    rate: int
    base_kv: float | None = None
    voltage_buses: tuple[str, ...] | None = None
    current_buses: tuple[str, ...] | None = None


@dataclass(frozen=True, slots=True)
class InverterEndpoint:
    """One ``[[inverter]]`` entry: a plant's inverter on UDP setpoints or SunSpec Modbus."""

    name: str
    plant: str
    bus: str
    protocol: Protocol
    host: str
    port: int
    unit_id: int | None = None
    plant_keys: tuple[tuple[str, Any], ...] = ()
    """The plant's keys of the entry (``s_kva``, ``q_control``, ``pf_min``, ``kwp``, ...),
    checked by ``run`` against the scenario's ``[[pv]]`` schema."""
    shared_bus: bool = False
    """Something else on the bus moves its Q (a load, another generator): the bus's Q is a
    regressor even when the inverter is P only (leaving it out biases the plant's Kp)."""


@dataclass(frozen=True, slots=True)
class ActuationSettings:
    """The ``[actuation]`` table (see :class:`voltsense.actuation.udp.UdpSetpointSender`)."""

    sender_id: int = 1
    ack: bool = True
    timeout_s: float = 0.5
    retries: int = 2
    validity_s: float = 90.0
    max_age_s: float = 5.0
    max_future_s: float = 1.0


@dataclass(frozen=True, slots=True)
class Limits:
    """The ``[limits]`` table: physical plausibility bounds applied by ``run``.

    Attributes
    ----------
    vm_min_pu, vm_max_pu : float
        Bounds of a voltage phasor's magnitude, per unit of its bus's phase base voltage.
    current_max_a : float
        Largest plausible current magnitude [A].
    freq_dev_max_hz : float
        Largest plausible distance of FREQ from the nominal frequency [Hz].
    max_step_pu : float
        Largest plausible one-second change of a bus voltage relative to the slack's [pu].
    step_reanchor_s : int
        A new level that persists this long is accepted after all [s].
    max_coefficient : float
        Largest plausible sensitivity coefficient or half-width [pu/kW, pu/kvar].
    """

    vm_min_pu: float = 0.5
    vm_max_pu: float = 1.5
    current_max_a: float = 5000.0
    freq_dev_max_hz: float = 5.0
    max_step_pu: float = 0.05
    step_reanchor_s: int = 10
    max_coefficient: float = 0.1


@dataclass(frozen=True)
class SiteConfig:
    """A validated site file.

    Attributes
    ----------
    source : str
        The file it came from.
    scenario : str
        Built-in scenario name or resolved scenario file path, for ``load_scenario``.
    overrides : dict
        ``[set]`` as flat dotted keys; :attr:`override_items` gives ``KEY=VALUE`` texts.
    pmus, inverters : tuple
        The endpoints, in file order.
    log_path : pathlib.Path
        The run log (resolved against the site file's directory).
    log_synchronous : {"full", "normal"}
        SQLite ``synchronous`` for the log.
    allow_non_loopback : bool
        Whether hosts other than loopback are allowed.
    actuation : ActuationSettings
        Setpoint delivery settings.
    limits : Limits
        Plausibility bounds of measurements and estimates.
    key : bytes or None
        The shared setpoint key (not shown in ``repr``); ``None`` when no inverter uses UDP
        and no key is configured.
    safety_net : dict
        The ``[safety_net]`` keys the file gives, validated against the scenario schema's
        ``[control.safety_net]`` (:meth:`safety_net_settings` fills in the rest).
    has_scenario : bool
        Whether the file names a ``scenario`` (only ``emulate`` reads it).
    tables : dict
        ``[location]``, ``[control]``, ``[estimation]`` as given (``run`` checks them with
        the scenario schema, :func:`voltsense.live.setup.live_setup`).
    mpp_source : {"pv_model"}
        ``[forecast] mpp_source``: where the plants' maximum power comes from.
    reporting : {"average", "decimate"}
        ``[measurement] reporting``: one row per second from the mean of the reports, or
        the report at the top of the second.
    """

    source: str
    scenario: str
    overrides: dict[str, Any]
    pmus: tuple[PmuEndpoint, ...]
    inverters: tuple[InverterEndpoint, ...]
    log_path: Path
    log_synchronous: Literal["full", "normal"] = "full"
    allow_non_loopback: bool = False
    actuation: ActuationSettings = field(default_factory=ActuationSettings)
    key: bytes | None = field(default=None, repr=False)
    limits: Limits = field(default_factory=Limits)
    safety_net: dict[str, Any] = field(default_factory=dict)
    has_scenario: bool = False
    tables: dict[str, dict[str, Any]] = field(default_factory=dict)
    mpp_source: str = "pv_model"
    reporting: Literal["average", "decimate"] = "average"

    def safety_net_settings(self, scenario: SafetyNetSettings | None = None) -> SafetyNetSettings:
        """The curves to write: ``[safety_net]`` over the scenario's ``[control.safety_net]``
        (``None``: over its defaults), one place for the defaults."""
        from voltsense.scenario.config import SafetyNetSettings

        return dataclasses.replace(scenario or SafetyNetSettings(), **self.safety_net)

    @property
    def override_items(self) -> tuple[str, ...]:
        """``[set]`` as ``KEY=VALUE`` texts (TOML literals), for scenario overrides."""
        return tuple(f"{k}={_toml_literal(v)}" for k, v in self.overrides.items())

    @property
    def sequence_path(self) -> Path:
        """Where the UDP sender persists its sequence high-water mark (next to the log)."""
        return self.log_path.with_name(self.log_path.name + ".seq")

    def inverter(self, plant: str) -> InverterEndpoint:
        """The inverter entry of ``plant``.

        Raises
        ------
        ConfigError
            If no ``[[inverter]]`` serves ``plant``.
        """
        for inv in self.inverters:
            if inv.plant == plant:
                return inv
        raise ConfigError(
            f"inverter: no [[inverter]] for plant {plant!r}; allowed: "
            + ", ".join(inv.plant for inv in self.inverters),
            source=self.source,
        )


def _toml_literal(value: Any) -> str:
    return tomli_w.dumps({"v": value}).split("=", 1)[1].strip()


class _Problems:
    """Collects problems as ``key: message``."""

    def __init__(self) -> None:
        self.items: list[str] = []

    def add(self, key: str, message: str) -> None:
        self.items.append(f"{key}: {message}")

    def unknown(self, where: str, table: Mapping[str, Any], allowed: Sequence[str]) -> None:
        for name in table:
            if name not in allowed:
                key = f"{where}.{name}" if where else name
                self.add(key, f"unknown key; allowed: {', '.join(allowed)}")


def _int(p: _Problems, key: str, value: Any, lo: int, hi: int) -> int | None:
    if isinstance(value, bool) or not isinstance(value, int):
        p.add(key, f"{value!r} is not an integer; allowed: integer {lo}..{hi}")
        return None
    if not lo <= value <= hi:
        p.add(key, f"{value} is out of range; allowed: integer {lo}..{hi}")
        return None
    return value


def _float(p: _Problems, key: str, value: Any, *, lo: float, strict: bool = True) -> float | None:
    if isinstance(value, bool) or not isinstance(value, int | float):
        p.add(key, f"{value!r} is not a number; allowed: a number {'>' if strict else '>='} {lo}")
        return None
    if (value <= lo) if strict else (value < lo):
        p.add(key, f"{value} is out of range; allowed: a number {'>' if strict else '>='} {lo}")
        return None
    return float(value)


def _bool(p: _Problems, key: str, value: Any) -> bool | None:
    if not isinstance(value, bool):
        p.add(key, f"{value!r} is not allowed; allowed: true, false")
        return None
    return value


def _str(
    p: _Problems, key: str, value: Any, *, pattern: re.Pattern[str] | None = None
) -> str | None:
    if not isinstance(value, str) or not value:
        p.add(key, f"{value!r} is not allowed; allowed: a non-empty string")
        return None
    if pattern is not None and not pattern.match(value):
        p.add(key, f"{value!r} is not allowed; allowed: 1-32 characters A-Z a-z 0-9 _ . : -")
        return None
    return value


def _host(p: _Problems, key: str, value: Any, allow_non_loopback: bool) -> str | None:
    host = _str(p, key, value)
    if host is None:
        return None
    if not allow_non_loopback and not is_loopback_host(host):
        p.add(
            key,
            f"{host!r} is not a loopback address; allowed: 127.0.0.1 (127.0.0.0/8), ::1, "
            "localhost, or any host with [network] allow_non_loopback = true",
        )
        return None
    return host


def _table(p: _Problems, key: str, value: Any) -> dict[str, Any]:
    if value is None:
        return {}
    if not isinstance(value, dict):
        p.add(key, f"expected a table [{key}], got {type(value).__name__}")
        return {}
    return value


def _flatten(p: _Problems, prefix: str, table: Mapping[str, Any], out: dict[str, Any]) -> None:
    for name, value in table.items():
        key = f"{prefix}.{name}" if prefix else name
        if isinstance(value, dict):
            _flatten(p, key, value, out)
        elif isinstance(value, str | int | float | bool | date | datetime | time) or (
            isinstance(value, list) and all(not isinstance(v, dict | list) for v in value)
        ):
            out[key] = value
        else:
            p.add(f"set.{key}", "allowed: a scalar or a list of scalars")


def _key(
    p: _Problems, table: Mapping[str, Any], environ: Mapping[str, str], needed: bool
) -> bytes | None:
    has_key, has_env = "key" in table, "key_env" in table
    if has_key and has_env:
        p.add("security", "give either key or key_env, not both")
        return None
    if not has_key and not has_env:
        if needed:
            p.add(
                "security",
                "an inverter uses protocol 'udp', so a shared key is needed: set "
                '[security] key = "<hex>" or key_env = "<environment variable>"',
            )
        return None
    if has_env:
        var = _str(p, "security.key_env", table["key_env"])
        if var is None:
            return None
        text = environ.get(var)
        if text is None:
            p.add("security.key_env", f"environment variable {var} is not set")
            return None
        where = f"environment variable {var}"
    else:
        text = table["key"]
        where = "security.key"
        if not isinstance(text, str):
            p.add(where, f"{type(text).__name__} is not allowed; allowed: a hex string")
            return None
    text = text.strip()
    try:
        key = bytes.fromhex(text)
    except ValueError:
        p.add(where, "is not hexadecimal; allowed: an even number of hex digits")
        return None
    if len(key) < MIN_KEY_BYTES:
        p.add(
            where,
            f"{len(key)} bytes is too short; allowed: at least {MIN_KEY_BYTES} bytes "
            f"({2 * MIN_KEY_BYTES} hex digits)",
        )
        return None
    return key


def parse_site(
    data: Mapping[str, Any],
    *,
    source: str = "<site>",
    base_dir: str | os.PathLike[str] = ".",
    environ: Mapping[str, str] | None = None,
) -> SiteConfig:
    """Validate a parsed site table (see the module docstring for the keys).

    Parameters
    ----------
    data : mapping
        The TOML document as a dict.
    source : str
        Named in error messages.
    base_dir : path-like
        Directory that relative paths (scenario file, log) are resolved against.
    environ : mapping, optional
        Environment for ``key_env`` (default :data:`os.environ`).

    Raises
    ------
    ConfigError
        With every problem found.
    """
    env = os.environ if environ is None else environ
    base = Path(base_dir)
    p = _Problems()
    p.unknown("", data, _TOP_KEYS)

    # scenario and overrides
    # Only emulate (and, until issue 10 is complete, run) reads the scenario: without the
    # key the default name is kept unchecked, so that model-less commands (record) do not
    # import the scenario package.
    scenario = _DEFAULT_SCENARIO
    has_scenario = "scenario" in data
    if "scenario" in data:
        name = _str(p, "scenario", data["scenario"])
        if name is not None:
            scenario = _resolve_scenario(p, name, base)
    overrides: dict[str, Any] = {}
    _flatten(p, "", _table(p, "set", data.get("set")), overrides)

    network = _table(p, "network", data.get("network"))
    p.unknown("network", network, ("allow_non_loopback",))
    allow = False
    if "allow_non_loopback" in network:
        allow = bool(_bool(p, "network.allow_non_loopback", network["allow_non_loopback"]))

    log = _table(p, "log", data.get("log"))
    p.unknown("log", log, ("path", "synchronous"))
    log_path = base / "voltsense-run.sqlite"
    if "path" in log:
        text = _str(p, "log.path", log["path"])
        if text is not None:
            path = Path(text).expanduser()
            log_path = (path if path.is_absolute() else base / path).resolve()
    synchronous: Literal["full", "normal"] = "full"
    if "synchronous" in log:
        if log["synchronous"] in ("full", "normal"):
            synchronous = log["synchronous"]
        else:
            p.add(
                "log.synchronous",
                f"{log['synchronous']!r} is not allowed; allowed: 'full', 'normal'",
            )

    tables = {name: _table(p, name, data.get(name)) for name in MODEL_TABLES}
    forecast = _table(p, "forecast", data.get("forecast"))
    p.unknown("forecast", forecast, ("mpp_source",))
    mpp_source = forecast.get("mpp_source", "pv_model")
    if mpp_source not in MPP_SOURCES:
        p.add(
            "forecast.mpp_source",
            f"{mpp_source!r} is not allowed; allowed: {', '.join(map(repr, MPP_SOURCES))} "
            "(no inverter protocol of this release reports its available power)",
        )
    measurement = _table(p, "measurement", data.get("measurement"))
    p.unknown("measurement", measurement, ("reporting",))
    reporting = measurement.get("reporting", "average")
    if reporting not in REPORTINGS:
        p.add(
            "measurement.reporting",
            f"{reporting!r} is not allowed; allowed: {', '.join(map(repr, REPORTINGS))}",
        )
        reporting = "average"

    actuation = _actuation(p, _table(p, "actuation", data.get("actuation")))
    limits = _limits(p, _table(p, "limits", data.get("limits")))
    safety_net = _safety_net(p, data.get("safety_net"))
    pmus = _pmus(p, data.get("pmu"), allow)
    inverters = _inverters(p, data.get("inverter"), allow)
    _endpoint_clashes(p, pmus, inverters)

    security = _table(p, "security", data.get("security"))
    p.unknown("security", security, ("key", "key_env"))
    needs_key = any(inv.protocol == "udp" for inv in inverters)
    key = _key(p, security, env, needs_key)

    if p.items:
        raise ConfigError(p.items, source=source)
    return SiteConfig(
        source=source,
        scenario=scenario,
        overrides=overrides,
        pmus=tuple(pmus),
        inverters=tuple(inverters),
        log_path=log_path,
        log_synchronous=synchronous,
        allow_non_loopback=allow,
        actuation=actuation,
        key=key,
        limits=limits,
        safety_net=safety_net,
        has_scenario=has_scenario,
        tables=tables,
        mpp_source=str(mpp_source),
        reporting=reporting,
    )


def _safety_net(p: _Problems, value: Any) -> dict[str, Any]:
    """``[safety_net]``: the keys given, checked by the scenario schema of
    ``[control.safety_net]`` (names the key and its allowed values)."""
    if value is None:
        return {}  # the scenario package is imported only for a site that has the table
    table = _table(p, "safety_net", value)
    from voltsense.scenario.config import SafetyNetSettings
    from voltsense.scenario.schema import parse_table

    problems: list[str] = []
    parsed = parse_table(SafetyNetSettings, table, "safety_net.", problems, set())
    for problem in problems:
        key, _, message = problem.partition(": ")
        p.add(key, message.replace("allowed in [safety_net]", "allowed"))
    known = {f.name for f in dataclasses.fields(SafetyNetSettings)}
    return {k: getattr(parsed, k) for k in table if k in known} if not problems else {}


def _resolve_scenario(p: _Problems, scenario: str, base: Path) -> str:
    try:
        from voltsense.scenario.loader import BUILTIN_SCENARIOS
    except ImportError:  # pragma: no cover - the scenario package is part of voltsense
        builtin: tuple[str, ...] = (_DEFAULT_SCENARIO,)
    else:
        builtin = tuple(BUILTIN_SCENARIOS)
    if scenario in builtin:
        return scenario
    path = Path(scenario).expanduser()
    path = path if path.is_absolute() else base / path
    if not path.is_file():
        p.add(
            "scenario",
            f"{scenario!r} is neither a built-in scenario ({', '.join(builtin)}) nor a file "
            f"(looked for {path})",
        )
        return scenario
    return str(path)


def _actuation(p: _Problems, table: Mapping[str, Any]) -> ActuationSettings:
    defaults = ActuationSettings()
    names = ("sender_id", "ack", "timeout_s", "retries", "validity_s", "max_age_s", "max_future_s")
    p.unknown("actuation", table, names)
    values: dict[str, Any] = {}
    checks = {
        "sender_id": lambda k, v: _int(p, k, v, 0, 2**32 - 1),
        "ack": lambda k, v: _bool(p, k, v),
        "timeout_s": lambda k, v: _float(p, k, v, lo=0.0),
        "retries": lambda k, v: _int(p, k, v, 0, 100),
        "validity_s": lambda k, v: _float(p, k, v, lo=0.0),
        "max_age_s": lambda k, v: _float(p, k, v, lo=0.0),
        "max_future_s": lambda k, v: _float(p, k, v, lo=0.0, strict=False),
    }
    for name in names:
        if name in table:
            value = checks[name](f"actuation.{name}", table[name])
            if value is not None:
                values[name] = value
    return ActuationSettings(**{**{n: getattr(defaults, n) for n in names}, **values})


def _limits(p: _Problems, table: Mapping[str, Any]) -> Limits:
    defaults = Limits()
    names = tuple(Limits.__dataclass_fields__)
    p.unknown("limits", table, names)
    values: dict[str, Any] = {}
    for name in names:
        if name not in table:
            continue
        key = f"limits.{name}"
        value = (
            _int(p, key, table[name], 1, 3600)
            if name == "step_reanchor_s"
            else _float(p, key, table[name], lo=0.0)
        )
        if value is not None and not math.isfinite(value):
            p.add(key, f"{value} is not allowed; allowed: a finite number > 0")
            value = None
        if value is not None:
            values[name] = value
    limits = Limits(**{**{n: getattr(defaults, n) for n in names}, **values})
    if not limits.vm_min_pu < 1.0 < limits.vm_max_pu:
        p.add(
            "limits",
            f"vm_min_pu = {limits.vm_min_pu}, vm_max_pu = {limits.vm_max_pu}; allowed: "
            "vm_min_pu < 1 < vm_max_pu",
        )
    return limits


def _entries(p: _Problems, name: str, value: Any) -> list[dict[str, Any]]:
    if value is None:
        return []
    if not isinstance(value, list) or not all(isinstance(v, dict) for v in value):
        p.add(name, f"expected an array of tables [[{name}]]")
        return []
    return value


def _pmus(p: _Problems, value: Any, allow: bool) -> list[PmuEndpoint]:
    entries = _entries(p, "pmu", value)
    if not entries:
        p.add("pmu", "at least one [[pmu]] entry is required")
    out: list[PmuEndpoint] = []
    for i, e in enumerate(entries):
        where = f"pmu[{i}]"
        p.unknown(where, e, _PMU_KEYS)
        for required in ("bus", "port", "idcode"):
            if required not in e:
                p.add(f"{where}.{required}", "missing (required)")
        bus = _str(p, f"{where}.bus", e["bus"], pattern=_NAME_RE) if "bus" in e else None
        name = (
            _str(p, f"{where}.name", e["name"], pattern=_NAME_RE)
            if "name" in e
            else (f"PMU-{bus}" if bus else None)
        )
        host = _host(p, f"{where}.host", e.get("host", "127.0.0.1"), allow)
        port = _int(p, f"{where}.port", e["port"], 1, 65535) if "port" in e else None
        idcode = _int(p, f"{where}.idcode", e["idcode"], 1, 65534) if "idcode" in e else None
        rate = 10
        if "rate" in e:
            r = e["rate"]
            if isinstance(r, bool) or r not in PMU_RATES:
                p.add(
                    f"{where}.rate",
                    f"{r!r} is not allowed; allowed: {', '.join(map(str, PMU_RATES))} frames/s",
                )
            else:
                rate = int(r)
        base_kv = None
        if "base_kv" in e:
            base_kv = _float(p, f"{where}.base_kv", e["base_kv"], lo=0.0)
        v_buses = _bus_list(p, f"{where}.voltage_buses", e.get("voltage_buses"))
        i_buses = _bus_list(p, f"{where}.current_buses", e.get("current_buses"))
        if v_buses is not None and bus and (not v_buses or v_buses[0] != bus):
            p.add(f"{where}.voltage_buses", f"must start with the PMU's own bus {bus!r}")
        if (i_buses is not None) != (v_buses is not None):
            p.add(where, "give voltage_buses and current_buses together (or neither)")
        if bus and name and host and port is not None and idcode is not None:
            out.append(PmuEndpoint(name, bus, host, port, idcode, rate, base_kv, v_buses, i_buses))
    buses = [e.get("bus") for e in entries]
    names = [
        (
            i,
            e["name"]
            if "name" in e
            else None
            if buses.count(e.get("bus")) > 1
            else f"PMU-{e.get('bus')}",
        )
        for i, e in enumerate(entries)
    ]  # a defaulted name of a duplicated bus is reported as the bus duplicate only
    _duplicates(p, "pmu", names, "name")
    _duplicates(p, "pmu", [(i, e.get("idcode")) for i, e in enumerate(entries)], "idcode")
    _duplicates(p, "pmu", [(i, e.get("bus")) for i, e in enumerate(entries)], "bus")
    return out


def _bus_list(p: _Problems, key: str, value: Any) -> tuple[str, ...] | None:
    if value is None:
        return None
    if not isinstance(value, list) or not all(
        isinstance(v, str) and _NAME_RE.match(v) for v in value
    ):
        p.add(key, f"{value!r} is not allowed; allowed: a list of bus names")
        return None
    if len(set(value)) != len(value):
        p.add(key, f"{value!r} names a bus twice")
        return None
    return tuple(value)


def _inverters(p: _Problems, value: Any, allow: bool) -> list[InverterEndpoint]:
    entries = _entries(p, "inverter", value)
    out: list[InverterEndpoint] = []
    for i, e in enumerate(entries):
        where = f"inverter[{i}]"
        p.unknown(where, e, _INVERTER_KEYS)
        for required in ("plant", "bus", "protocol", "port"):
            if required not in e:
                p.add(f"{where}.{required}", "missing (required)")
        plant = _str(p, f"{where}.plant", e["plant"], pattern=_NAME_RE) if "plant" in e else None
        bus = _str(p, f"{where}.bus", e["bus"], pattern=_NAME_RE) if "bus" in e else None
        name = _str(p, f"{where}.name", e["name"], pattern=_NAME_RE) if "name" in e else plant
        protocol = e.get("protocol")
        if "protocol" in e and protocol not in PROTOCOLS:
            p.add(
                f"{where}.protocol",
                f"{protocol!r} is not allowed; allowed: {', '.join(repr(x) for x in PROTOCOLS)}",
            )
            protocol = None
        if protocol == "udp" and plant is not None and len(plant) > PLANT_NAME_BYTES:
            p.add(
                f"{where}.plant",
                f"{plant!r} is too long for a UDP setpoint; allowed: at most "
                f"{PLANT_NAME_BYTES} characters",
            )
        host = _host(p, f"{where}.host", e.get("host", "127.0.0.1"), allow)
        port = _int(p, f"{where}.port", e["port"], 1, 65535) if "port" in e else None
        unit_id: int | None = None
        if "unit_id" in e:
            if protocol == "udp":
                p.add(f"{where}.unit_id", "only applies to protocol 'sunspec'")
            else:
                unit_id = _int(p, f"{where}.unit_id", e["unit_id"], 1, 247)
        elif protocol == "sunspec":
            unit_id = 1
        shared = _bool(p, f"{where}.shared_bus", e["shared_bus"]) if "shared_bus" in e else False
        complete = plant and bus and name and host and port is not None
        if complete and (protocol == "udp" or (protocol == "sunspec" and unit_id is not None)):
            assert plant and bus and name and host and port is not None
            out.append(
                InverterEndpoint(
                    name,
                    plant,
                    bus,
                    "udp" if protocol == "udp" else "sunspec",
                    host,
                    port,
                    unit_id,
                    tuple((k, e[k]) for k in PLANT_KEYS if k in e),
                    bool(shared),
                )
            )
    _duplicates(p, "inverter", [(i, e.get("plant")) for i, e in enumerate(entries)], "plant")
    _duplicates(
        p, "inverter", [(i, e.get("name", e.get("plant"))) for i, e in enumerate(entries)], "name"
    )
    return out


def _duplicates(p: _Problems, table: str, values: Sequence[tuple[int, Any]], key: str) -> None:
    seen: dict[Any, int] = {}
    for i, v in values:
        if v is None or isinstance(v, dict | list):
            continue
        if v in seen:
            p.add(f"{table}[{i}].{key}", f"{v!r} duplicates {table}[{seen[v]}].{key}")
        else:
            seen[v] = i


def _endpoint_clashes(
    p: _Problems, pmus: Sequence[PmuEndpoint], inverters: Sequence[InverterEndpoint]
) -> None:
    """Two servers cannot listen on the same TCP (PMU, SunSpec) or UDP address."""
    tcp: dict[tuple[str, int], str] = {}
    udp: dict[tuple[str, int], str] = {}
    endpoints: list[tuple[str, str, int, str]] = [
        (f"pmu {m.name}", m.host, m.port, "tcp") for m in pmus
    ] + [
        (f"inverter {v.name}", v.host, v.port, "udp" if v.protocol == "udp" else "tcp")
        for v in inverters
    ]
    for label, host, port, transport in endpoints:
        seen = tcp if transport == "tcp" else udp
        addr = (_canonical_host(host), port)
        if addr in seen:
            p.add(label, f"{transport.upper()} {host}:{port} is also used by {seen[addr]}")
        else:
            seen[addr] = label


def _canonical_host(host: str) -> str:
    return "127.0.0.1" if host.lower() in ("localhost", "localhost.") else host


def load_site(
    path: str | os.PathLike[str], *, environ: Mapping[str, str] | None = None
) -> SiteConfig:
    """Read and validate a site file.

    Parameters
    ----------
    path : path-like
        The TOML site file.
    environ : mapping, optional
        Environment for ``[security] key_env`` (default :data:`os.environ`).

    Raises
    ------
    ConfigError
        Missing file, bad TOML (with line and column), or every validation problem.
    """
    file = Path(path)
    try:
        text = file.read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError(f"cannot read site file: {exc.strerror}", source=str(file)) from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"invalid TOML: {exc}", source=str(file)) from None
    return parse_site(data, source=str(file), base_dir=file.resolve().parent, environ=environ)


def check_site_against(
    site: SiteConfig,
    *,
    bus_names: Sequence[str],
    controllable_plants: Sequence[str],
    pmu_buses: Sequence[str] | None = None,
) -> None:
    """Cross-check a site against its scenario's network and plants.

    Parameters
    ----------
    site : SiteConfig
        The validated site.
    bus_names : sequence of str
        Buses of the scenario's network.
    controllable_plants : sequence of str
        Names of the controllable PV plants of the scenario.
    pmu_buses : sequence of str, optional
        The scenario's PMU buses; if given, the site must cover exactly these.

    Raises
    ------
    ConfigError
        Listing every bus or plant the scenario does not have and every plant without an
        inverter.
    """
    p = _Problems()
    buses = set(bus_names)
    for i, m in enumerate(site.pmus):
        if m.bus not in buses:
            p.add(
                f"pmu[{i}].bus",
                f"{m.bus!r} is not a bus of the network; allowed: {', '.join(bus_names)}",
            )
    for i, v in enumerate(site.inverters):
        if v.bus not in buses:
            p.add(
                f"inverter[{i}].bus",
                f"{v.bus!r} is not a bus of the network; allowed: {', '.join(bus_names)}",
            )
        if v.plant not in controllable_plants:
            p.add(
                f"inverter[{i}].plant",
                f"{v.plant!r} is not a controllable plant of the scenario; allowed: "
                + ", ".join(controllable_plants),
            )
    served = {v.plant for v in site.inverters}
    for plant in controllable_plants:
        if plant not in served:
            p.add("inverter", f"controllable plant {plant!r} has no [[inverter]] entry")
    if pmu_buses is not None:
        have = {m.bus for m in site.pmus}
        for bus in pmu_buses:
            if bus not in have:
                p.add("pmu", f"the scenario measures bus {bus!r} but no [[pmu]] serves it")
    if p.items:
        raise ConfigError(p.items, source=site.source)
