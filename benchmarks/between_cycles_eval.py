"""Between the cycles over many days: the maximum voltage per day with and without the
event-triggered cycles and the local safety net (docs/control.md).

    python benchmarks/between_cycles_eval.py [--out out/between-cycles] [--workers 2]
        [--seeds 10] [--figure docs/img/between-cycles.png]

Runs (or resumes) two sweeps of robust and nonrobust on evaluation days (seeds 1..N of the
evaluation set × {clear, cloudy} × slack {1.02, 1.03} pu; never used for tuning): the
defaults, and both additions off. Prints quantiles of the maximum voltage and the seconds
above the limit per day, the days above 60 s, and draws the distributions.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import pandas as pd

sys.path.insert(0, str(Path(__file__).resolve().parent))
from tune_defaults import EVALUATION, sweep

OFF = {"control.trigger.enabled": False, "control.safety_net.enabled": False}
VMAX = "voltage.max_pu"
ABOVE = "voltage.seconds_above_max"


def table(runs: dict[str, pd.DataFrame]) -> pd.DataFrame:
    rows = []
    for variant, frame in runs.items():
        for controller, g in frame[frame["status"] == "ok"].groupby("controller"):
            v, a = g[VMAX], g[ABOVE]
            rows.append(
                {
                    "variant": variant,
                    "controller": controller,
                    "days": len(g),
                    "max_pu p50": v.median(),
                    "max_pu p90": v.quantile(0.9),
                    "max_pu max": v.max(),
                    "s above p50": a.median(),
                    "s above p90": a.quantile(0.9),
                    "days > 60 s": int((a > 60).sum()),
                    "curtailed kWh p50": g["curtailment.curtailed_kwh"].median(),
                    "triggered p50": g["timing.triggered_cycles"].median()
                    if "timing.triggered_cycles" in g
                    else 0.0,
                }
            )
    return pd.DataFrame(rows)


def figure(runs: dict[str, pd.DataFrame], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 3.6), constrained_layout=True)
    for variant, frame in runs.items():
        ok = frame[(frame["status"] == "ok") & (frame["controller"] == "robust")]
        for ax, col in zip(axes, (VMAX, ABOVE), strict=True):
            x = np.sort(ok[col].to_numpy(dtype=float))
            ax.step(x, np.arange(1, x.size + 1) / x.size, where="post", label=variant)
    axes[0].axvline(1.04, color="k", lw=0.8, ls=":")
    axes[0].set_xlabel("maximum voltage of the day [pu]")
    axes[1].set_xlabel("seconds above 1.04 pu in the day [s]")
    for ax in axes:
        ax.set_ylabel("share of days")
        ax.grid(alpha=0.3)
        ax.legend(title="robust", fontsize=8)
    fig.savefig(path, dpi=110)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("out/between-cycles"))
    parser.add_argument("--workers", type=int, default=None)
    parser.add_argument("--seeds", type=int, default=EVALUATION["seeds"]["count"])
    parser.add_argument("--figure", type=Path, default=None)
    parser.add_argument(
        "--sensor-margin",
        type=float,
        default=0.0,
        help="control.sensor_margin_pu for every run (docs/control.md's table: 0)",
    )
    args = parser.parse_args()
    days = {**EVALUATION, "seeds": {"start": EVALUATION["seeds"]["start"], "count": args.seeds}}
    controllers = ["robust", "nonrobust"]
    base = {"control.sensor_margin_pu": args.sensor_margin}
    runs = {
        "trigger + net (default)": sweep(days, controllers, base, args.out / "on", args.workers),
        "neither": sweep(days, controllers, {**base, **OFF}, args.out / "off", args.workers),
    }
    with pd.option_context("display.width", 200, "display.max_columns", 20):
        print(table(runs).round(4).to_string(index=False))
    if args.figure is not None:
        figure(runs, args.figure)
        print(f"figure: {args.figure}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
