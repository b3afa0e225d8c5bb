"""The live loop's setup from the site file alone: no grid model, no twin (issue 10).

:func:`live_setup` builds the :class:`~voltsense.loop.LoopSetup` that ``simulate`` builds
from a scenario, from a site file:

* the measured buses from the ``[[pmu]]`` entries (``base_kv``, ``voltage_buses``,
  ``current_buses``; :func:`~voltsense.live.channels.site_layouts`): the PMU buses in file
  order, **the first ``[[pmu]]`` is the reference (slack) bus**; the injection buses are
  every ``current_buses`` entry, in file order;
* the plants from the ``[[inverter]]`` entries: ``s_kva`` (rating), ``q_control`` (P only
  or four-quadrant), ``pf_min`` and the PV array (``kwp``, ``surface_tilt``, ...), checked
  by the scenario's ``[[pv]]`` schema (one source of defaults and ranges); an inverter's
  bus must have a current phasor;
* limits, period, window and the controller from ``[control]``, the estimator from
  ``[estimation]``, the location from ``[location]``, each checked by the scenario schema
  (``[control]``, ``[estimation]``, ``[site]``) with its defaults; the site's ``[set]``
  keys and ``run --set`` under ``control.`` and ``estimation.`` apply on top (so ``emulate``
  and ``run`` of one site file agree);
* the estimator starts empty: ``run`` seeds it from ``--seed`` (a recording), else from its
  log's checkpoint, else runs in safe mode (:class:`~voltsense.live.runner.Runner`).

Nothing here imports :mod:`voltsense.simulation`, :mod:`voltsense.grid` or pandapower.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

from voltsense.errors import ConfigError
from voltsense.estimation import FeatureLayout, RecursiveLeastSquares
from voltsense.estimation.decoupling import decoupling_for
from voltsense.estimation.defaults import DEFAULTS
from voltsense.estimation.pipeline import bias_compensated_options, new_bias_compensated
from voltsense.forecast.site import SiteMppForecaster
from voltsense.live.channels import StreamLayout, site_layouts
from voltsense.live.site import SiteConfig
from voltsense.loop import LoopSetup, loop_setup
from voltsense.loop.setup import plant_specs
from voltsense.scenario.config import (
    ControlSettings,
    EstimationSettings,
    PVPlantSettings,
    SiteSettings,
    WeatherSettings,
)
from voltsense.scenario.overrides import apply_override
from voltsense.scenario.schema import parse_table

__all__ = ["LiveSetup", "empty_estimator_state", "live_setup", "site_forecaster"]

#: The prefixes of ``--set`` (and ``[set]``) keys that ``run`` applies.
RUN_OVERRIDE_PREFIXES: tuple[str, ...] = ("control.", "estimation.")


@dataclass(frozen=True, kw_only=True)
class _RunTables:
    """The tables of a site file ``run`` reads through the scenario schema."""

    location: SiteSettings
    control: ControlSettings
    estimation: EstimationSettings


@dataclass(frozen=True, eq=False)
class LiveSetup:
    """What ``run`` needs, from the site file alone.

    Attributes
    ----------
    loop : LoopSetup
        The loop's setup (its estimator empty until a seed or a checkpoint fills it).
    site : SiteConfig
        The site file.
    control : ControlSettings
        ``[control]`` with the schema's defaults (limits, period, safety net, ...).
    estimation : EstimationSettings
        ``[estimation]`` with the schema's defaults.
    location : SiteSettings
        ``[location]``: where the PV plants are.
    pv : tuple of PVPlantSettings
        The plants' PV models, in setpoint order.
    layouts : tuple of StreamLayout
        Which phasors each PMU streams.
    bases_v : dict
        Phase-to-neutral base voltage of every measured bus [V].
    seeded_from : str or None
        Where ``loop.seed_state`` comes from; None: an empty estimator (safe mode unless
        a seed or a checkpoint is found).
    """

    loop: LoopSetup
    site: SiteConfig
    control: ControlSettings
    estimation: EstimationSettings
    location: SiteSettings
    pv: tuple[PVPlantSettings, ...]
    layouts: tuple[StreamLayout, ...]
    bases_v: dict[str, float]
    seeded_from: str | None = None

    @property
    def name(self) -> str:
        """The site's name in the log: its file."""
        return self.site.source


def empty_estimator_state(
    layout: FeatureLayout, estimation: EstimationSettings, *, window_s: int
) -> dict[str, Any]:
    """``state()`` of an estimator that knows nothing yet (RLS, or bias-compensated LS for
    ``method = "bc"``)."""
    if estimation.method == "bc":
        bc = bias_compensated_options(estimation)
        return new_bias_compensated(layout.n_features, layout.n_outputs, **bc).state()
    options: dict[str, Any] = {
        "method": estimation.method,
        "noise_window": int(window_s),
        "drift": estimation.drift,
        "model_error": estimation.model_error,
    }
    if estimation.method == "sf":
        options.update(tau_min=estimation.tau_min, tau_max=estimation.tau_max)
    else:
        options.update(forgetting=estimation.forgetting)
    return RecursiveLeastSquares(layout.n_features, layout.n_outputs, **options).state()


def _tables(site: SiteConfig, overrides: Sequence[str]) -> _RunTables:
    raw: dict[str, Any] = {k: dict(v) for k, v in site.tables.items()}
    # the one key of [estimation] a scenario must give: the estimator's default here
    raw["estimation"].setdefault("method", DEFAULTS.method)
    problems: list[str] = []
    for key, item in zip(site.overrides, site.override_items, strict=True):
        if key.startswith(RUN_OVERRIDE_PREFIXES):
            apply_override(raw, item, problems, root=_RunTables)
    for item in overrides:
        key = item.partition("=")[0].strip()
        if not key.startswith(RUN_OVERRIDE_PREFIXES):
            problems.append(
                f"--set {key}: run takes the keys of the site's [control] and [estimation] "
                f"only; allowed: {', '.join(p + '*' for p in RUN_OVERRIDE_PREFIXES)} (the "
                "other scenario keys are for emulate)"
            )
            continue
        apply_override(raw, item, problems, root=_RunTables)
    invalid: set[str] = set()
    parsed = parse_table(_RunTables, raw, "", problems, invalid)
    if problems:
        raise ConfigError(problems, source=site.source)
    assert isinstance(parsed, _RunTables)
    return parsed


def _plants(site: SiteConfig, problems: list[str]) -> tuple[PVPlantSettings, ...]:
    out = []
    for i, inv in enumerate(site.inverters):
        where = f"inverter[{i}]."
        table = {"name": inv.plant, "bus": inv.bus, **dict(inv.plant_keys)}
        out.append(parse_table(PVPlantSettings, table, where, problems, set()))
    return tuple(out)


def live_setup(site: SiteConfig, *, overrides: Sequence[str] = ()) -> LiveSetup:
    """The live loop's setup from ``site`` (see the module docstring).

    Parameters
    ----------
    site : SiteConfig
        A validated site file.
    overrides : sequence of "KEY=VALUE"
        ``run --set``: ``control.*`` and ``estimation.*`` keys, after the site's ``[set]``.

    Raises
    ------
    ConfigError
        Naming every key that is missing or wrong: a PMU without ``base_kv``, an inverter
        at a bus that no ``current_buses`` carries, a plant key out of range, a missing
        ``control.v_min_pu``, ...
    """
    layouts, bases = site_layouts(site)
    tables = _tables(site, overrides)
    control, estimation = tables.control, tables.estimation
    problems: list[str] = []
    pv = _plants(site, problems)
    pmu_buses = tuple(lay.bus for lay in layouts)
    injection_buses = tuple(b for lay in layouts for b in lay.current_buses)
    for i, inv in enumerate(site.inverters):
        if inv.bus not in injection_buses:
            problems.append(
                f"inverter[{i}].bus: {inv.bus!r} has no current phasor; allowed: a bus in a "
                f"[[pmu]] current_buses ({', '.join(injection_buses) or 'none'}), or add "
                f"{inv.bus!r} to the current_buses of the PMU that measures it"
            )
    if len(pmu_buses) < 2:
        problems.append(
            "pmu: a controlled site needs the reference bus (the first [[pmu]]) and at least "
            "one more measured bus"
        )
    given = site.tables.get("location", {})
    for key in ("latitude", "longitude"):
        if key not in given:
            problems.append(
                f"location.{key}: missing; the PV model's sun needs the site's location "
                f"([location] latitude, longitude [°], altitude [m])"
            )
    if not site.inverters:
        problems.append("inverter: at least one [[inverter]] entry is required to control")
    if problems:
        raise ConfigError(problems, source=site.source)
    # a P-only inverter's bus has no Q regressor unless the site says a load shares it
    # (the PMU sees the bus's current, not what is behind it; docs/live.md), and the
    # controller's baseline on a shared bus is the plant's setpoint, not the bus's P and Q
    shared = {inv.bus for inv in site.inverters if inv.shared_bus}
    plants = plant_specs(pv, [p.bus in shared for p in pv])
    p_only = {p.bus for p in plants if not p.q_control} - shared
    q_buses = tuple(b for b in injection_buses if b not in p_only)
    layout = FeatureLayout(
        output_buses=pmu_buses[1:],
        p_buses=injection_buses,
        q_buses=q_buses,
        slack_bus=pmu_buses[0] if estimation.slack_regressor else None,
    )
    loop = loop_setup(
        plants=plants,
        pmu_buses=pmu_buses,
        injection_buses=injection_buses,
        q_buses=q_buses,
        layout=layout,
        seed_state=empty_estimator_state(layout, estimation, window_s=control.window_s),
        whitener_state=None,
        decoupling=decoupling_for(layout, enabled=estimation.decouple),
        control=control,
        estimation=estimation,
    )
    return LiveSetup(
        loop=loop,
        site=site,
        control=control,
        estimation=estimation,
        location=tables.location,
        pv=pv,
        layouts=layouts,
        bases_v=bases,
    )


def site_forecaster(
    setup: LiveSetup,
    *,
    sun_clock: Callable[[int], float] | None = None,
    on_fallback: Callable[[int, str], None] | None = None,
) -> SiteMppForecaster:
    """The MPP forecaster of the site's PV plants (:class:`SiteMppForecaster`), with the
    scenario schema's albedo and wind speed and ``control.mpp_forecast``."""
    weather: dict[str, Any] = {f.name: f.default for f in dataclasses.fields(WeatherSettings)}
    return SiteMppForecaster(
        setup.pv,
        location=setup.location,
        period_s=setup.loop.period_s,
        clear_sky_bound=setup.control.mpp_forecast == "clearsky",
        albedo=float(weather["albedo"]),
        wind_speed=float(weather["wind_speed"]),
        sun_clock=sun_clock,
        on_fallback=on_fallback,
    )
