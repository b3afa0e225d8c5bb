"""``voltsense estimate`` with no options on ``simulate``'s own measurements: the plants'
self-coefficients against the twin's truth, per estimator.

    python benchmarks/estimation_eiv.py [--out out/estimation_eiv] [--day NAME=OVERRIDES ...]

For each day (default: the default robust day, and the two tuning days the bias-compensation
defaults were chosen on: seed 101 cloudy, seed 102 with slack 1.03 pu), runs
``voltsense simulate --controller robust`` (kept if its folder exists), then
``voltsense estimate measurements.parquet`` with ``--method bc`` (the default) and
``--method sf`` (the RLS-SF of ``simulate``, with its deadband and prewhitening), and prints
for Kp[B09,B09], Kp[B11,B11] and Kq[B09,B09]: the median relative error over the reported
periods (whole file and 06-18 h UTC), the median ratio estimate/true, PICP and the RMS
standardised error (:func:`voltsense.estimation.calibration.standardized_errors`).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import pandas as pd

from voltsense.cli.main import main as voltsense
from voltsense.estimation.calibration import standardized_errors

DAYS = {
    "default": [],
    "tuning-101-cloudy": ["seed=101", "weather.sky=cloudy"],
    "tuning-102-slack1.03": ["seed=102", "slack.vm_pu=1.03"],
}
SELF = {"Kp[B09,B09]": ("p", "B09"), "Kp[B11,B11]": ("p", "B11"), "Kq[B09,B09]": ("q", "B09")}
CONFIDENCE = 0.99


def simulate(folder: Path, overrides: list[str]) -> None:
    """The robust day with full outputs (measurements.parquet, timeseries.parquet)."""
    if (folder / "measurements.parquet").is_file():
        return
    args = ["simulate", "--controller", "robust", "--out", str(folder), "--quiet"]
    for o in overrides:
        args += ["--set", o]
    if voltsense(args) != 0:
        raise SystemExit(f"simulate failed for {folder}")


def score(sim: Path, est: Path) -> dict[str, dict[str, float]]:
    """The figures of the self-coefficients of one estimate against the twin."""
    truth = pd.read_parquet(sim / "timeseries.parquet")
    frame = pd.read_parquet(est / "coefficients.parquet")
    out = {}
    for name, (kind, bus) in SELF.items():
        rows = frame[(frame["kind"] == kind) & (frame["bus"] == bus) & (frame["wrt_bus"] == bus)]
        rows = rows.set_index("timestamp")
        true = truth[f"true.{name}"].reindex(rows.index, method="nearest").to_numpy()
        coef = rows["coef"].to_numpy()
        rel = np.abs(coef - true) / np.abs(true)
        day = (rows.index.hour >= 6) & (rows.index.hour < 18)
        inside = np.abs(coef - true) <= rows["half_width"].to_numpy()
        z = standardized_errors(
            pd.DataFrame(
                {"name": name, "coef": coef, "half_width": rows["half_width"], "true": true}
            ),
            CONFIDENCE,
        )
        out[name] = {
            "median rel err": float(np.median(rel)),
            "median rel err 06-18h": float(np.median(rel[day])),
            "median est/true": float(np.median(coef / true)),
            "PICP": float(inside.mean()),
            "PICP 06-18h": float(inside[day].mean()),
            "RMS z": float(z["rms"].iloc[0]),
        }
    return out


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, default=Path("out") / "estimation_eiv")
    parser.add_argument(
        "--day",
        action="append",
        default=None,
        metavar="NAME=KEY=VALUE,...",
        help="a day to add: a name and scenario overrides (default: the three days above)",
    )
    args = parser.parse_args(argv)
    days = dict(DAYS)
    if args.day:
        days = {}
        for text in args.day:
            name, _, rest = text.partition("=")
            days[name] = [o for o in rest.split(",") if o]
    rows = []
    for name, overrides in days.items():
        sim = args.out / name / "sim"
        simulate(sim, overrides)
        for method in ("bc", "sf"):
            est = args.out / name / f"estimate-{method}"
            call = ["estimate", str(sim / "measurements.parquet"), "--out", str(est)]
            call += ["--no-plots", "--no-progress"] + (
                [] if method == "bc" else ["--method", method]
            )
            if voltsense(call) != 0:
                raise SystemExit(f"estimate failed for {name}, {method}")
            for coef, figures in score(sim, est).items():
                rows.append({"day": name, "method": method, "coefficient": coef, **figures})
    table = pd.DataFrame(rows).set_index(["day", "coefficient", "method"]).sort_index()
    with pd.option_context("display.width", 200, "display.max_columns", 20):
        print(table.to_string(float_format=lambda x: f"{x:.3f}"))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
