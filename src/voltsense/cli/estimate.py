"""``voltsense estimate``: sensitivity coefficients with intervals from a measurement file.

Reads a CSV or Parquet table (``timestamp``, ``vm_pu.<bus>``, ``p_kw.<bus>``,
``q_kvar.<bus>``), seeds the estimator by least squares on the first part of the file,
runs RLS-SF (or RLS-F) over the rest and writes, in ``--out``:

* ``coefficients.parquet`` (or ``.csv``): long form ``timestamp, bus, wrt_bus, kind,
  coef, half_width``, one set of rows per ``--every`` period with data;
* ``summary.json``: what was read and skipped, the choices made, the final estimates;
* ``coefficients.png``: the main coefficient of each output bus with its band.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from numpy.typing import NDArray

from voltsense.errors import ConfigError, InputDataError
from voltsense.estimation.bias_compensation import BiasCompensatedLS
from voltsense.estimation.decoupling import Decoupling
from voltsense.estimation.defaults import DEFAULTS
from voltsense.estimation.identifiability import (
    CollinearPair,
    collinear_injections,
    combination_estimates,
    sign_bounded,
)
from voltsense.estimation.pipeline import (
    Seeded,
    measurement_regressors,
    seed_bias_compensated,
    seed_estimator,
)
from voltsense.estimation.regressors import FeatureLayout
from voltsense.estimation.rls import RecursiveLeastSquares
from voltsense.estimation.series import CoefficientSeries, OnlineEstimator, track_coefficients
from voltsense.measurement.table import MeasurementTable, read_measurement_table

logger = logging.getLogger(__name__)

EPILOG = """\
input: a CSV or Parquet file with a 'timestamp' column (ISO 8601, time-zone aware or
UTC) and columns vm_pu.<bus> [pu], p_kw.<bus> [kW] and q_kvar.<bus> [kvar]
(generator sign: positive = into the grid); p_mw.<bus> and q_mvar.<bus> (pandapower's
units) are converted to kW and kvar, with a note. Coefficients are in pu/kW and pu/kvar.
Rows with unparsable or duplicated
timestamps or out of order are dropped; unparsable cells, NaN and gaps break the
difference chain and are skipped; all of it is counted in the summary.

outputs: every vm_pu bus except the slack. Slack (its voltage change is an extra
regressor): --slack BUS, or by default the first vm_pu bus without p/q columns;
'--slack none' uses no slack (every vm_pu bus is an output).

examples:
  voltsense estimate pmu.csv --out out/est
  voltsense estimate day.parquet --out out/est --slack B01 --method f --every 1min
  voltsense estimate day.csv --out out/est --seed-hours 2 --format csv --confidence 0.999
"""

MIN_SEED_FACTOR = 3  # seed rows needed per feature


def parse_duration(text: str, *, option: str) -> pd.Timedelta:
    """Parse ``30s``, ``5min``, ``1h`` or a bare number of seconds."""
    value = text.strip()
    try:
        out = pd.Timedelta(seconds=float(value))
    except ValueError:
        try:
            out = pd.Timedelta(value)
        except ValueError:
            raise ConfigError(
                f"{option} {text!r}: not a duration (examples: 30s, 5min, 1h, 300)"
            ) from None
    if out <= pd.Timedelta(0):
        raise ConfigError(f"{option} {text!r}: must be positive")
    return out


def register(subparsers: Any) -> None:
    """Add the ``estimate`` subcommand."""
    parser = subparsers.add_parser(
        "estimate",
        help="estimate voltage sensitivity coefficients with intervals from a measurement file",
        description="Estimate voltage sensitivity coefficients dV/dP, dV/dQ (and dV/dV_slack) "
        "with confidence intervals from your own PMU or smart-meter measurements: least-squares "
        "seed on the first part of the file, then recursive least squares.",
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("file", type=Path, metavar="FILE", help="CSV or Parquet measurement table")
    parser.add_argument("--out", type=Path, required=True, metavar="DIR", help="output directory")
    parser.add_argument(
        "--slack",
        default=None,
        metavar="BUS",
        help="slack bus (a vm_pu column), or 'none' (default: first vm_pu bus without p/q)",
    )
    parser.add_argument(
        "--method",
        choices=["bc", "sf", "f"],
        default="bc" if DEFAULTS.estimate_bias_compensation else DEFAULTS.method,
        help="bc: bias-compensated least squares (errors in variables; the default), sf: "
        "RLS-SF, f: RLS-F (the estimators simulate and run use; docs/estimation.md)",
    )
    parser.add_argument(
        "--every", default="30s", metavar="DURATION", help="reporting period (default 30s)"
    )
    parser.add_argument(
        "--window",
        default="300s",
        metavar="DURATION",
        help="noise-variance window (default 300s)",
    )
    parser.add_argument(
        "--confidence", type=float, default=0.99, help="interval confidence (default 0.99)"
    )
    parser.add_argument(
        "--format", choices=["parquet", "csv"], default="parquet", help="coefficients file format"
    )
    parser.add_argument(
        "--seed-hours",
        type=float,
        default=1.0,
        metavar="H",
        help="least-squares seed on the first H hours (at most half the data; default 1)",
    )
    parser.add_argument(
        "--forgetting",
        type=float,
        default=None,
        metavar="MU",
        help=f"RLS-F forgetting factor (default {DEFAULTS.forgetting})",
    )
    parser.add_argument(
        "--tau-min",
        type=float,
        default=None,
        help=f"RLS-SF lower eigenvalue bound (default {DEFAULTS.tau_min:g})",
    )
    parser.add_argument(
        "--tau-max",
        type=float,
        default=None,
        help=f"RLS-SF upper eigenvalue bound (default {DEFAULTS.tau_max:g})",
    )
    parser.add_argument(
        "--drift",
        type=float,
        default=None,
        metavar="SHARE",
        help="random-walk allowance of the coefficients in their intervals, as a share of "
        f"the forgetting (default {DEFAULTS.bias_compensation_drift:g} with bc, "
        f"{DEFAULTS.drift:g} with sf/f; docs/estimation.md)",
    )
    parser.add_argument(
        "--model-error",
        type=float,
        default=None,
        metavar="SHARE",
        help="relative error of the linear model itself, added to every interval in "
        f"quadrature (default {DEFAULTS.bias_compensation_model_error:g} with bc, "
        f"{DEFAULTS.model_error:g} with sf/f; docs/estimation.md)",
    )
    parser.add_argument(
        "--prewhiten",
        action=argparse.BooleanOptionalAction,
        default=DEFAULTS.prewhiten,
        help="whiten the MA(1) residuals of first differences before RLS "
        f"(default {'on' if DEFAULTS.prewhiten else 'off'})",
    )
    parser.add_argument(
        "--ma1-intervals",
        action=argparse.BooleanOptionalAction,
        default=DEFAULTS.ma1_intervals,
        help="intervals exact under the MA(1) residuals of first differences "
        f"(default {'on' if DEFAULTS.ma1_intervals else 'off'}; docs/estimation.md)",
    )
    parser.add_argument(
        "--no-slack-regressor",
        action="store_true",
        help="exclude the slack from the outputs but do not use its voltage as a regressor "
        "(the paper's variant)",
    )
    parser.add_argument(
        "--excitation-threshold",
        type=float,
        default=None,
        metavar="KW",
        help="skip samples whose |dp| [kW] and |dq| [kvar] are all below this",
    )
    parser.add_argument(
        "--deadband",
        type=float,
        nargs=2,
        default=None,
        metavar=("REL", "KW"),
        help="sf/f: noise deadband: set a 1-s change of P or Q below KW + REL*|P| to 0 before "
        "regression (against the bias when P, Q and |v| share PMU voltage noise), and drop "
        "a pair whose slack voltage steps by more than REL*|v| (an upstream tap; see "
        f"docs/estimation.md; default {DEFAULTS.deadband_rel:g} {DEFAULTS.deadband_kw:g}, "
        "the scenarios' too; 0 0 = off). bc: off (it estimates the noise instead)",
    )
    parser.add_argument(
        "--decouple",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="sf/f: regress on P, Q divided by their own bus's measured voltage, which "
        "cancels the voltage-transducer noise they share with the output, and report the "
        "coefficients mapped back to powers at each snapshot's operating point "
        f"(default {'on' if DEFAULTS.decouple else 'off'}, the scenarios' too; "
        "docs/estimation.md). bc: off (it corrects the shared noise itself)",
    )
    parser.add_argument(
        "--regularization",
        type=float,
        default=DEFAULTS.relative_regularization,
        metavar="REL",
        help="seed ridge relative to each regressor's energy "
        f"(default {DEFAULTS.relative_regularization:g})",
    )
    parser.add_argument("--no-plots", action="store_true", help="do not write PNG plots")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.set_defaults(func=run)


def choose_slack(
    vm_buses: list[str], injection_buses: list[str], requested: str | None
) -> tuple[str | None, str]:
    """The slack bus and the rule that chose it (see the epilog)."""
    if requested is not None:
        if requested.lower() == "none":
            return None, "none (--slack none)"
        if requested not in vm_buses:
            raise InputDataError(
                f"--slack {requested}: no column vm_pu.{requested}; vm_pu buses: "
                + ", ".join(vm_buses)
            )
        return requested, "--slack"
    for bus in vm_buses:
        if bus not in injection_buses:
            return bus, "first vm_pu bus without p/q columns"
    raise InputDataError(
        "cannot choose the slack bus: every vm_pu bus also has p/q columns; pass --slack BUS "
        "or --slack none"
    )


@dataclass(frozen=True, eq=False)
class EstimateOutcome:
    """What :func:`estimate_table` computed."""

    series: CoefficientSeries
    summary: dict[str, Any]
    collinear: tuple[CollinearPair, ...] = ()
    #: ``Kp + t·Kq`` of each collinear pair at every snapshot, from the estimator's own
    #: coefficients (:func:`snapshot_combinations`): values, half-widths; None without pairs
    combinations: tuple[NDArray[np.float64], NDArray[np.float64]] | None = None


def sign_bounded_series(
    series: CoefficientSeries,
    collinear: tuple[CollinearPair, ...],
    combinations: tuple[NDArray[np.float64], NDArray[np.float64]],
) -> tuple[CoefficientSeries, int]:
    """``series`` with the separate Kp, Kq of the collinear buses replaced, at every
    snapshot, by the segment their combination (:func:`snapshot_combinations` of ``series``)
    and the physical signs allow (:func:`~voltsense.estimation.identifiability.sign_bounded`,
    as the control loop reports them); and the number of entries left unbounded
    (combination below zero)."""
    coef, half_width = series.coef.copy(), series.half_width.copy()
    conflicts = 0
    values, widths = combinations
    for k in range(len(series.timestamp)):
        coef[k], half_width[k], n = sign_bounded(
            series.coef[k], series.half_width[k], values[k], widths[k], collinear
        )
        conflicts += n
    return dataclasses.replace(series, coef=coef, half_width=half_width), conflicts


def snapshot_combinations(
    series: CoefficientSeries, collinear: tuple[CollinearPair, ...], *, model_error: float
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """:func:`combination_estimates` at every snapshot of ``series`` (which must carry its
    covariance): values and half-widths, shape ``(K, n_pairs, n_outputs)``."""
    if series.covariance is None:
        raise InputDataError("snapshot_combinations: the series has no covariance")
    both = [
        combination_estimates(
            series.coef[k],
            series.covariance[k],
            series.noise_variance[k],
            collinear,
            confidence=series.confidence,
            model_error=model_error,
        )
        for k in range(len(series.timestamp))
    ]
    return np.array([v for v, _ in both]), np.array([w for _, w in both])


def _snapshot_rows(
    sample_rows: NDArray[np.intp], times: pd.DatetimeIndex, n_seed: int, every: pd.Timedelta
) -> NDArray[np.intp]:
    """Input row of each snapshot's operating point: the last sample of the seed, then the
    last sample of every reporting period (:func:`track_coefficients`' grouping)."""
    codes = times[n_seed:].ceil(every).asi8
    last = np.flatnonzero(np.r_[codes[1:] != codes[:-1], True]) if codes.size else codes[:0]
    return np.asarray(sample_rows, dtype=np.intp)[np.r_[n_seed - 1, n_seed + last]]


def _in_power_basis(
    series: CoefficientSeries,
    decoupling: Decoupling,
    levels_iota: NDArray[np.float64],
    vm_out_pu: NDArray[np.float64],
    rows: NDArray[np.intp],
    *,
    model_error: float,
) -> CoefficientSeries:
    """A series estimated on decoupled injections, mapped back to powers at each snapshot's
    operating point (as the control loop reads its estimator out)."""
    assert series.covariance is not None  # an RLS series carries it
    coef, hw, cov = decoupling.to_power_snapshots(
        series.coef,
        series.covariance,
        series.noise_variance,
        level_iota=levels_iota[rows],
        vm_level_pu=vm_out_pu[rows],
        confidence=series.confidence,
        model_error=model_error,
    )
    return dataclasses.replace(series, coef=coef, half_width=hw, covariance=cov)


def _not_identifiable(frame: pd.DataFrame) -> list[str]:
    """Columns whose value never changes between consecutive rows (no excitation)."""
    out = []
    for col in frame.columns:
        d = np.diff(frame[col].to_numpy())
        d = d[np.isfinite(d)]
        if d.size == 0 or not np.any(d != 0):
            out.append(str(col))
    return out


def estimate_table(table: MeasurementTable, args: argparse.Namespace) -> EstimateOutcome:
    """Seed, track and summarise; the numerical part of the command."""
    every = parse_duration(args.every, option="--every")
    window = parse_duration(args.window, option="--window")
    if not 0.0 < args.confidence < 1.0:
        raise ConfigError(f"--confidence {args.confidence}: must be strictly between 0 and 1")
    if not args.seed_hours > 0:
        raise ConfigError(f"--seed-hours {args.seed_hours}: must be positive")
    rep = table.report
    vm_buses = [str(c) for c in table.vm_pu.columns]
    injection = table.injection_buses
    slack, rule = choose_slack(vm_buses, injection, args.slack)
    outputs = [b for b in vm_buses if b != slack]
    if not outputs:
        raise InputDataError(
            f"{rep.source}: no output bus: the only vm_pu column is the slack {slack}"
        )
    use_slack = slack is not None and not args.no_slack_regressor
    dead_p = _not_identifiable(table.p_kw)
    dead_q = _not_identifiable(table.q_kvar)
    dead = [f"p_kw.{b}" for b in dead_p] + [f"q_kvar.{b}" for b in dead_q]
    if dead:
        logger.warning(
            "%s: no excitation in %s: their coefficients are not estimated",
            rep.source,
            ", ".join(dead),
        )
    p_buses = [str(b) for b in table.p_kw.columns if b not in dead_p]
    q_buses = [str(b) for b in table.q_kvar.columns if b not in dead_q]
    if not (p_buses or q_buses):
        raise InputDataError(
            f"{rep.source}: no p_kw/q_kvar column with any change: nothing to estimate from"
        )
    compensate = args.method == "bc"
    deadband = args.deadband
    if deadband is None:
        deadband = (0.0, 0.0) if compensate else (DEFAULTS.deadband_rel, DEFAULTS.deadband_kw)
    elif compensate and any(deadband):
        raise ConfigError(
            "--deadband applies to --method sf|f: the bias-compensated estimator needs the "
            "noise it estimates (use --deadband 0 0 or choose --method sf)"
        )
    decouple = args.decouple
    if decouple is None:
        decouple = DEFAULTS.decouple and not compensate
    elif decouple and compensate:
        raise ConfigError(
            "--decouple applies to --method sf|f: the bias-compensated estimator corrects "
            "the noise P, Q share with the voltage itself (use --method sf)"
        )
    drift = args.drift
    if drift is None:
        drift = DEFAULTS.bias_compensation_drift if compensate else DEFAULTS.drift
    model_error = args.model_error
    if model_error is None:
        model_error = DEFAULTS.bias_compensation_model_error if compensate else DEFAULTS.model_error
    vm_out = table.vm_pu[outputs].to_numpy()
    reg, decoupling, levels = measurement_regressors(
        vm_out,
        table.p_kw[p_buses].to_numpy().reshape(len(table.timestamp), len(p_buses)),
        table.q_kvar[q_buses].to_numpy().reshape(len(table.timestamp), len(q_buses)),
        output_buses=outputs,
        injection_buses=p_buses,
        q_buses=q_buses,
        slack_bus=slack if use_slack else None,
        vm_slack_pu=table.vm_pu[slack].to_numpy() if use_slack and slack is not None else None,
        timestamps=table.timestamp,
        max_step_s=1.5 * rep.sampling_period_s,
        control_sample=table.control_sample,
        decouple=decouple,
        excitation_threshold_kw=args.excitation_threshold,
        deadband_rel=deadband[0],
        deadband_kw=deadband[1],
    )
    layout = reg.layout
    n_feat = layout.n_features
    times = table.timestamp[reg.index]
    if reg.n_samples == 0:
        raise InputDataError(
            f"{rep.source}: no usable sample pair left ({rep.rows_usable} rows; "
            f"{reg.n_dropped_gap} pairs across gaps, {reg.n_dropped_nan} with NaN, "
            f"{reg.n_dropped_no_excitation} without excitation, "
            f"{reg.n_dropped_slack_step} with an upstream voltage step)"
        )
    boundary = (times[0] + pd.Timedelta(hours=args.seed_hours)).ceil(every)
    n_seed = int(np.searchsorted(times.asi8, boundary.value, side="right"))
    if n_seed > reg.n_samples // 2:
        half = times[max(reg.n_samples // 2 - 1, 0)].floor(every)
        n_seed_half = int(np.searchsorted(times.asi8, half.value, side="right"))
        logger.warning(
            "%s: the seed period (%g h) would take more than half of the %d samples; "
            "seeding on the first %d",
            rep.source,
            args.seed_hours,
            reg.n_samples,
            n_seed_half,
        )
        n_seed, boundary = n_seed_half, half
    need = MIN_SEED_FACTOR * n_feat
    if n_seed < need:
        raise InputDataError(
            f"{rep.source}: only {n_seed} usable samples in the seed period (up to "
            f"{boundary.isoformat()}) for {n_feat} regressors; need at least {need}: "
            "use a longer --seed-hours or a longer file"
        )
    period_s = rep.sampling_period_s
    noise_window = max(round(window.total_seconds() / period_s), 2 * n_feat)
    if args.method != "sf" and (args.tau_min is not None or args.tau_max is not None):
        raise ConfigError("--tau-min/--tau-max apply to --method sf")
    if args.method != "f" and args.forgetting is not None:
        raise ConfigError("--forgetting applies to --method f")
    if not (math.isfinite(drift) and 0.0 <= drift <= 1.0):
        raise ConfigError(f"--drift {drift}: must lie in [0, 1]")
    if not (math.isfinite(model_error) and 0.0 <= model_error < 1.0):
        raise ConfigError(f"--model-error {model_error}: must lie in [0, 1)")
    est: OnlineEstimator
    seeded: Seeded | None = None
    h_online, g_online = reg.H[n_seed:], reg.Gamma[n_seed:]
    if compensate:
        bc = seed_bias_compensated(reg, rows=slice(0, n_seed), drift=drift, model_error=model_error)
        est = bc
        seed_noise = bc.noise_variance
    else:
        seeded = seed_estimator(
            reg,
            decoupling,
            rows=slice(0, n_seed),
            method=args.method,
            forgetting=args.forgetting,
            tau_min=args.tau_min,
            tau_max=args.tau_max,
            noise_window=noise_window,
            relative_regularization=args.regularization,
            prewhiten=args.prewhiten,
            ma1_intervals=args.ma1_intervals,
            drift=drift,
            model_error=model_error,
        )
        two = seeded.two_stage
        assert two is not None  # an RLS seed
        est = two.estimator
        seed_noise = two.seed.noise_variance
        if seeded.prewhitener is not None:
            h_online, g_online = seeded.prewhitener.apply(
                h_online, g_online, reg.contiguous[n_seed:]
            )
    seed_snapshot = (
        est.coef,
        est.half_width(args.confidence),
        est.noise_variance,
        est.estimate_covariance,
    )
    collinear = collinear_injections(est.estimate_covariance, layout)
    if collinear:
        logger.warning(
            "%s: Kp and Kq of %s are not identifiable separately (P and Q move together); "
            "see combinations in the outputs",
            rep.source,
            ", ".join(c.wrt_bus for c in collinear),
        )

    online = reg.n_samples - n_seed
    bar = None
    if not args.no_progress and online > 0:
        from tqdm import tqdm

        bar = tqdm(total=online, unit="sample", desc="estimate", disable=None, leave=False)
    try:
        tracked = track_coefficients(
            est,
            h_online,
            g_online,
            times[n_seed:],
            layout=layout,
            every=every,
            confidence=args.confidence,
            progress=bar.update if bar is not None else None,
            contiguous=reg.contiguous[n_seed:],
        )
    finally:
        if bar is not None:
            bar.close()
    series = CoefficientSeries(
        timestamp=pd.DatetimeIndex([boundary]).append(tracked.timestamp).rename("timestamp"),
        coef=np.concatenate([seed_snapshot[0][None], tracked.coef]),
        half_width=np.concatenate([seed_snapshot[1][None], tracked.half_width]),
        noise_variance=np.concatenate([seed_snapshot[2][None], tracked.noise_variance]),
        n_samples=np.concatenate([[n_seed], tracked.n_samples]).astype(np.int64),
        layout=layout,
        confidence=float(args.confidence),
        covariance=(
            None
            if tracked.covariance is None
            else np.concatenate([seed_snapshot[3][None], tracked.covariance])
        ),
    )
    if decoupling.active:
        series = _in_power_basis(
            series,
            decoupling,
            levels,
            vm_out,
            _snapshot_rows(reg.index, times, n_seed, every),
            model_error=float(getattr(est, "model_error", 0.0)),
        )
    combinations = None
    sign_conflicts = 0
    if collinear and series.covariance is not None:
        combinations = snapshot_combinations(
            series, collinear, model_error=float(getattr(est, "model_error", 0.0))
        )
        series, sign_conflicts = sign_bounded_series(series, collinear, combinations)
    summary: dict[str, Any] = {
        "input": rep.as_dict(),
        "slack_bus": slack,
        "slack_rule": rule,
        "slack_regressor": use_slack,
        "output_buses": outputs,
        "p_buses": p_buses,
        "q_buses": q_buses,
        "not_estimated": dead,
        "features": layout.feature_names,
        "method": args.method,
        "options": {
            "every_s": every.total_seconds(),
            "confidence": args.confidence,
            "noise_window_samples": None if compensate else noise_window,
            **_estimator_options(est, seeded),
            "relative_regularization": args.regularization,
            "excitation_threshold_kw": args.excitation_threshold,
            "deadband": list(deadband),
            "decouple": decoupling.active,
            "drift": drift,
            "model_error": model_error,
            "control_samples_bridged": reg.n_bridged,
        },
        "regressors": {
            "pairs_used": reg.n_samples,
            "dropped_gap": reg.n_dropped_gap,
            "dropped_nan": reg.n_dropped_nan,
            "dropped_no_excitation": reg.n_dropped_no_excitation,
            "dropped_slack_step": reg.n_dropped_slack_step,
        },
        "seed": {
            "samples": n_seed,
            "start": times[0].isoformat(),
            "end": boundary.isoformat(),
            "noise_std_pu": dict(zip(outputs, np.sqrt(seed_noise).tolist(), strict=True)),
        },
        "online": {
            "samples": est.n_updates - (n_seed if compensate else 0),
            "skipped": getattr(est, "n_skipped", 0),
            "covariance_repairs": getattr(est, "n_repairs", 0),
            "periods": len(tracked.timestamp),
        },
        "final": final_summary(series),
        "not_identifiable_separately": [
            {
                "wrt_bus": c.wrt_bus,
                "correlation": c.correlation,
                "combination": f"Kp + {c.q_weight:.4g}·Kq",
                "q_weight": c.q_weight,
                "separate": (
                    "Kp in [0, c+], Kq in [0, c+/t]: the combination's upper end and the "
                    "physical signs (coefficients.parquet: midpoint and half-width)"
                    if c.q_weight > 0
                    else "the estimator's own (t <= 0: no bounded segment)"
                ),
            }
            for c in collinear
        ],
        "sign_bound_conflicts": sign_conflicts,
    }
    return EstimateOutcome(
        series=series,
        summary=summary,
        collinear=collinear,
        combinations=combinations,
    )


def _estimator_options(est: OnlineEstimator, seeded: Seeded | None) -> dict[str, Any]:
    """The estimator's own settings for ``summary.json``."""
    if isinstance(est, BiasCompensatedLS):
        solution = est.solution()
        return {
            "forgetting": est.forgetting,
            "tau_min": None,
            "tau_max": None,
            "prewhiten_theta": est.theta,
            "max_noise_share": est.max_noise_share,
            "model_error": est.model_error,
            "directions_with_shrunk_correction": solution.n_shrunk,
            "residual_correlation": None,
            "residual_lag1_autocorrelation": None,
        }
    assert isinstance(est, RecursiveLeastSquares) and seeded is not None
    return {
        "forgetting": est.forgetting if est.method == "f" else None,
        "tau_min": None if math.isnan(est.tau_min) else est.tau_min,
        "tau_max": None if math.isnan(est.tau_max) else est.tau_max,
        "prewhiten_theta": seeded.theta,
        "residual_correlation": est.residual_correlation,
        "residual_lag1_autocorrelation": seeded.rho1,
    }


def main_coefficients(series: CoefficientSeries) -> list[tuple[int, int]]:
    """(feature, output) index of each output's main coefficient.

    ``Kp[i, i]`` when output bus ``i`` has a ``p_kw`` feature, otherwise the ``Kp`` (or,
    without p features, ``Kq``) of the largest mean magnitude over the series.
    """
    lay = series.layout
    n_p = len(lay.p_buses)
    out = []
    for i, bus in enumerate(lay.output_buses):
        if bus in lay.p_buses:
            out.append((lay.p_buses.index(bus), i))
            continue
        lo, hi = (0, n_p) if n_p else (0, len(lay.q_buses))
        mag = np.nanmean(np.abs(series.coef[:, lo:hi, i]), axis=0)
        out.append((lo + int(np.nanargmax(mag)), i))
    return out


def _label(layout: FeatureLayout, j: int, i: int) -> str:
    name = layout.feature_names[j]
    kind, _, wrt = name.partition(".")
    sym = {"p_kw": "Kp", "q_kvar": "Kq", "vm_pu": "Kv"}[kind]
    return f"{sym}[{layout.output_buses[i]},{wrt}]"


def final_summary(series: CoefficientSeries) -> dict[str, Any]:
    """Last estimates of the main coefficients and the noise level."""
    if len(series.timestamp) == 0:
        return {}
    lay = series.layout
    last = -1
    return {
        "timestamp": series.timestamp[last].isoformat(),
        "noise_std_pu": dict(
            zip(lay.output_buses, np.sqrt(series.noise_variance[last]).tolist(), strict=True)
        ),
        "main_coefficients": [
            {
                "coefficient": _label(lay, j, i),
                "coef": float(series.coef[last, j, i]),
                "half_width": float(series.half_width[last, j, i]),
            }
            for j, i in main_coefficients(series)
        ],
    }


_UNITS = {"p_kw": "kW", "q_kvar": "kvar", "vm_pu": "pu"}


def plot_main(series: CoefficientSeries, path: Path) -> None:
    """One panel per output bus: its main coefficient and the interval band (PNG)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    pairs = main_coefficients(series)
    fig = Figure(figsize=(9, 1.9 * len(pairs) + 0.8), layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(len(pairs), 1, sharex=True, squeeze=False)[:, 0]
    t = series.timestamp.tz_convert("UTC").tz_localize(None).to_numpy()
    for ax, (j, i) in zip(axes, pairs, strict=True):
        c = series.coef[:, j, i]
        w = series.half_width[:, j, i]
        ax.fill_between(
            t, c - w, c + w, color="0.8", step="post", label=f"±ΔK ({series.confidence:g})"
        )
        ax.step(t, c, where="post", color="tab:red", lw=1.0, label="estimate")
        unit = _UNITS[series.layout.feature_names[j].split(".")[0]]
        ax.set_ylabel(f"{_label(series.layout, j, i)}\n[pu/{unit}]")
        ax.grid(True, lw=0.3)
    axes[0].legend(loc="upper right", fontsize="small")
    axes[-1].set_xlabel("time (UTC)")
    fig.savefig(path, dpi=110)


def combinations_frame(
    series: CoefficientSeries,
    collinear: tuple[CollinearPair, ...],
    combinations: tuple[NDArray[np.float64], NDArray[np.float64]] | None,
) -> pd.DataFrame:
    """Long form of the identifiable combinations ``Kp + t·Kq`` of the collinear buses
    (``combinations``: :func:`snapshot_combinations`, at ``series``' timestamps):
    ``timestamp, bus, wrt_bus, combination, q_weight, coef, half_width``."""
    rows: list[dict[str, Any]] = []
    if not collinear or combinations is None:
        return pd.DataFrame(
            columns=["timestamp", "bus", "wrt_bus", "combination", "q_weight", "coef", "half_width"]
        )
    lay = series.layout
    all_values, all_widths = combinations
    for k, ts in enumerate(series.timestamp):
        values, widths = all_values[k], all_widths[k]
        for c_idx, pair in enumerate(collinear):
            for i, bus in enumerate(lay.output_buses):
                rows.append(
                    {
                        "timestamp": ts,
                        "bus": bus,
                        "wrt_bus": pair.wrt_bus,
                        "combination": f"Kp{pair.q_weight:+.4g}Kq",
                        "q_weight": pair.q_weight,
                        "coef": values[c_idx, i],
                        "half_width": widths[c_idx, i],
                    }
                )
    return pd.DataFrame(rows)


def _write_table(frame: pd.DataFrame, out: Path, stem: str, fmt: str) -> Path:
    if fmt == "csv":
        path = out / f"{stem}.csv"
        ts = frame["timestamp"]
        whole = bool((ts.dt.microsecond == 0).all() and (ts.dt.nanosecond == 0).all())
        frame["timestamp"] = ts.dt.strftime(
            "%Y-%m-%dT%H:%M:%SZ" if whole else "%Y-%m-%dT%H:%M:%S.%fZ"
        )
        frame.to_csv(path, index=False, float_format="%.10g")
    else:
        path = out / f"{stem}.parquet"
        frame.to_parquet(path, index=False)
    return path


def write_coefficients(
    series: CoefficientSeries,
    out: Path,
    fmt: str,
    collinear: tuple[CollinearPair, ...] = (),
) -> Path:
    """Write the long-form table (with an ``identifiable`` column); returns its path.

    ``identifiable`` is False on the p and q rows of a bus whose Kp and Kq the data cannot
    tell apart (:mod:`voltsense.estimation.identifiability`).
    """
    frame = series.to_frame()
    blocked = {c.wrt_bus for c in collinear}
    frame["identifiable"] = ~(frame["kind"].isin(["p", "q"]) & frame["wrt_bus"].isin(blocked))
    return _write_table(frame, out, "coefficients", fmt)


def summary_lines(summary: dict[str, Any], table: MeasurementTable) -> list[str]:
    """The printed summary."""
    lines = list(table.report.lines())
    lines.append(
        f"slack: {summary['slack_bus']} ({summary['slack_rule']}); outputs: "
        f"{', '.join(summary['output_buses'])}"
    )
    if summary["not_estimated"]:
        lines.append(f"not estimated (no excitation): {', '.join(summary['not_estimated'])}")
    r = summary["regressors"]
    lines.append(
        f"samples: {r['pairs_used']} used; dropped {r['dropped_gap']} across gaps, "
        f"{r['dropped_nan']} with NaN, {r['dropped_no_excitation']} without excitation"
    )
    s = summary["seed"]
    online = (
        "bias-compensated least squares"
        if summary["method"] == "bc"
        else f"RLS-{summary['method'].upper()}"
    )
    lines.append(
        f"seed: least squares on {s['samples']} samples up to {s['end']}; then {online} on "
        f"{summary['online']['samples']} samples, {summary['online']['periods']} periods"
    )
    final = summary["final"]
    if final:
        lines.append(f"final estimates at {final['timestamp']} (± half-width):")
        for row in final["main_coefficients"]:
            lines.append(f"  {row['coefficient']:<20} {row['coef']:+.4e} ± {row['half_width']:.2e}")
    return lines


def _jsonable(obj: Any) -> Any:
    """NaN/inf floats become None (strict JSON)."""
    if isinstance(obj, dict):
        return {k: _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def _check_out(out: Path) -> None:
    """Create ``--out`` (before the work) or say in one line why it cannot be written."""
    if out.exists() and not out.is_dir():
        raise ConfigError(f"--out {out}: exists and is not a directory")
    try:
        out.mkdir(parents=True, exist_ok=True)
        probe = out / ".voltsense-write-test"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as exc:
        raise ConfigError(f"--out {out}: cannot write there ({exc.strerror or exc})") from None


def run(args: argparse.Namespace) -> int:
    """Run ``voltsense estimate``."""
    start = time.perf_counter()
    out: Path = args.out
    _check_out(out)
    table = read_measurement_table(args.file)
    outcome = estimate_table(table, args)
    files = {
        "coefficients": write_coefficients(outcome.series, out, args.format, outcome.collinear).name
    }
    if outcome.collinear:
        combos = combinations_frame(outcome.series, outcome.collinear, outcome.combinations)
        files["combinations"] = _write_table(combos, out, "combinations", args.format).name
    if not args.no_plots:
        plot_main(outcome.series, out / "coefficients.png")
        files["plot"] = "coefficients.png"
    summary = dict(outcome.summary)
    summary["files"] = files
    summary["wall_s"] = round(time.perf_counter() - start, 3)
    (out / "summary.json").write_text(json.dumps(_jsonable(summary), indent=2) + "\n")
    for line in summary_lines(summary, table):
        print(line)
    print(f"wrote {', '.join(files.values())} and summary.json to {out}")
    return 0
