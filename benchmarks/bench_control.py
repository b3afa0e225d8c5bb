"""Robust QP cycle time: the chosen formulation against the alternatives, and the paper.

For 6 measured nodes / 2 plants (the DESL day) and 18 nodes / 4 plants, ~500 realistic
cycles each (coefficients drifting around a base, voltages near the upper limit, MPP
varying, 99 % half-widths): p50 and p99 of ``RobustController.solve`` (the whole call:
NaN checks, data update, solve, post-processing) for

- ``direct/clarabel/soc``: the standard form updated in place in Clarabel's own API (chosen);
- ``cvxpy/clarabel/soc``: the same model in cvxpy with DPP parameters (compiled once);
- ``direct/osqp/polygon``: the polygon QP updated in place in OSQP (warm-started);
- ``cvxpy/osqp/polygon``.

Ratios are against the chosen formulation, and the paper's 12.8 s mean cycle (which also
included the measurement download) is printed for scale.
"""

from __future__ import annotations

import logging
import time

import numpy as np

from voltsense.control import ControlInputs, PlantSpec, RobustController

PAPER_MEAN_CYCLE_S = 12.8
N_CYCLES = 500
FORMULATIONS = [
    ("direct", "clarabel", "soc"),
    ("cvxpy", "clarabel", "soc"),
    ("direct", "osqp", "polygon"),
    ("cvxpy", "osqp", "polygon"),
]


def _plants(n_pv: int) -> list[PlantSpec]:
    return [
        PlantSpec(f"PV{j + 1}", f"B{j + 2:02d}", 20.0 + 2.0 * j, 0.9, q_control=(j % 2 == 1))
        for j in range(n_pv)
    ]


def _cycles(n_meas: int, plants: list[PlantSpec], n: int, seed: int) -> list[ControlInputs]:
    rng = np.random.default_rng(seed)
    n_pv = len(plants)
    s = np.array([p.s_kva for p in plants])
    kp0 = rng.uniform(5e-4, 3e-3, (n_meas, n_pv))
    kq0 = rng.uniform(0.0, 8e-4, (n_meas, n_pv))
    out = []
    p_meas = 0.6 * s
    for _ in range(n):
        kp = kp0 * rng.uniform(0.95, 1.05, kp0.shape)
        kq = kq0 * rng.uniform(0.9, 1.1, kq0.shape)
        p_mpp = s * rng.uniform(0.5, 1.0, n_pv)
        out.append(
            ControlInputs(
                vm_pu=rng.uniform(1.025, 1.048, n_meas),
                kp_pu_per_kw=kp,
                kq_pu_per_kvar=kq,
                dkp_pu_per_kw=0.2 * kp * rng.uniform(0.5, 1.0, kp.shape),
                dkq_pu_per_kvar=0.3 * kq * rng.uniform(0.5, 1.0, kq.shape),
                p_meas_kw=p_meas,
                q_meas_kvar=np.zeros(n_pv),
                p_mpp_kw=p_mpp,
                v_min_pu=0.96,
                v_max_pu=1.04,
            )
        )
        p_meas = np.minimum(p_mpp, p_meas * rng.uniform(0.9, 1.1, n_pv))
    return out


def _time(ctrl: RobustController, cycles: list[ControlInputs]) -> tuple[np.ndarray, int]:
    ctrl.solve(cycles[0])  # first call builds the solver / compiles; not a cycle
    ms = np.empty(len(cycles))
    failed = 0
    for k, inputs in enumerate(cycles):
        start = time.perf_counter()
        res = ctrl.solve(inputs)
        ms[k] = (time.perf_counter() - start) * 1e3
        failed += not res.ok
    return ms, failed


def _report(title: str, rows: list[tuple[str, np.ndarray, int]]) -> float:
    print(title)
    print(f"  {'formulation':<22}{'p50 [ms]':>10}{'p99 [ms]':>10}{'vs chosen':>11}{'failed':>8}")
    base = float(np.median(rows[0][1]))
    for label, ms, failed in rows:
        p50, p99 = np.percentile(ms, [50, 99])
        print(f"  {label:<22}{p50:>10.3f}{p99:>10.3f}{p50 / base:>10.1f}x{failed:>8d}")
    return base


def run() -> None:
    log = logging.getLogger("voltsense")
    level = log.level
    log.setLevel(logging.ERROR)  # failed OSQP cycles are counted below, not logged
    try:
        for n_meas, n_pv in ((6, 2), (18, 4)):
            plants = _plants(n_pv)
            cycles = _cycles(n_meas, plants, N_CYCLES, seed=n_meas)
            rows = []
            for formulation, solver, capability in FORMULATIONS:
                ctrl = RobustController(
                    plants,
                    n_meas,
                    formulation=formulation,  # type: ignore[arg-type]
                    solver=solver,  # type: ignore[arg-type]
                    capability=capability,  # type: ignore[arg-type]
                )
                ms, failed = _time(ctrl, cycles)
                rows.append((f"{formulation}/{solver}/{capability}", ms, failed))
            base = _report(
                f"\n{n_meas} measured nodes, {n_pv} plants, {N_CYCLES} cycles, "
                f"default xi = 2*n_pv (full box)",
                rows,
            )
            partial = []
            for formulation in ("direct", "cvxpy"):
                ctrl = RobustController(plants, n_meas, xi=float(n_pv), formulation=formulation)
                ms, failed = _time(ctrl, cycles)
                partial.append((f"{formulation}/clarabel/soc", ms, failed))
            _report(f"  same cycles, partial budget xi = {n_pv} (z, g variables):", partial)
            print(
                f"  chosen (direct/clarabel/soc) p50 {base:.3f} ms vs the paper's mean cycle "
                f"{PAPER_MEAN_CYCLE_S} s: {PAPER_MEAN_CYCLE_S * 1e3 / base:,.0f}x faster (the "
                "paper's cycle also downloaded measurements and estimated)"
            )
    finally:
        log.setLevel(level)


if __name__ == "__main__":
    run()
