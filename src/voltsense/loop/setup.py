"""The loop's setup as plain data, and the one builder of the control loop from it.

A :class:`LoopSetup` is everything :class:`~voltsense.loop.ControlLoop` needs that is not a
live object: the plants, the measured buses, the feature layout and the seed of the
estimator, and the plain settings (timing, limits, estimator deadband, event trigger,
margins, the controller's parameters). Two worlds build it:

* ``simulate`` from a scenario (:func:`voltsense.simulation.engine.build_loop`, with the
  LS seed of the twin's previous day);
* live ``run`` from a site file and a recording or a checkpoint
  (:mod:`voltsense.live.setup`), with no grid model and no twin.

:func:`build_loop` turns a setup into the loop; both worlds call it, so that they run the
same loop with the same settings. Nothing here imports :mod:`voltsense.simulation`,
:mod:`voltsense.grid` or pandapower.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import Any, Literal

from voltsense.control import DisturbanceMargin, PlantSpec, make_controller
from voltsense.control.safety_net import SafetyNet, SafetyNetCurves
from voltsense.estimation import FeatureLayout
from voltsense.estimation.decoupling import Decoupling
from voltsense.estimation.defaults import DEFAULTS
from voltsense.estimation.online import estimator_from_state
from voltsense.estimation.pipeline import regressor_options
from voltsense.estimation.prewhiten import Prewhitener
from voltsense.loop.control_loop import ControlLoop, LoopSettings, MppForecaster
from voltsense.loop.trigger import TriggerSettings

__all__ = [
    "CENTRAL_CONTROLLERS",
    "ControllerSettings",
    "LoopSetup",
    "MarginSettings",
    "build_loop",
    "controller_for",
    "loop_setup",
    "plant_specs",
    "safety_net_for",
    "trigger_for",
]

CENTRAL_CONTROLLERS = ("robust", "nonrobust", "oracle")
"""The controllers that send setpoints every period (and so can trigger extra cycles and
have the local safety net under their setpoints)."""


def plant_specs(pv: Sequence[Any], shared_bus: Sequence[bool]) -> tuple[PlantSpec, ...]:
    """The controller's plants from ``[[pv]]`` settings (``name``, ``bus``, ``s_kva``,
    ``pf_min``, ``q_control``), ``shared_bus`` where something else injects at a plant's bus
    (the site says so, or the scenario has it); two controllable plants on one bus share it
    too (docs/control.md, "The plant's own output")."""
    buses = [p.bus for p in pv]
    return tuple(
        PlantSpec(
            name=p.name,
            bus=p.bus,
            s_kva=p.s_kva,
            pf_min=p.pf_min,
            q_control=p.q_control,
            shared_bus=bool(shared) or buses.count(p.bus) > 1,
        )
        for p, shared in zip(pv, shared_bus, strict=True)
    )


@dataclass(frozen=True)
class ControllerSettings:
    """The central controllers' parameters (the scenario's ``[control]`` words; its schema
    holds the defaults).

    Attributes
    ----------
    xi : float
        Robust budget (Bertsimas-Sim) [1].
    sign_prior, nominal_floor : bool
        Robust: cut the intervals at 0; the nominal prediction meets the limits first.
    slack_penalty : float
        Penalty of the voltage-limit slack.
    capability : {"cone", "polygon"}
        Converter capability: exact cone or inner polygon.
    polygon_sides : int
        Sides of the polygon for ``"polygon"``.
    """

    xi: float
    sign_prior: bool
    nominal_floor: bool
    slack_penalty: float
    capability: Literal["cone", "polygon"]
    polygon_sides: int


@dataclass(frozen=True)
class MarginSettings:
    """The learned disturbance margin (the scenario's ``control.margin*`` keys).

    Attributes
    ----------
    kind : {"learned", "none"}
        Whether the loop learns a margin (``"none"``: the paper's formulation).
    window_s : int
        History the margin is learned from [s].
    quantile : float
        Quantile of the unexplained changes [1].
    max_pu : float
        Largest margin [pu].
    """

    kind: Literal["learned", "none"]
    window_s: int
    quantile: float
    max_pu: float


@dataclass(frozen=True, eq=False)
class LoopSetup:
    """Everything the control loop is built from, as plain data.

    Attributes
    ----------
    plants : tuple of PlantSpec
        The controllable plants, in setpoint order.
    pmu_buses : tuple of str
        The measured buses, the slack (reference) bus first.
    injection_buses : tuple of str
        The power-measured buses.
    q_buses : tuple of str
        The injection buses whose reactive power is a regressor (not the P-only plants).
    layout : FeatureLayout
        Features and outputs of the estimator.
    seed_state : dict
        ``state()`` of the estimator the loop starts from (RLS or bias-compensated LS,
        :func:`voltsense.estimation.online.estimator_from_state`).
    whitener_state : dict or None
        ``Prewhitener.state()`` of the seed, or None (rows unfiltered).
    decoupling : Decoupling or None
        Which features the estimator sees divided by their bus voltage.
    period_s, window_s : int
        Control period and measurement window [s].
    deadline_s : float
        Computation budget of a cycle [s].
    v_min_pu, v_max_pu : float
        Voltage limits [pu].
    confidence : float
        Confidence of the coefficient intervals [1].
    deadband_rel, deadband_kw : float
        Noise deadband of the regressors (relative [1] and absolute [kW]).
    bridge_control_samples : bool
        Leave each cycle's control sample out of the difference chain.
    trigger : TriggerSettings
        The event trigger as configured (:func:`trigger_for` switches it off for the
        controllers that are not central).
    sensor_margin_pu : float
        Both limits tightened by this much more [pu].
    margin : MarginSettings
        The learned disturbance margin.
    controller : ControllerSettings
        The central controllers' parameters.
    probe_share, probe_depth, probe_q_depth : float
        Probing of the plants by robust and non-robust (:class:`LoopSettings`).
    probe_seed : int or None
        Seed of the probes' draws (``simulate``: the scenario's; live: None, fresh).
    """

    plants: tuple[PlantSpec, ...]
    pmu_buses: tuple[str, ...]
    injection_buses: tuple[str, ...]
    q_buses: tuple[str, ...]
    layout: FeatureLayout
    seed_state: dict[str, Any]
    whitener_state: dict[str, Any] | None
    decoupling: Decoupling | None
    period_s: int
    window_s: int
    deadline_s: float
    v_min_pu: float
    v_max_pu: float
    confidence: float
    deadband_rel: float
    deadband_kw: float
    bridge_control_samples: bool
    trigger: TriggerSettings
    sensor_margin_pu: float
    margin: MarginSettings
    controller: ControllerSettings
    probe_share: float = DEFAULTS.probe_share
    probe_depth: float = DEFAULTS.probe_depth
    probe_q_depth: float = DEFAULTS.probe_q_depth
    probe_seed: int | None = None

    @property
    def n_meas(self) -> int:
        """Measured (constrained) nodes: the PMU buses but the slack."""
        return len(self.pmu_buses) - 1


def loop_setup(
    *,
    plants: Sequence[PlantSpec],
    pmu_buses: Sequence[str],
    injection_buses: Sequence[str],
    q_buses: Sequence[str],
    layout: FeatureLayout,
    seed_state: dict[str, Any],
    whitener_state: dict[str, Any] | None,
    decoupling: Decoupling | None,
    control: Any,
    estimation: Any,
    probe_seed: int | None = None,
) -> LoopSetup:
    """A :class:`LoopSetup` from the scenario schema's ``[control]`` and ``[estimation]``.

    ``simulate`` passes its scenario's tables, live ``run`` the tables it builds from the
    site file over the same schema (:class:`voltsense.scenario.config.ControlSettings`,
    :class:`~voltsense.scenario.config.EstimationSettings`): one source of defaults.

    Parameters
    ----------
    plants, pmu_buses, injection_buses, q_buses, layout, seed_state, whitener_state, decoupling
        See :class:`LoopSetup`.
    control : ControlSettings
        ``period_s``, ``window_s``, ``deadline_s`` (0: the period), ``v_min_pu``,
        ``v_max_pu``, ``confidence``, ``sensor_margin_pu``, ``trigger``, ``margin*``,
        ``xi``, ``sign_prior``, ``nominal_floor``, ``slack_penalty``, ``capability``,
        ``polygon_sides``.
    estimation : EstimationSettings
        ``method``, ``deadband_rel``, ``deadband_kw``, ``bridge_control_samples``.
    """
    c, est = control, estimation
    deadband = regressor_options(est)  # method "bc": none (it needs the raw noise)
    t = c.trigger
    period = int(c.period_s)
    return LoopSetup(
        plants=tuple(plants),
        pmu_buses=tuple(pmu_buses),
        injection_buses=tuple(injection_buses),
        q_buses=tuple(q_buses),
        layout=layout,
        seed_state=seed_state,
        whitener_state=whitener_state,
        decoupling=decoupling,
        period_s=period,
        window_s=max(int(c.window_s), period),
        deadline_s=c.deadline_s or float(period),
        v_min_pu=c.v_min_pu,
        v_max_pu=c.v_max_pu,
        confidence=c.confidence,
        deadband_rel=deadband["deadband_rel"],
        deadband_kw=deadband["deadband_kw"],
        bridge_control_samples=est.bridge_control_samples,
        trigger=TriggerSettings(
            enabled=bool(t.enabled),
            band_pu=t.band_pu,
            rise_pu=t.rise_pu,
            output_jump=t.output_jump,
            min_interval_s=t.min_interval_s,
            max_per_period=t.max_per_period,
        ),
        sensor_margin_pu=c.sensor_margin_pu,
        probe_share=c.probe_share,
        probe_depth=c.probe_depth,
        probe_q_depth=c.probe_q_depth,
        probe_seed=probe_seed,
        margin=MarginSettings(
            kind=c.margin,
            window_s=int(c.margin_window_s),
            quantile=c.margin_quantile,
            max_pu=c.margin_max_pu,
        ),
        controller=ControllerSettings(
            xi=c.xi,
            sign_prior=c.sign_prior,
            nominal_floor=c.nominal_floor,
            slack_penalty=c.slack_penalty,
            capability=c.capability,
            polygon_sides=c.polygon_sides,
        ),
    )


def trigger_for(trigger: TriggerSettings, controller: str) -> TriggerSettings:
    """``trigger`` as ``controller`` runs it: off for the controllers that are not
    :data:`CENTRAL_CONTROLLERS`."""
    return replace(trigger, enabled=bool(trigger.enabled) and controller in CENTRAL_CONTROLLERS)


def controller_for(setup: LoopSetup, name: str) -> Any:
    """The controller ``name`` on the setup's plants and measured nodes.

    Parameters
    ----------
    setup : LoopSetup
    name : {"robust", "nonrobust", "oracle", "local", "none"}

    Raises
    ------
    ConfigError
        An unknown controller name.
    """
    c = setup.controller
    capability = "soc" if c.capability == "cone" else "polygon"  # the scenario's words
    qp = {"penalty": c.slack_penalty, "capability": capability, "n_sides": c.polygon_sides}
    if name == "robust":
        return make_controller(
            name,
            setup.plants,
            setup.n_meas,
            xi=c.xi,
            sign_prior=c.sign_prior,
            nominal_floor=c.nominal_floor,
            **qp,
        )
    if name in ("nonrobust", "oracle"):
        return make_controller(name, setup.plants, setup.n_meas, **qp)
    return make_controller(name, setup.plants, setup.n_meas)


def safety_net_for(
    settings: Any, *, v_max_pu: float, plants: Sequence[PlantSpec], controller: str
) -> SafetyNet | None:
    """The local curves under ``controller``'s setpoints, or None (disabled, or a controller
    that is not central).

    Parameters
    ----------
    settings : SafetyNetSettings
        ``enabled``, ``offset_pu``, ``width_pu``, ``q_share``, ``volt_var`` (the scenario's
        ``[control.safety_net]``, or a site file's ``[safety_net]`` over it).
    v_max_pu : float
        The central upper limit the curves start above [pu].
    plants : sequence of PlantSpec
    controller : str
    """
    if not settings.enabled or controller not in CENTRAL_CONTROLLERS:
        return None
    curves = SafetyNetCurves.above(
        v_max_pu,
        offset_pu=settings.offset_pu,
        width_pu=settings.width_pu,
        q_share=settings.q_share,
        volt_var=settings.volt_var,
    )
    return SafetyNet(
        curves,
        s_kva=[p.s_kva for p in plants],
        q_capable=[p.q_control for p in plants],
    )


def build_loop(
    setup: LoopSetup,
    controller: str,
    *,
    forecaster: MppForecaster,
    stale_after_s: float = 10.0,
) -> ControlLoop:
    """The control loop of ``controller`` on ``setup``.

    Parameters
    ----------
    setup : LoopSetup
    controller : {"robust", "nonrobust", "oracle", "local", "none"}
    forecaster : MppForecaster
        ``(ghi, temp_air, second) -> p_mpp_kw``: the plants' maximum power over the next
        period [kW] (the twin's in ``simulate``, the site's PV model live).
    stale_after_s : float
        The loop's stale-data limit [s].
    """
    period = setup.period_s
    settings = LoopSettings(
        period_s=period,
        window_s=setup.window_s,
        deadline_s=setup.deadline_s,
        v_min_pu=setup.v_min_pu,
        v_max_pu=setup.v_max_pu,
        confidence=setup.confidence,
        stale_after_s=stale_after_s,
        deadband_rel=setup.deadband_rel,
        deadband_kw=setup.deadband_kw,
        bridge_control_samples=setup.bridge_control_samples,
        trigger=trigger_for(setup.trigger, controller),
        sensor_margin_pu=setup.sensor_margin_pu,
        probe_share=setup.probe_share if controller in ("robust", "nonrobust") else 0.0,
        probe_depth=setup.probe_depth,
        probe_q_depth=setup.probe_q_depth,
        probe_seed=setup.probe_seed,
    )
    m = setup.margin
    margin = None
    if m.kind == "learned" and controller != "none":
        margin = DisturbanceMargin(
            setup.n_meas,
            len(setup.plants),
            method="unexplained",
            horizon_s=float(m.window_s),
            period_s=float(period),
            quantile=m.quantile,
            max_margin_pu=m.max_pu,
        )
    return ControlLoop(
        plants=setup.plants,
        pmu_buses=setup.pmu_buses,
        injection_buses=setup.injection_buses,
        controller=controller_for(setup, controller),
        estimator=estimator_from_state(setup.seed_state),
        layout=setup.layout,
        mpp_forecaster=forecaster,
        settings=settings,
        margin=margin,
        prewhitener=(
            None
            if setup.whitener_state is None
            else Prewhitener.from_state(
                setup.whitener_state, setup.layout.n_features, setup.layout.n_outputs
            )
        ),
        decoupling=setup.decoupling,
    )
