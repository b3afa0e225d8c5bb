"""Estimation over the evaluation days: PICP, PINAW, RMSE and the standardised-error spread.

    python benchmarks/estimation_calibration.py [--out out/estimation_calibration] [--workers 2]
        [--days evaluation|tuning] [--set KEY=VALUE ...]

Runs (or resumes) a sweep of the robust controller over the evaluation days of
``benchmarks/tune_defaults.py`` (seeds 1-20 x sky {clear, cloudy} x slack {1.02, 1.03} pu,
never used for tuning) with ``--outputs light``, so that every run keeps its
``coefficients.parquet`` (estimates, half-widths and true values at every cycle). Prints, for
the paper's four coefficients and the plants' own, the median and worst PICP, PINAW and RMSE
(from ``metrics.json``) and the RMS standardised error per day
(:func:`voltsense.estimation.calibration.standardized_errors`: near 1 = calibrated, below 1
too wide, above 1 too narrow or biased), and the median over the identifiable coefficients
(a bus whose Kp and Kq are not identifiable separately is reported as the segment its
combination and the physical signs allow: no standardised error).
The table of docs/estimation.md ("Calibration over the evaluation days") is this output.

``--days tuning`` runs the tuning days instead (seeds 101-104, the same grid), and every
``--set`` adds a scenario override to all runs: this is how the interval defaults were
compared (docs/estimation.md, "Calibration: choosing the interval defaults").
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import pandas as pd

from voltsense.estimation.calibration import standardized_errors
from voltsense.sweep import load_spec, read_runs, run_sweep
from voltsense.sweep.store import flatten_metrics

SPEC = """\
scenario = "desl-2022-07-18"
controllers = ["robust"]
seeds = {{start = {start}, count = {count}}}
[grid]
"weather.sky" = ["clear", "cloudy"]
"slack.vm_pu" = [1.02, 1.03]
"""
#: Seeds of the two day sets (benchmarks/tune_defaults.py): never mixed.
DAYS = {"evaluation": (1, 20), "tuning": (101, 4)}
PAPER = ["Kp[B09,B03]", "Kp[B09,B09]", "Kp[B11,B03]", "Kp[B11,B11]"]
PLANTS = ["Kp[B09,B09]", "Kp[B11,B11]", "Kq[B09,B09]"]
CONFIDENCE = 0.99  # control.confidence of the scenario: the half-widths' level


def finished_runs(out: Path) -> pd.DataFrame:
    """The runs finished so far, from their folders (``runs.parquet`` is written at the end
    of a sweep): ``run_id``, ``seed``, the swept keys, ``status`` and the flat metrics."""
    rows = []
    for record in sorted((out / "runs").glob("*/run.json")):
        rec = json.loads(record.read_text())
        row = {"run_id": rec["run_id"], "seed": rec["seed"], **rec["grid"]}
        row["status"] = rec["status"]
        metrics = record.parent / "metrics.json"
        if metrics.is_file():
            row.update(flatten_metrics(json.loads(metrics.read_text())))
        rows.append(row)
    return pd.DataFrame(rows)


def _not_identifiable(details: Path) -> set[str]:
    """The injection buses whose Kp and Kq the run reported as not identifiable separately."""
    if not details.is_file():
        return set()
    entries = json.loads(details.read_text()).get("not_identifiable_separately") or []
    return {str(e["wrt_bus"]) for e in entries}


def per_day(out: Path, runs: pd.DataFrame) -> pd.DataFrame:
    """One row per (run, coefficient): PICP, PINAW, RMSE and the standardised errors."""
    rows = []
    for run in runs[runs["status"] == "ok"].to_dict("records"):
        path = out / "runs" / str(run["run_id"]) / "coefficients.parquet"
        if not path.is_file():
            continue
        z = standardized_errors(pd.read_parquet(path), CONFIDENCE)
        flagged = _not_identifiable(out / "runs" / str(run["run_id"]) / "details.json")
        for name, stats in z.iterrows():
            # a bus whose Kp, Kq are not identifiable separately is reported as a bounded
            # segment, not as estimate ± z·σ: its standardised error means nothing
            kind, wrt_bus = str(name)[:2], str(name).rsplit(",", 1)[-1].rstrip("]")
            identifiable = kind not in ("Kp", "Kq") or wrt_bus not in flagged
            rows.append(
                {
                    "run_id": run["run_id"],
                    "day": f"{run['seed']}/{run['weather.sky']}/{run['slack.vm_pu']}",
                    "coefficient": name,
                    **{
                        m: run.get(f"estimation.{name}.{m}", np.nan)
                        for m in ("picp", "pinaw", "rmse")
                    },
                    "rms_z": stats["rms"] if identifiable else np.nan,
                    "mean_z": stats["mean"] if identifiable else np.nan,
                    "identifiable": identifiable,
                }
            )
    return pd.DataFrame(rows)


def table(days: pd.DataFrame) -> pd.DataFrame:
    """Median and worst of each figure per coefficient, over the days."""
    out = {}
    for name in dict.fromkeys(PAPER + PLANTS):
        d = days[days["coefficient"] == name]
        if d.empty:
            continue
        z = d["rms_z"].to_numpy()
        out[name] = {
            "days": len(d),
            "PICP median": np.median(d["picp"]),
            "PICP worst": np.min(d["picp"]),
            "PINAW median": np.median(d["pinaw"]),
            "PINAW worst": np.max(d["pinaw"]),
            "RMSE median": np.median(d["rmse"]),
            "RMSE worst": np.max(d["rmse"]),
            "RMS z median": np.nanmedian(z) if np.isfinite(z).any() else np.nan,
            "RMS z min": np.nanmin(z) if np.isfinite(z).any() else np.nan,
            "RMS z max": np.nanmax(z) if np.isfinite(z).any() else np.nan,
        }
    return pd.DataFrame(out).T


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, default=Path("out") / "estimation_calibration")
    parser.add_argument("--workers", type=int, default=None)
    parser.add_argument(
        "--no-run", action="store_true", help="only summarise the runs finished so far"
    )
    parser.add_argument("--days", choices=sorted(DAYS), default="evaluation")
    parser.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="a scenario override for every run (repeatable; TOML value)",
    )
    args = parser.parse_args(argv)
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    spec_path = out / "spec.toml"
    start, count = DAYS[args.days]
    spec = SPEC.format(start=start, count=count)
    overrides = []
    for item in args.set:
        key, sep, value = item.partition("=")
        if not sep:
            parser.error(f"--set {item!r}: expected KEY=VALUE")
        overrides.append(f'"{key.strip()}" = {value.strip()}')
    if overrides:
        spec += "[set]\n" + "\n".join(overrides) + "\n"
    spec_path.write_text(spec)
    if args.no_run:
        runs = finished_runs(out)
    else:
        run_sweep(load_spec(spec_path), out, workers=args.workers, outputs="light")
        runs = read_runs(out)
    days = per_day(out, runs)
    print(f"{days['run_id'].nunique()} days with coefficients ({len(runs)} runs in {out})")
    with pd.option_context("display.width", 220, "display.max_columns", 20):
        print(table(days).to_string(float_format=lambda x: f"{x:.3g}"))
    ident = days[days["identifiable"]]
    day_median = ident.groupby("run_id")["rms_z"].median()
    n_flagged = days.loc[~days["identifiable"], "coefficient"].nunique()
    print(
        f"\nmedian over the {ident['coefficient'].nunique()} identifiable coefficients of the "
        f"RMS standardised error, per day: median {np.median(day_median):.2f}, "
        f"range {day_median.min():.2f}-{day_median.max():.2f} ({n_flagged} coefficients of "
        "buses not identifiable separately are bounded segments, RMS z not applicable)"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
