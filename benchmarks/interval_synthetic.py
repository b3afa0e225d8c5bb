"""Are prewhitened RLS-SF intervals calibrated when the residual is what DESL's looks like?

    python benchmarks/interval_synthetic.py [--replications 6]

Synthetic data that follow the linear model exactly: a held-setpoint regressor (a step every
30 s, like a plant's setpoint) and a noisy load (a random walk measured with white noise),
``γ = h K + Δε + d`` with ``ε`` white sensor noise (so ``Δε`` is MA(1), lag-1 correlation
−0.5) and ``d`` a white disturbance of ``ratio`` times its standard deviation. The pipeline is
``simulate``'s: LS on a 3 000-row seed, ``θ`` from its residuals' lag-1 correlation, the
prewhitening filter, RLS-SF (``τ`` 1e-6 / 0.01) with no drift and no model error. Printed per
disturbance ratio: the seed's lag-1 correlation and the RMS standardised error of each
coefficient (1 = calibrated), every 30 rows after the first third, pooled over replications.
docs/estimation.md ("Calibration: choosing the interval defaults") cites the output.
"""

from __future__ import annotations

import argparse
import sys

import numpy as np

from voltsense.estimation.intervals import z_score
from voltsense.estimation.least_squares import least_squares
from voltsense.estimation.prewhiten import Prewhitener, lag1_autocorrelation, ma1_theta
from voltsense.estimation.two_stage import seed_from_previous_period

K_TRUE = np.array([[0.5], [0.2]])
SIGMA = 1e-2  # sensor noise of the output [pu-like units]


def replication(
    seed: int, ratio: float, n_seed: int = 3000, n: int = 20000
) -> tuple[float, np.ndarray]:
    """One replication: the seed's lag-1 correlation and the standardised errors (cycles × 2)."""
    rng = np.random.default_rng(seed)
    rows = n_seed + n
    steps = np.zeros(rows)
    steps[::30] = rng.normal(0, 1.0, len(steps[::30]))
    held = steps + rng.normal(0, 0.02, rows)
    load = np.diff(np.r_[0.0, np.cumsum(rng.normal(0, 0.3, rows)) + rng.normal(0, 0.01, rows)])
    h = np.column_stack([held, load])
    g = h @ K_TRUE + np.diff(rng.normal(0, SIGMA, rows + 1))[:, None]
    g += rng.normal(0, ratio * SIGMA, (rows, 1))
    contiguous = np.ones(rows, dtype=bool)
    contiguous[0] = False
    first = least_squares(h[:n_seed], g[:n_seed])
    rho = lag1_autocorrelation(g[:n_seed] - h[:n_seed] @ first.coef, contiguous[:n_seed])
    hw, gw = Prewhitener(ma1_theta(rho), 2, 1).apply(h, g, contiguous)
    est = seed_from_previous_period(
        hw[:n_seed], gw[:n_seed], method="sf", tau_min=1e-6, tau_max=0.01,
        regularization=1e-6, relative_regularization=1e-6,
    ).estimator  # fmt: skip
    z0 = z_score(0.99)
    out = []
    for start in range(n_seed, rows, 30):
        est.update(hw[start : start + 30], gw[start : start + 30])
        out.append(((est.coef - K_TRUE) / (est.half_width(0.99) / z0))[:, 0])
    return rho, np.array(out)


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--replications", type=int, default=6)
    args = parser.parse_args(argv)
    for ratio in (0.0, 0.5, 1.0, 2.0):
        rhos, zs = [], []
        for rep in range(args.replications):
            rho, z = replication(rep, ratio)
            rhos.append(rho)
            zs.append(z[len(z) // 3 :])
        z = np.concatenate(zs)
        rms = np.sqrt(np.mean(z**2, axis=0))
        print(
            f"disturbance/noise {ratio:.1f}: seed lag-1 correlation {np.mean(rhos):+.3f}, "
            f"RMS standardised error: held setpoint {rms[0]:.2f}, noisy load {rms[1]:.2f}"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
