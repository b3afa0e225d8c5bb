"""Cost of one 1-s estimator update for the DESL case (11 regressors, 6 outputs).

Figures: RLS-F and RLS-SF, fed a day's block of rows and one row per call. Peers,
measured in the same run on the same data:

* a naive re-solve of batch LS (``numpy.linalg.lstsq``) on a 300-sample sliding
  window at every update, what one would do without a recursive estimator;
* RLS-SF written literally from docs/method.md, with an eigendecomposition at every update
  (our implementation uses the exact affine shortcut of the eigenvalue map instead).
"""

from __future__ import annotations

import time

import numpy as np

from voltsense.estimation import RecursiveLeastSquares, seed_from_previous_period

N_FEATURES, N_OUTPUTS, WINDOW = 11, 6, 300


def _data(rows: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    scales = np.r_[np.full(5, 1.0), np.full(5, 0.3), 1e-4]
    h = rng.normal(size=(rows, N_FEATURES)) * scales
    x = rng.normal(size=(N_FEATURES, N_OUTPUTS)) * 1e-3 / scales[:, None]
    return h, h @ x + 1e-4 * rng.normal(size=(rows, N_OUTPUTS))


def _per_update_us(fn, rows: int) -> float:
    best = np.inf
    for _ in range(3):
        start = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - start)
    return best / rows * 1e6


def _literal_sf(p: np.ndarray, x: np.ndarray, h: np.ndarray, g: np.ndarray) -> None:
    tau_min, tau_max = 1e-5, 1.0
    eye = np.eye(N_FEATURES)
    for t in range(h.shape[0]):
        e = g[t] - h[t] @ x
        gain = p @ h[t] / (1.0 + h[t] @ p @ h[t])
        x += np.outer(gain, e)
        pbar = (eye - np.outer(gain, h[t])) @ p
        w, u = np.linalg.eigh(pbar)
        f = np.where(w > tau_max, w, tau_min + (1.0 - tau_min / tau_max) * w)
        p[...] = (u * f) @ u.T


def run() -> None:
    rows = 20_000
    h, g = _data(WINDOW + rows)
    seed_h, seed_g = h[:WINDOW], g[:WINDOW]
    hs, gs = h[WINDOW:], g[WINDOW:]
    results: dict[str, float] = {}
    for method in ("f", "sf"):
        base = seed_from_previous_period(seed_h, seed_g, method=method).estimator

        def block(base: RecursiveLeastSquares = base) -> None:
            base.copy().update(hs, gs)

        def rowwise(base: RecursiveLeastSquares = base) -> None:
            est = base.copy()
            for t in range(5000):
                est.update(hs[t], gs[t])

        results[f"rls-{method} block"] = _per_update_us(block, rows)
        results[f"rls-{method} one row per call"] = _per_update_us(rowwise, 5000)

    n_naive = 2000

    def naive() -> None:
        for t in range(n_naive):
            np.linalg.lstsq(h[t + 1 : t + 1 + WINDOW], g[t + 1 : t + 1 + WINDOW], rcond=None)

    results["peer: lstsq on a 300-sample window"] = _per_update_us(naive, n_naive)
    n_lit = 3000

    def literal() -> None:
        _literal_sf(
            np.eye(N_FEATURES) * 0.01, np.zeros((N_FEATURES, N_OUTPUTS)), hs[:n_lit], gs[:n_lit]
        )

    results["peer: RLS-SF literal (eigh every update)"] = _per_update_us(literal, n_lit)

    print(f"per 1-s update, {N_FEATURES} regressors x {N_OUTPUTS} outputs (best of 3):")
    for name, us in results.items():
        print(f"  {name:<44} {us:8.1f} us/update   (a day of 86 400: {us * 86_400 / 1e6:6.2f} s)")
    peer = results["peer: lstsq on a 300-sample window"]
    lit = results["peer: RLS-SF literal (eigh every update)"]
    for method in ("f", "sf"):
        us = results[f"rls-{method} block"]
        print(f"  ratio lstsq-window / rls-{method} block: {peer / us:6.1f}x")
    print(f"  ratio RLS-SF literal / rls-sf block:    {lit / results['rls-sf block']:6.1f}x")


if __name__ == "__main__":
    run()
