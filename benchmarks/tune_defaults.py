"""Choose defaults on a tuning set of days, report them on a disjoint evaluation set.

    python benchmarks/tune_defaults.py tuning     [--out out/tuning]     [--workers 2]
    python benchmarks/tune_defaults.py evaluation [--out out/evaluation] [--workers 2]

``tuning`` runs every candidate of :data:`CANDIDATES` (scenario overrides on top of the
defaults) with the robust controller, and the non-robust baseline (once per probing and
estimation setting a candidate sets, :data:`BASELINE_KEYS`: both controllers probe and read
the same estimator), on the tuning days (:data:`TUNING`: seeds 101-104 x {clear, cloudy} x
slack {1.02, 1.03} pu), and prints one line per candidate. The rule that picks a candidate
(:func:`choose`) is written down before the numbers are seen: fewest days where robust
spends more time above the limit than non-robust, then fewest days above 60 s, then the
least curtailment.

``evaluation`` runs the defaults with the robust and non-robust controllers on the evaluation
days (:data:`EVALUATION`: seeds 1-20, never used for tuning), and with ``--oracle-seeds N``
the oracle on the first N seeds, and prints the tables
of docs/estimation.md and docs/control.md: voltage and curtailment per controller, the days
where robust fails (with the reason), and the estimation metrics (median and worst PICP,
PINAW, RMSE of the paper's four coefficients and the plants' own).

Both stages are sweeps (``voltsense.sweep``): resumable, one Dask worker per core.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from voltsense.sweep import load_spec, read_runs, run_sweep

TUNING: dict[str, Any] = {
    "seeds": {"start": 101, "count": 4},
    "grid": {"weather.sky": ["clear", "cloudy"], "slack.vm_pu": [1.02, 1.03]},
}
EVALUATION: dict[str, Any] = {
    "seeds": {"start": 1, "count": 20},
    "grid": {"weather.sky": ["clear", "cloudy"], "slack.vm_pu": [1.02, 1.03]},
}
#: Candidate defaults: name -> overrides on top of the built-in scenario.
#: This round's comparison (docs/estimation.md, "Decoupled injections by default"): the
#: regressors divided by their bus voltage, with the interval allowance re-chosen for them,
#: against the previous defaults. The earlier rounds compared the interval allowance after
#: the sign bound, probing shares and drift (docs/estimation.md, "Calibration after the sign
#: bound", "Probing: plants the controller moves together"), ``estimation.drift = 1`` and
#: ``control.margin_quantile = 0.995`` against the defaults of their time.
CANDIDATES: dict[str, dict[str, Any]] = {
    "power basis, drift=0.005, model_error=0.03 (the previous defaults)": {
        "estimation.decouple": False,
        "estimation.drift": 0.005,
        "estimation.model_error": 0.03,
    },
    "decoupled, drift=0.0025, model_error=0.01": {
        "estimation.decouple": True,
        "estimation.drift": 0.0025,
        "estimation.model_error": 0.01,
    },
}
#: Scenario keys a candidate shares with its non-robust baseline: both controllers probe and
#: both read the same estimator.
BASELINE_KEYS = ("control.probe_", "estimation.")
PAPER = ["Kp[B09,B03]", "Kp[B09,B09]", "Kp[B11,B03]", "Kp[B11,B11]"]
PLANTS = ["Kp[B09,B09]", "Kp[B11,B11]", "Kq[B09,B09]"]
ABOVE = "voltage.seconds_above_max"


def _toml_value(v: Any) -> str:
    if isinstance(v, str):
        return f'"{v}"'
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{k} = {_toml_value(x)}" for k, x in v.items()) + "}"
    return repr(v)


def _spec_text(days: dict[str, Any], controllers: list[str], overrides: dict[str, Any]) -> str:
    lines = [
        'scenario = "desl-2022-07-18"',
        f"controllers = {_toml_value(controllers)}",
        f"seeds = {_toml_value(days['seeds'])}",
        "[grid]",
        *(f'"{k}" = {_toml_value(v)}' for k, v in days["grid"].items()),
    ]
    if overrides:
        lines += ["[set]", *(f'"{k}" = {_toml_value(v)}' for k, v in overrides.items())]
    return "\n".join(lines) + "\n"


def sweep(
    days: dict[str, Any],
    controllers: list[str],
    overrides: dict[str, Any],
    out: Path,
    workers: int | None,
) -> pd.DataFrame:
    """Run (or resume) one sweep and return its runs."""
    out.mkdir(parents=True, exist_ok=True)
    with tempfile.NamedTemporaryFile("w", suffix=".toml", delete=False, dir=out) as fh:
        fh.write(_spec_text(days, controllers, overrides))
        path = Path(fh.name)
    spec_path = out / "spec.toml"
    path.replace(spec_path)
    run_sweep(load_spec(spec_path), out, workers=workers, outputs="metrics")
    return read_runs(out)


def _day_key(runs: pd.DataFrame) -> pd.Series:
    return (
        runs["seed"].astype(str) + "/" + runs["weather.sky"] + "/" + runs["slack.vm_pu"].astype(str)
    )


def _by_day(runs: pd.DataFrame, controller: str) -> pd.DataFrame:
    rows = runs[(runs["controller"] == controller) & (runs["status"] == "ok")].copy()
    rows.index = _day_key(rows)
    return rows


def summarise(robust: pd.DataFrame, nonrobust: pd.DataFrame) -> dict[str, float]:
    """The figures a candidate is judged by (days matched on seed, sky and slack)."""
    r, n = _by_day(robust, "robust"), _by_day(nonrobust, "nonrobust")
    days = r.index.intersection(n.index)
    worse = int(np.sum(r.loc[days, ABOVE].to_numpy() > n.loc[days, ABOVE].to_numpy()))
    return {
        "days": float(len(days)),
        "worse_than_nonrobust": float(worse),
        "days_above_60s": float(np.sum(r[ABOVE] > 60)),
        "median_s_above": float(np.median(r[ABOVE])),
        "max_s_above": float(np.max(r[ABOVE])),
        "median_curtailed_share": float(np.median(r["curtailment.curtailed_share"])),
        **{
            f"median_picp {c}": float(np.median(r[f"estimation.{c}.picp"]))
            for c in PLANTS
            if f"estimation.{c}.picp" in r
        },
    }


def choose(results: dict[str, dict[str, float]]) -> str:
    """Fewest days worse than non-robust, then fewest above 60 s, then least curtailment."""
    return min(
        results,
        key=lambda k: (
            results[k]["worse_than_nonrobust"],
            results[k]["days_above_60s"],
            results[k]["median_curtailed_share"],
        ),
    )


def _baseline_overrides(overrides: dict[str, Any]) -> dict[str, Any]:
    """The candidate's keys that change the non-robust controller too (probing): robust is
    judged against a non-robust run that probes the same way."""
    return {k: v for k, v in overrides.items() if k.startswith(BASELINE_KEYS)}


def tuning(out: Path, workers: int | None) -> int:
    baselines: dict[str, pd.DataFrame] = {}
    results: dict[str, dict[str, float]] = {}
    for k, (name, overrides) in enumerate(CANDIDATES.items()):
        shared = _baseline_overrides(overrides)
        tag = "".join(f"_{key.split('.')[-1]}={v}" for key, v in sorted(shared.items()))
        if tag not in baselines:
            baselines[tag] = sweep(TUNING, ["nonrobust"], shared, out / f"nonrobust{tag}", workers)
        runs = sweep(TUNING, ["robust"], overrides, out / f"candidate{k}", workers)
        results[name] = summarise(runs, baselines[tag])
    table = pd.DataFrame(results).T
    with pd.option_context("display.width", 200, "display.max_columns", 20):
        print(table.to_string(float_format=lambda x: f"{x:.3g}"))
    print(f"\nchosen by the rule: {choose(results)}")
    return 0


def _estimation_table(runs: pd.DataFrame) -> pd.DataFrame:
    r = _by_day(runs, "robust")
    rows = {}
    for c in dict.fromkeys(PAPER + PLANTS):
        cols = {m: f"estimation.{c}.{m}" for m in ("picp", "pinaw", "rmse")}
        if not all(v in r for v in cols.values()):
            continue
        rows[c] = {
            "PICP median": np.median(r[cols["picp"]]),
            "PICP worst": np.min(r[cols["picp"]]),
            "PINAW median": np.median(r[cols["pinaw"]]),
            "PINAW worst": np.max(r[cols["pinaw"]]),
            "RMSE median": np.median(r[cols["rmse"]]),
            "RMSE worst": np.max(r[cols["rmse"]]),
        }
    return pd.DataFrame(rows).T


def evaluation(out: Path, workers: int | None, oracle_seeds: int = 0) -> int:
    runs = sweep(EVALUATION, ["robust", "nonrobust"], {}, out, workers)
    if oracle_seeds:
        # the oracle (true coefficients, no uncertainty) on the first seeds: what a perfect
        # estimate would give on the same days, to tell estimation from the 30-s period
        seeds = {"start": EVALUATION["seeds"]["start"], "count": oracle_seeds}
        oracle_days = {**EVALUATION, "seeds": seeds}
        runs = pd.concat([runs, sweep(oracle_days, ["oracle"], {}, out / "oracle", workers)])
    failed = runs[runs["status"] != "ok"]
    if len(failed):
        print(f"{len(failed)} runs failed:")
        print(failed[["controller", "seed", "weather.sky", "slack.vm_pu", "error"]].to_string())
    per = {}
    for name in ("robust", "nonrobust", "oracle"):
        r = _by_day(runs, name)
        if not len(r):
            continue
        per[name] = {
            "days": len(r),
            "median s above": np.median(r[ABOVE]),
            "p95 s above": np.percentile(r[ABOVE], 95),
            "max s above": np.max(r[ABOVE]),
            "days > 60 s": int(np.sum(r[ABOVE] > 60)),
            "median curtailed share": np.median(r["curtailment.curtailed_share"]),
        }
    print(pd.DataFrame(per).T.to_string(float_format=lambda x: f"{x:.3g}"))
    r, n = _by_day(runs, "robust"), _by_day(runs, "nonrobust")
    days = r.index.intersection(n.index)
    bad = [d for d in days if r.loc[d, ABOVE] > 60]
    o = _by_day(runs, "oracle")
    worse = [d for d in days if r.loc[d, ABOVE] > n.loc[d, ABOVE]]
    print(f"\nrobust worse than nonrobust on {len(worse)} of {len(days)} days: {worse}")
    print(f"robust above 60 s on {len(bad)} of {len(days)} days:")
    for d in bad:
        oracle = f", oracle {o.loc[d, ABOVE]:.0f} s" if d in o.index else ""
        print(
            f"  {d}: robust {r.loc[d, ABOVE]:.0f} s, nonrobust {n.loc[d, ABOVE]:.0f} s"
            f"{oracle}, max {r.loc[d, 'voltage.max_pu']:.4f} pu, no control "
            f"{r.loc[d, 'voltage_no_control.seconds_above_max']:.0f} s"
        )
    print("\nestimation (robust runs):")
    print(_estimation_table(runs).to_string(float_format=lambda x: f"{x:.3g}"))
    return 0


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("stage", choices=["tuning", "evaluation"])
    parser.add_argument("--out", type=Path, default=None)
    parser.add_argument("--workers", type=int, default=None)
    parser.add_argument(
        "--oracle-seeds", type=int, default=0, help="evaluation: also the oracle on N seeds"
    )
    args = parser.parse_args(argv)
    out = args.out or Path("out") / args.stage
    if args.stage == "tuning":
        return tuning(out, args.workers)
    return evaluation(out, args.workers, args.oracle_seeds)


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
