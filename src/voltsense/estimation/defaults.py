"""The estimator's defaults: one place that ``simulate``, ``estimate``, live ``run`` and the
Python API all read (the scenario's ``[estimation]`` keys default to these values).

How each value was chosen, on which tuning set, and what it gives on the disjoint evaluation
set is in docs/estimation.md ("Tuning and evaluation").
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

__all__ = ["DEFAULTS", "EstimatorDefaults"]


@dataclass(frozen=True)
class EstimatorDefaults:
    """Default options of the coefficient estimator.

    Attributes
    ----------
    method : {"sf", "f"}
        Online estimator: RLS with selective forgetting, or with a forgetting factor.
    forgetting : float
        RLS-F forgetting factor ``μ``.
    tau_min, tau_max : float
        RLS-SF eigenvalue bounds of the scaled covariance.
    deadband_rel, deadband_kw : float
        Noise deadband of the power regressors (relative [1] and absolute [kW] parts).
    decouple : bool
        Regress on injections divided by the measured voltage of their own bus, which
        removes the voltage-transducer noise that P, Q share with the output (see
        :mod:`voltsense.estimation.decoupling`).
    bridge_control_samples : bool
        Leave the sample each control decision was computed from out of the difference
        chain (closed-loop identification, see :func:`build_regressors`).
    prewhiten : bool
        Whiten the MA(1) residuals of first differences before the estimator (GLS, see
        :mod:`voltsense.estimation.prewhiten`): on the tuning days it gave better estimates
        at the same calibration (docs/estimation.md).
    ma1_intervals : bool
        Without prewhitening: carry the lag-1 correlation of consecutive residuals in the
        estimate's covariance exactly (``RecursiveLeastSquares``, ``residual_correlation``),
        with ``ρ`` from the seed's residuals.
    drift : float
        Random-walk allowance of the coefficients in the interval covariance, as a share of
        the estimator's forgetting (:class:`RecursiveLeastSquares`, ``drift``).
    model_error : float
        Relative error of the linear model added to the RLS intervals in quadrature
        (:class:`RecursiveLeastSquares`, ``model_error``) [1].
    regularization : float
        Ridge ``λ`` of the LS seed, in feature units².
    relative_regularization : float
        Extra seed ridge relative to each regressor's energy.
    estimate_bias_compensation : bool
        ``voltsense estimate`` only (``simulate`` and the live ``run`` keep RLS-SF with the
        keys above): bias-compensated least squares (errors in variables,
        :mod:`voltsense.estimation.bias_compensation`) instead of RLS, with the deadband off.
    bias_compensation_forgetting : float
        Weight decay per sample of the bias-compensated estimator (memory
        ``1/(1 − μ)`` = 10 000 s).
    bias_compensation_theta : float
        MA(1) coefficient of its prewhitening filter (near the unit root: a step of a
        setpoint then weighs about 30 times its noise).
    bias_compensation_max_noise_share : float
        Its guard: the largest share of a direction's energy removed as noise.
    bias_compensation_drift : float
        Share of the forgetting's covariance in its intervals.
    bias_compensation_model_error : float
        Relative error of the linear model added to its intervals in quadrature [1].
    bias_compensation_jackknife_blocks : int
        Blocks of its delete-one-group jackknife interval floor (0: off).
    probe_share : float
        Identification excitation, set under ``[control]``: the share of the cycles in
        which robust and non-robust lower each plant's P setpoint by ``probe_depth`` of its
        forecast MPP for one period, drawn for each plant independently, so that plants the
        controller moves together can still be told apart.
    probe_depth : float
        Depth of a probe, as a share of the plant's forecast MPP [1].
    probe_q_depth : float
        Reactive probes of the four-quadrant plants, drawn apart from the P probes with the
        same share: the Q setpoint moved towards absorption by this share of the plant's
        reactive capability for one period [1]; chosen on the DESL tuning days
        (docs/control.md, "Reactive probes").
    seed_probe_q_depth : float
        Reactive probes of the seed day (``simulate``'s previous day, ``record --probe``):
        in random periods, drawn apart from the P probes, each four-quadrant plant absorbs
        this share of its reactive capability [1]; chosen on the DESL tuning days
        (docs/estimation.md, "Probing the seed's Q").
    """

    method: Literal["sf", "f"] = "sf"
    forgetting: float = 0.999
    tau_min: float = 1e-6
    tau_max: float = 0.01
    deadband_rel: float = 0.002
    deadband_kw: float = 0.002
    decouple: bool = True
    bridge_control_samples: bool = True
    prewhiten: bool = True
    ma1_intervals: bool = True
    drift: float = 0.0025
    model_error: float = 0.01
    regularization: float = 1e-6
    relative_regularization: float = 1e-6
    estimate_bias_compensation: bool = True
    bias_compensation_forgetting: float = 0.9999
    bias_compensation_theta: float = -0.97
    bias_compensation_max_noise_share: float = 0.95
    bias_compensation_drift: float = 1.0
    bias_compensation_model_error: float = 0.0075
    bias_compensation_jackknife_blocks: int = 0
    probe_share: float = 0.05
    probe_depth: float = 0.05
    probe_q_depth: float = 0.4
    seed_probe_q_depth: float = 0.8


DEFAULTS = EstimatorDefaults()
