"""Robust against non-robust on another feeder than the one the defaults were tuned on.

    python benchmarks/feeders_eval.py [--scenario cigre-lv-residential] [--seeds 5]
                                      [--out out/feeders] [--workers 2]

Every default of voltsense was chosen on DESL tuning days (benchmarks/tune_defaults.py).
This runs those defaults unchanged, with the robust and the non-robust controller, on
another built-in feeder over seeds 1..N x {clear, cloudy} x slack {1.02, 1.03} pu, and
prints per controller the seconds above the upper limit (median, max), the days above
60 s, the worst peak, the median curtailment, the days where robust spends more time above
the limit than non-robust, and robust's curtailment over non-robust's (docs/control.md,
"Other feeders"), then the PICP, RMSE and PINAW of every self-coefficient of robust's
estimator (docs/estimation.md, "Beyond DESL"). A sweep (voltsense.sweep): resumable, one
worker per core.
"""

from __future__ import annotations

import argparse
import re
import sys
from pathlib import Path

import pandas as pd

from voltsense.sweep import load_spec, read_runs, run_sweep

ABOVE = "voltage.seconds_above_max"


def spec_text(scenario: str, seeds: int, controllers: list[str]) -> str:
    names = ", ".join(f'"{c}"' for c in controllers)
    return "\n".join(
        [
            f'scenario = "{scenario}"',
            f"controllers = [{names}]",
            f"seeds = {{start = 1, count = {seeds}}}",
            "[grid]",
            '"weather.sky" = ["clear", "cloudy"]',
            '"slack.vm_pu" = [1.02, 1.03]',
            "",
        ]
    )


def table(runs: pd.DataFrame) -> tuple[pd.DataFrame, dict[str, float]]:
    """Per-controller summary and the robust-against-non-robust comparison."""
    runs = runs[runs["status"] == "ok"].copy()
    runs["day"] = (
        runs["seed"].astype(str) + "/" + runs["weather.sky"] + "/" + runs["slack.vm_pu"].astype(str)
    )
    rows = {}
    by = {c: g.set_index("day") for c, g in runs.groupby("controller")}
    for name, g in by.items():
        rows[name] = {
            "days": len(g),
            "s_above_median": g[ABOVE].median(),
            "s_above_max": g[ABOVE].max(),
            "days_above_60s": int((g[ABOVE] > 60).sum()),
            "peak_max_pu": round(float(g["voltage.max_pu"].max()), 4),
            "curtailed_kwh_median": round(float(g["curtailment.curtailed_kwh"].median()), 1),
            "no_control_s_above_median": g["voltage_no_control.seconds_above_max"].median(),
            "days_worse_than_no_control": int(
                (g[ABOVE] > g["voltage_no_control.seconds_above_max"]).sum()
            ),
        }
    compare: dict[str, float] = {}
    if {"robust", "oracle"} <= set(by):
        r, o = by["robust"].align(by["oracle"], join="inner", axis=0)
        compare["days_robust_above_oracle_plus_60s"] = int((r[ABOVE] > o[ABOVE] + 60).sum())
    if {"robust", "nonrobust"} <= set(by):
        r, n = by["robust"].align(by["nonrobust"], join="inner", axis=0)
        compare = {
            "days_robust_worse": int((r[ABOVE] > n[ABOVE]).sum()),
            "curtailment_ratio_median": round(
                float((r["curtailment.curtailed_kwh"] / n["curtailment.curtailed_kwh"]).median()),
                3,
            ),
            "curtailment_ratio_max": round(
                float((r["curtailment.curtailed_kwh"] / n["curtailment.curtailed_kwh"]).max()), 3
            ),
        }
    return pd.DataFrame.from_dict(rows, orient="index"), compare


def self_coefficients(runs: pd.DataFrame, controller: str = "robust") -> pd.DataFrame:
    """PICP, RMSE and PINAW of every self-coefficient ``K[j,j]`` over the days (median and
    worst) of ``controller``: how the estimator and its intervals fare on this feeder."""
    rows = runs[(runs["controller"] == controller) & (runs["status"] == "ok")]
    pattern = re.compile(r"estimation\.(K[pq])\[([^,\]]+),([^\]]+)\]\.picp$")
    out = {}
    for column in rows.columns:
        m = pattern.match(column)
        if m is None or m.group(2) != m.group(3) or rows[column].isna().all():
            continue
        name = f"{m.group(1)}[{m.group(2)},{m.group(3)}]"
        picp, rmse = rows[column], rows[f"estimation.{name}.rmse"]
        out[name] = {
            "picp_median": round(float(picp.median()), 3),
            "picp_worst": round(float(picp.min()), 3),
            "rmse_median": round(float(rmse.median()), 3),
            "rmse_worst": round(float(rmse.max()), 3),
            "pinaw_median": round(float(rows[f"estimation.{name}.pinaw"].median()), 3),
        }
    return pd.DataFrame.from_dict(out, orient="index")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--scenario", default="cigre-lv-residential", help="a built-in name or a scenario TOML"
    )
    parser.add_argument("--seeds", type=int, default=5)
    parser.add_argument(
        "--oracle",
        action="store_true",
        help="also the oracle (true coefficients): what a controller can reach with the "
        "measured buses and the controllable plants",
    )
    parser.add_argument("--out", type=Path, default=Path("out/feeders"))
    parser.add_argument("--workers", type=int, default=None)
    args = parser.parse_args(argv)
    scenario = Path(args.scenario)
    if scenario.suffix == ".toml":  # a scenario file: by its absolute path, the folder by its stem
        out = args.out / scenario.stem
        name = str(scenario.resolve())
    else:
        out, name = args.out / args.scenario, args.scenario
    out.mkdir(parents=True, exist_ok=True)
    controllers = ["robust", "nonrobust", *(["oracle"] if args.oracle else [])]
    (out / "spec.toml").write_text(spec_text(name, args.seeds, controllers))
    run_sweep(load_spec(out / "spec.toml"), out, workers=args.workers, outputs="metrics")
    summary, compare = table(read_runs(out))
    with pd.option_context("display.width", 160):
        print(summary.to_string())
    for key, value in compare.items():
        print(f"{key}: {value}")
    print("\nself-coefficients of robust's estimator over the days:")
    with pd.option_context("display.width", 160):
        print(self_coefficients(read_runs(out)).to_string())
    return 0


if __name__ == "__main__":
    sys.exit(main())
