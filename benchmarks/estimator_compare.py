"""The closed loop with each estimator: RLS-SF (the paper's) against bias-compensated LS.

    python benchmarks/estimator_compare.py [--scenario desl-2022-07-18] [--seeds 101 4]
                                           [--methods sf bc] [--out out/estimators]
                                           [--workers 2]

Runs ``simulate`` with the robust and the non-robust controller on seeds START..START+N-1
x {clear, cloudy} x slack {1.02, 1.03} pu for every ``estimation.method``, as one resumable
sweep with ``--outputs light`` (each run keeps its ``coefficients.parquet``), and prints:

1. per method and controller: seconds above the upper limit (median, max), days above 60 s,
   median curtailment, days where robust is worse than non-robust with the same estimator,
   and days where one method's robust run is worse than the other's;
2. the controllable plants' own coefficients ``K[j,j]`` per method: median over the days of
   the median relative error over 08-18 h UTC, PICP over the day (median, worst) and the RMS
   standardised error (1 = calibrated; :func:`voltsense.estimation.standardized_errors`);
3. the identifiable combinations ``Kp + tanφ·Kq`` of the buses whose Kp and Kq cannot be told
   apart (``details.json``): PICP (median, worst) and RMSE (median).

docs/estimation.md ("Bias-compensated LS in the closed loop") has the tables and the rule
that chose between the two.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from voltsense.estimation import standardized_errors
from voltsense.scenario import load_scenario
from voltsense.sweep import load_spec, read_runs, run_sweep

ABOVE = "voltage.seconds_above_max"


def spec_text(scenario: str, start: int, count: int, methods: list[str]) -> str:
    names = ", ".join(f'"{m}"' for m in methods)
    return "\n".join(
        [
            f'scenario = "{scenario}"',
            'controllers = ["robust", "nonrobust"]',
            f"seeds = {{start = {start}, count = {count}}}",
            "[grid]",
            '"weather.sky" = ["clear", "cloudy"]',
            '"slack.vm_pu" = [1.02, 1.03]',
            f'"estimation.method" = [{names}]',
            "",
        ]
    )


def _day(runs: pd.DataFrame) -> pd.Series:
    return (
        runs["seed"].astype(str) + "/" + runs["weather.sky"] + "/" + runs["slack.vm_pu"].astype(str)
    )


def control_table(runs: pd.DataFrame) -> tuple[pd.DataFrame, dict[str, Any]]:
    """Voltage and curtailment per (method, controller), and the pairwise comparisons."""
    runs = runs[runs["status"] == "ok"].assign(day=_day)
    rows, by = {}, {}
    for (method, controller), g in runs.groupby(["estimation.method", "controller"]):
        g = g.set_index("day")
        by[method, controller] = g
        rows[f"{method} {controller}"] = {
            "days": len(g),
            "s_above_median": g[ABOVE].median(),
            "s_above_max": g[ABOVE].max(),
            "s_above_sum": g[ABOVE].sum(),
            "days_above_60s": int((g[ABOVE] > 60).sum()),
            "curtailed_kwh_median": round(float(g["curtailment.curtailed_kwh"].median()), 1),
        }
    compare: dict[str, Any] = {}
    methods = sorted({m for m, _ in by})
    for m in methods:
        if (m, "robust") in by and (m, "nonrobust") in by:
            r, n = by[m, "robust"][ABOVE], by[m, "nonrobust"][ABOVE]
            worse = (r - n.reindex(r.index)) > 0
            compare[f"{m}: days robust worse than nonrobust"] = sorted(r.index[worse])
    for a in methods:
        for b in methods:
            if a < b and (a, "robust") in by and (b, "robust") in by:
                ra, rb = (
                    by[a, "robust"][ABOVE],
                    by[b, "robust"][ABOVE].reindex(by[a, "robust"].index),
                )
                compare[f"robust: days {b} worse than {a}"] = sorted(ra.index[rb > ra])
                compare[f"robust: days {a} worse than {b}"] = sorted(ra.index[ra > rb])
    return pd.DataFrame.from_dict(rows, orient="index"), compare


def plant_buses(scenario: str) -> list[str]:
    """Buses of the scenario's controllable PV plants."""
    return [p.bus for p in load_scenario(scenario).pv if p.controllable]


def coefficient_table(runs: pd.DataFrame, out: Path, buses: list[str]) -> pd.DataFrame:
    """The plants' own coefficients, per method, over the robust days."""
    rows = runs[(runs["status"] == "ok") & (runs["controller"] == "robust")]
    records = []
    for _, run in rows.iterrows():
        coefs = pd.read_parquet(out / "runs" / run["run_id"] / "coefficients.parquet")
        own = coefs[coefs["bus"].isin(buses) & (coefs["bus"] == coefs["wrt_bus"])]
        z = standardized_errors(own)
        for name, g in own.groupby("name"):
            hour = g["timestamp"].dt.hour
            day = g[(hour >= 8) & (hour < 18)]
            rel = np.abs(day["coef"] - day["true"]) / np.abs(day["true"])
            est = run.get(f"estimation.{name}.picp")
            records.append(
                {
                    "method": run["estimation.method"],
                    "coefficient": name,
                    "rel_error": float(np.median(rel)),
                    "picp": float(est) if est is not None else np.nan,
                    "rms_z": float(z.loc[name, "rms"]),
                }
            )
    frame = pd.DataFrame(records)
    summary = frame.groupby(["coefficient", "method"]).agg(
        rel_error_median=("rel_error", "median"),
        rel_error_worst=("rel_error", "max"),
        picp_median=("picp", "median"),
        picp_worst=("picp", "min"),
        rms_z_median=("rms_z", "median"),
    )
    return summary.round(3)


def combination_table(runs: pd.DataFrame, out: Path) -> pd.DataFrame:
    """The identifiable combinations of the buses that are not separately identifiable."""
    rows = runs[(runs["status"] == "ok") & (runs["controller"] == "robust")]
    records = []
    for _, run in rows.iterrows():
        details = json.loads((out / "runs" / run["run_id"] / "details.json").read_text())
        for name, m in details.get("identifiable_combinations", {}).items():
            records.append({"method": run["estimation.method"], "name": name, **m})
    if not records:
        return pd.DataFrame()
    frame = pd.DataFrame(records)
    return (
        frame.groupby("method")
        .agg(
            combinations=("name", "size"),
            picp_median=("picp", "median"),
            picp_p05=("picp", lambda s: s.quantile(0.05)),
            picp_worst=("picp", "min"),
            rmse_median=("rmse", "median"),
        )
        .round(4)
    )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--scenario", default="desl-2022-07-18", help="built-in name or TOML")
    parser.add_argument("--seeds", type=int, nargs=2, default=[101, 4], metavar=("START", "N"))
    parser.add_argument("--methods", nargs="+", default=["sf", "bc"], choices=["sf", "f", "bc"])
    parser.add_argument("--out", type=Path, default=Path("out/estimators"))
    parser.add_argument("--workers", type=int, default=None)
    args = parser.parse_args(argv)
    scenario = Path(args.scenario)
    if scenario.suffix == ".toml":
        out, name = args.out / scenario.stem, str(scenario.resolve())
    else:
        out, name = args.out / args.scenario, args.scenario
    out.mkdir(parents=True, exist_ok=True)
    start, count = args.seeds
    (out / "spec.toml").write_text(spec_text(name, start, count, args.methods))
    run_sweep(load_spec(out / "spec.toml"), out, workers=args.workers, outputs="light")
    runs = read_runs(out)
    summary, compare = control_table(runs)
    with pd.option_context("display.width", 200, "display.max_columns", 20):
        print(summary.to_string())
        for key, value in compare.items():
            print(f"{key}: {len(value)} {value}")
        print("\nthe plants' own coefficients (robust runs):")
        print(coefficient_table(runs, out, plant_buses(name)).to_string())
        print("\nidentifiable combinations (robust runs):")
        print(combination_table(runs, out).to_string())
    return 0


if __name__ == "__main__":
    sys.exit(main())
