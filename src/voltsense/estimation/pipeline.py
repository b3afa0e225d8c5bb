"""From raw measurements to a seeded estimator: the one path ``simulate``, ``estimate``, the
live ``run`` and the Python API share.

1. injections decoupled from the voltage-transducer noise (:mod:`.decoupling`);
2. first differences with gaps skipped, the control samples bridged and the noise deadband
   (:func:`.build_regressors`);
3. an LS fit whose residuals give the MA(1) coefficient ``θ`` of the differenced noise,
   then the rows whitened (:mod:`.prewhiten`) and LS again: the seed;
4. the RLS estimator started from it (:func:`.seed_from_previous_period`);

or, with ``method = "bc"``, the raw first differences (no deadband, no decoupling) into the
bias-compensated estimator (:mod:`.bias_compensation`), which whitens and corrects itself.

Every option defaults to :data:`voltsense.estimation.defaults.DEFAULTS`.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from voltsense._options import reject_unknown
from voltsense.estimation.bias_compensation import BiasCompensatedLS
from voltsense.estimation.decoupling import Decoupling, decoupling_for
from voltsense.estimation.defaults import DEFAULTS
from voltsense.estimation.least_squares import least_squares
from voltsense.estimation.prewhiten import Prewhitener, lag1_autocorrelation, ma1_theta
from voltsense.estimation.regressors import FeatureLayout, Regressors, build_regressors
from voltsense.estimation.rls import Method, RecursiveLeastSquares
from voltsense.estimation.two_stage import TwoStageSeed, seed_from_previous_period

__all__ = [
    "Seeded",
    "bias_compensated_options",
    "decouple_injections",
    "measurement_regressors",
    "new_bias_compensated",
    "regressor_options",
    "seed_bias_compensated",
    "seed_estimator",
]

FloatArray = NDArray[np.float64]


def decouple_injections(
    p_kw: ArrayLike, q_kvar: ArrayLike, vm_out_pu: ArrayLike, decoupling: Decoupling, n_p: int
) -> tuple[FloatArray, FloatArray]:
    """``p / |v|`` and ``q / |v|`` where ``decoupling`` says so (others unchanged)."""
    p = np.array(p_kw, dtype=float, copy=True)
    q = np.array(q_kvar, dtype=float, copy=True)
    v = np.asarray(vm_out_pu, dtype=float)
    for j, o in enumerate(decoupling.feature_output):
        if o < 0:
            continue
        if j < n_p:
            p[:, j] = p[:, j] / v[:, o]
        elif j - n_p < q.shape[1]:
            q[:, j - n_p] = q[:, j - n_p] / v[:, o]
    return p, q


def measurement_regressors(
    vm_out_pu: ArrayLike,
    p_kw: ArrayLike,
    q_kvar: ArrayLike,
    *,
    output_buses: Sequence[str],
    injection_buses: Sequence[str],
    q_buses: Sequence[str],
    slack_bus: str | None,
    vm_slack_pu: ArrayLike | None,
    timestamps: ArrayLike,
    max_step_s: float | None,
    control_sample: ArrayLike | None = None,
    decouple: bool = DEFAULTS.decouple,
    bridge_control_samples: bool = DEFAULTS.bridge_control_samples,
    deadband_rel: float = DEFAULTS.deadband_rel,
    deadband_kw: float = DEFAULTS.deadband_kw,
    excitation_threshold_kw: float | None = None,
) -> tuple[Regressors, Decoupling, FloatArray]:
    """Regressors of the voltage model from measured rows, and the feature levels.

    Returns
    -------
    regressors : Regressors
        In the decoupled basis (see :mod:`voltsense.estimation.decoupling`).
    decoupling : Decoupling
    levels : (T, n_features)
        The decoupled feature values of every input row (the operating point the
        coefficients are mapped back to powers at).
    """
    layout = FeatureLayout(
        output_buses=tuple(output_buses),
        p_buses=tuple(injection_buses),
        q_buses=tuple(q_buses),
        slack_bus=slack_bus,
    )
    dec = decoupling_for(layout, enabled=decouple)
    v = np.asarray(vm_out_pu, dtype=float)
    p, q = decouple_injections(p_kw, q_kvar, v, dec, len(layout.p_buses))
    bridge = None
    if bridge_control_samples and control_sample is not None:
        bridge = np.asarray(control_sample, dtype=bool)
    reg = build_regressors(
        v,
        p,
        q,
        vm_slack_pu=vm_slack_pu,
        slack_regressor=slack_bus is not None,
        timestamps=timestamps,
        max_step_s=max_step_s,
        excitation_threshold_kw=excitation_threshold_kw,
        deadband_rel=deadband_rel,
        deadband_kw=deadband_kw,
        bridge=bridge,
        output_buses=layout.output_buses,
        injection_buses=layout.p_buses,
        q_buses=layout.q_buses,
        slack_bus=slack_bus or "slack",
    )
    parts = [p, q]
    if slack_bus is not None:
        parts.append(np.zeros((p.shape[0], 1)))
    return reg, dec, np.concatenate(parts, axis=1)


def regressor_options(settings: Any) -> dict[str, Any]:
    """The :func:`measurement_regressors` keywords an ``[estimation]`` table asks for.

    ``method = "bc"`` needs the raw differences: no deadband and no decoupling (the
    bias-compensated estimator estimates the noise from them).
    """
    if settings.method == "bc":
        return {"decouple": False, "deadband_rel": 0.0, "deadband_kw": 0.0}
    return {
        "decouple": settings.decouple,
        "deadband_rel": settings.deadband_rel,
        "deadband_kw": settings.deadband_kw,
    }


@dataclass(frozen=True, eq=False)
class Seeded:
    """A seeded estimator with what the online updates need.

    Attributes
    ----------
    two_stage : TwoStageSeed or None
        The RLS estimator (``two_stage.estimator``) and its LS seed; None for ``"bc"``.
    prewhitener : Prewhitener or None
        The MA(1) filter the loop applies before the estimator, its chain at the end of the
        seed period (None for ``"bc"``, which filters inside).
    decoupling : Decoupling
    rho1 : float
        Lag-1 autocorrelation of the un-whitened seed residuals (pooled over outputs).
    bias_compensated : BiasCompensatedLS or None
        The estimator of ``method = "bc"``, fed with the seed period.
    """

    two_stage: TwoStageSeed | None
    prewhitener: Prewhitener | None
    decoupling: Decoupling
    rho1: float
    bias_compensated: BiasCompensatedLS | None = None

    @property
    def estimator(self) -> RecursiveLeastSquares | BiasCompensatedLS:
        """The seeded online estimator, whichever kind."""
        if self.bias_compensated is not None:
            return self.bias_compensated
        assert self.two_stage is not None
        return self.two_stage.estimator

    @property
    def theta(self) -> float:
        """MA(1) coefficient used by the prewhitener (0 without one)."""
        if self.bias_compensated is not None:
            return self.bias_compensated.theta
        return self.prewhitener.theta if self.prewhitener is not None else 0.0


def seed_from_settings(
    reg: Regressors,
    decoupling: Decoupling,
    settings: Any,
    *,
    noise_window: int,
    rows: slice | None = None,
) -> Seeded:
    """:func:`seed_estimator` with the options of an ``[estimation]`` table.

    ``settings`` has the scenario's estimation keys (``method``, ``forgetting``,
    ``tau_min``, ``tau_max``, ``regularization``, ``prewhiten``, ``ma1_intervals``,
    ``drift``, ``bias_compensation_*``): a scenario's ``estimation`` or the site file's.
    ``simulate``'s seed and ``run --seed`` map them here, so that the two seed the same
    way. ``reg`` must be built with :func:`regressor_options` of the same settings.
    """
    if settings.method == "bc":
        bc = seed_bias_compensated(reg, rows=rows, **bias_compensated_options(settings))
        return Seeded(
            two_stage=None,
            prewhitener=None,
            decoupling=decoupling,
            rho1=float("nan"),
            bias_compensated=bc,
        )
    return seed_estimator(
        reg,
        decoupling,
        rows=rows,
        method=settings.method,
        forgetting=settings.forgetting,
        tau_min=settings.tau_min,
        tau_max=settings.tau_max,
        noise_window=noise_window,
        regularization=settings.regularization,
        prewhiten=settings.prewhiten,
        ma1_intervals=settings.ma1_intervals,
        drift=settings.drift,
        model_error=settings.model_error,
    )


def seed_estimator(
    reg: Regressors,
    decoupling: Decoupling,
    *,
    rows: slice | None = None,
    method: Method = DEFAULTS.method,
    forgetting: float | None = None,
    tau_min: float | None = None,
    tau_max: float | None = None,
    noise_window: int = 300,
    regularization: float = DEFAULTS.regularization,
    relative_regularization: float = DEFAULTS.relative_regularization,
    prewhiten: bool = DEFAULTS.prewhiten,
    ma1_intervals: bool = DEFAULTS.ma1_intervals,
    drift: float = DEFAULTS.drift,
    model_error: float = DEFAULTS.model_error,
) -> Seeded:
    """Seed an RLS estimator on ``reg`` (its rows ``rows``; default all).

    With ``ma1_intervals`` the lag-1 autocorrelation of the seed's LS residuals becomes the
    estimator's ``residual_correlation`` (exact intervals under MA(1) noise); with
    ``prewhiten`` the rows are whitened instead (then the correlation is not used).
    """
    sl = rows if rows is not None else slice(None)
    h, g, contiguous = reg.H[sl], reg.Gamma[sl], reg.contiguous[sl].copy()
    if contiguous.size:
        contiguous[0] = False
    names = reg.feature_names
    options: dict[str, Any] = {
        "method": method,
        "noise_window": noise_window,
        "drift": drift,
        "model_error": model_error,
    }
    if method == "sf":
        options.update(
            tau_min=DEFAULTS.tau_min if tau_min is None else tau_min,
            tau_max=DEFAULTS.tau_max if tau_max is None else tau_max,
        )
    else:
        options.update(forgetting=DEFAULTS.forgetting if forgetting is None else forgetting)
    first = least_squares(
        h,
        g,
        regularization=regularization + relative_regularization * np.sum(h * h, axis=0),
        feature_names=names,
    )
    rho1 = lag1_autocorrelation(g - h @ first.coef, contiguous)
    white: Prewhitener | None = None
    if prewhiten:
        white = Prewhitener(ma1_theta(rho1), reg.layout.n_features, reg.layout.n_outputs)
        h, g = white.apply(h, g, contiguous)
    elif ma1_intervals and np.isfinite(rho1):
        options["residual_correlation"] = float(np.clip(rho1, -0.5, 0.5))
        options["contiguous"] = contiguous
    two = seed_from_previous_period(
        h,
        g,
        regularization=regularization,
        relative_regularization=relative_regularization,
        feature_names=names,
        **options,
    )
    return Seeded(two_stage=two, prewhitener=white, decoupling=decoupling, rho1=rho1)


def bias_compensated_options(settings: Any) -> dict[str, Any]:
    """The :func:`new_bias_compensated` keywords of an ``[estimation]`` table's
    ``bias_compensation_*`` keys (and its seed ridge)."""
    return {
        "forgetting": settings.bias_compensation_forgetting,
        "theta": settings.bias_compensation_theta,
        "max_noise_share": settings.bias_compensation_max_noise_share,
        "drift": settings.bias_compensation_drift,
        "regularization": settings.regularization,
        "model_error": settings.bias_compensation_model_error,
        "jackknife_blocks": settings.bias_compensation_jackknife_blocks,
    }


_BC_OPTIONS = (
    "forgetting",
    "theta",
    "max_noise_share",
    "drift",
    "regularization",
    "model_error",
    "jackknife_blocks",
)


def new_bias_compensated(
    n_features: int,
    n_outputs: int,
    *,
    forgetting: float = DEFAULTS.bias_compensation_forgetting,
    theta: float = DEFAULTS.bias_compensation_theta,
    max_noise_share: float = DEFAULTS.bias_compensation_max_noise_share,
    drift: float = DEFAULTS.bias_compensation_drift,
    regularization: float = DEFAULTS.regularization,
    model_error: float = DEFAULTS.bias_compensation_model_error,
    jackknife_blocks: int = DEFAULTS.bias_compensation_jackknife_blocks,
    **unknown: Any,
) -> BiasCompensatedLS:
    """An empty bias-compensated estimator with the defaults of
    :data:`~voltsense.estimation.defaults.DEFAULTS` (its filter accepts ``|θ|`` up to
    ``max(|θ|, 0.9)``).

    Raises
    ------
    ConfigError
        An unknown keyword (every one named, with the allowed ones), or a bad value.
    """
    if unknown:
        reject_unknown("new_bias_compensated", unknown, _BC_OPTIONS)
    return BiasCompensatedLS(
        n_features,
        n_outputs,
        theta=theta,
        theta_limit=max(abs(theta), 0.9),
        forgetting=forgetting,
        max_noise_share=max_noise_share,
        drift=drift,
        regularization=regularization,
        model_error=model_error,
        jackknife_blocks=jackknife_blocks,
    )


def seed_bias_compensated(
    reg: Regressors, *, rows: slice | None = None, **options: Any
) -> BiasCompensatedLS:
    """A bias-compensated estimator (:func:`new_bias_compensated` with ``options``) fed
    with ``reg``'s rows ``rows`` (default all).

    ``reg`` must be built without the deadband: the noise estimate needs the noise
    (:mod:`voltsense.estimation.bias_compensation`). The first row starts the chain.
    """
    sl = rows if rows is not None else slice(None)
    contiguous = reg.contiguous[sl].copy()
    if contiguous.size:
        contiguous[0] = False
    est = new_bias_compensated(reg.layout.n_features, reg.layout.n_outputs, **options)
    est.update(reg.H[sl], reg.Gamma[sl], contiguous=contiguous)
    return est
