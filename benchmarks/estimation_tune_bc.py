"""Choose the bias-compensated estimator's defaults on tuning days (docs/estimation.md).

    python benchmarks/estimation_tune_bc.py [--out out/estimation_tune_bc] [--part 0|1]

Simulates (kept if present) the robust day of each tuning day (:data:`DAYS`: seeds 101-102 x
sky {clear, cloudy} x slack {1.02, 1.03} pu, the tuning seeds of
``benchmarks/tune_defaults.py``), builds the regressors of its ``measurements.parquet`` the
way ``voltsense estimate`` does with ``--method bc`` (no deadband, control samples bridged),
runs :class:`~voltsense.estimation.bias_compensation.BiasCompensatedLS` for every candidate
of :data:`GRID` over the whole file and scores the plants' self-coefficients against the
twin. One line per candidate; the rule, fixed before the numbers were seen: most (day,
coefficient) pairs with PICP >= 0.95, then the smallest worst median relative error.
``--part`` runs every other candidate (two processes on two cores).
"""

from __future__ import annotations

import argparse
import itertools
import sys
from pathlib import Path

import numpy as np
import pandas as pd

from voltsense.cli.main import main as voltsense
from voltsense.estimation.bias_compensation import BiasCompensatedLS
from voltsense.estimation.intervals import z_score
from voltsense.estimation.pipeline import measurement_regressors
from voltsense.estimation.series import track_coefficients
from voltsense.measurement.table import read_measurement_table

DAYS = {
    f"{seed}-{sky}-{slack}": [f"seed={seed}", f"weather.sky={sky}", f"slack.vm_pu={slack}"]
    for seed in (101, 102)
    for sky in ("clear", "cloudy")
    for slack in (1.02, 1.03)
}
#: (theta, forgetting, drift, max_noise_share) of the second round.
GRID = list(itertools.product([-0.95, -0.97], [0.9998, 0.9999, 0.99995], [0.3, 1.0], [0.95]))
SELF = {"Kp[B09,B09]": ("p", "B09"), "Kp[B11,B11]": ("p", "B11"), "Kq[B09,B09]": ("q", "B09")}


def day_regressors(sim: Path) -> tuple:
    """Regressors (as ``estimate --method bc`` builds them), row times and the truth."""
    tab = read_measurement_table(sim / "measurements.parquet")
    vm = [str(c) for c in tab.vm_pu.columns]
    slack = next(b for b in vm if b not in tab.injection_buses)
    outs = [b for b in vm if b != slack]
    p_buses = [str(b) for b in tab.p_kw.columns]
    q_buses = [str(b) for b in tab.q_kvar.columns]
    reg, _, _ = measurement_regressors(
        tab.vm_pu[outs].to_numpy(),
        tab.p_kw[p_buses].to_numpy(),
        tab.q_kvar[q_buses].to_numpy(),
        output_buses=outs,
        injection_buses=p_buses,
        q_buses=q_buses,
        slack_bus=slack,
        vm_slack_pu=tab.vm_pu[slack].to_numpy(),
        timestamps=tab.timestamp,
        max_step_s=1.5 * tab.report.sampling_period_s,
        control_sample=tab.control_sample,
        deadband_rel=0.0,
        deadband_kw=0.0,
    )
    truth = pd.read_parquet(sim / "timeseries.parquet")
    return reg, tab.timestamp[reg.index], truth


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, default=Path("out") / "estimation_tune_bc")
    parser.add_argument("--part", type=int, choices=[0, 1], default=None)
    args = parser.parse_args(argv)
    days = {}
    for name, overrides in DAYS.items():
        sim = args.out / name
        if not (sim / "measurements.parquet").is_file():
            call = ["simulate", "--controller", "robust", "--out", str(sim), "--quiet"]
            if voltsense(call + [a for o in overrides for a in ("--set", o)]) != 0:
                raise SystemExit(f"simulate failed for {name}")
        days[name] = day_regressors(sim)
    z = z_score(0.99)
    for k, (theta, forgetting, drift, share) in enumerate(GRID):
        if args.part is not None and k % 2 != args.part:
            continue
        scores = []
        for name, (reg, times, truth) in days.items():
            lay = reg.layout
            est = BiasCompensatedLS(
                lay.n_features,
                lay.n_outputs,
                theta=theta,
                theta_limit=abs(theta),
                forgetting=forgetting,
                drift=drift,
                max_noise_share=share,
                regularization=1e-6,
            )
            contiguous = reg.contiguous.copy()
            contiguous[:1] = False
            series = track_coefficients(
                est, reg.H, reg.Gamma, times, layout=lay, contiguous=contiguous
            )
            for coef, (kind, bus) in SELF.items():
                names = lay.p_buses if kind == "p" else lay.q_buses
                j = names.index(bus) + (0 if kind == "p" else len(lay.p_buses))
                i = lay.output_buses.index(bus)
                true = truth[f"true.{coef}"].reindex(series.timestamp, method="nearest")
                c, w = series.coef[:, j, i], series.half_width[:, j, i]
                t = true.to_numpy()
                scores.append(
                    (
                        name,
                        coef,
                        float(np.median(np.abs(c - t) / np.abs(t))),
                        float(np.mean(np.abs(c - t) <= w)),
                        float(np.sqrt(np.mean(((c - t) / (w / z)) ** 2))),
                    )
                )
        ok = sum(s[3] >= 0.95 for s in scores)
        worst = max(s[2] for s in scores)
        low = min(s[3] for s in scores)
        print(
            f"theta {theta} forgetting {forgetting} drift {drift} max_noise_share {share}: "
            f"PICP>=0.95 {ok}/{len(scores)}, worst median rel. error {worst:.3f}, "
            f"lowest PICP {low:.3f} | "
            + " ".join(f"{d}:{c} {r:.3f}/{p:.3f}/{s:.2f}" for d, c, r, p, s in scores),
            flush=True,
        )
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
