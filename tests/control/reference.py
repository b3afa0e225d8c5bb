"""Independent references for the controller tests.

- random realistic instances (seeded numpy generators, driven by hypothesis);
- the Bertsimas–Sim protection by linear programming over the uncertainty set (scipy HiGHS);
- the robust QP written by explicit enumeration of the vertices of the budgeted
  uncertainty set (no ``z``, ``g``, ``y``: a different formulation of the same problem),
  with the sign-cut intervals and the nominal floor written out independently of
  ``voltsense.control.uncertainty`` and the standard form.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import cvxpy as cp
import numpy as np
from scipy.optimize import linprog

from voltsense.control import ControlInputs, PlantSpec


@dataclass
class Instance:
    plants: list[PlantSpec]
    inputs: ControlInputs
    xi: float


def random_plants(rng: np.random.Generator, n_pv: int) -> list[PlantSpec]:
    plants = []
    for j in range(n_pv):
        plants.append(
            PlantSpec(
                name=f"PV{j + 1}",
                bus=f"B{j + 2:02d}",
                s_kva=float(rng.uniform(10.0, 30.0)),
                pf_min=float(rng.choice([0.85, 0.9, 0.95, 1.0])),
                q_control=bool(rng.random() < 0.6),
            )
        )
    return plants


def random_inputs(
    rng: np.random.Generator,
    plants: list[PlantSpec],
    n_meas: int,
    *,
    v_range: tuple[float, float] = (1.0, 1.06),
    width: tuple[float, float] = (0.0, 0.4),
    kq_range: tuple[float, float] = (-5e-4, 1.5e-3),
) -> ControlInputs:
    """Random realistic inputs; half-widths are ``width`` times the coefficients (draw
    ``width`` above 1 for intervals that contain 0, as in issue 9)."""
    n = len(plants)
    s = np.array([p.s_kva for p in plants])
    zeta = np.array([p.zeta for p in plants])
    kp = rng.uniform(2e-4, 4e-3, (n_meas, n))
    kq = rng.uniform(*kq_range, (n_meas, n))
    p_meas = rng.uniform(0.0, 1.0, n) * s
    q_meas = np.where(
        [p.q_control for p in plants],
        rng.uniform(-1.0, 1.0, n) * np.minimum(zeta * p_meas, np.sqrt(s**2 - p_meas**2)),
        rng.uniform(-0.2, 0.2, n),
    )
    return ControlInputs(
        vm_pu=rng.uniform(*v_range, n_meas),
        kp_pu_per_kw=kp,
        kq_pu_per_kvar=kq,
        dkp_pu_per_kw=rng.uniform(*width, (n_meas, n)) * kp,
        dkq_pu_per_kvar=rng.uniform(*width, (n_meas, n)) * np.abs(kq) + 1e-5,
        p_meas_kw=p_meas,
        q_meas_kvar=q_meas,
        p_mpp_kw=rng.uniform(0.0, 1.2, n) * s,
        v_min_pu=0.96,
        v_max_pu=1.04,
    )


def lp_protection(deviation: np.ndarray, budget: float) -> float:
    """max Σ d_j δ_j over {0 ≤ δ ≤ 1, Σ δ ≤ Γ} by linear programming (HiGHS)."""
    d = np.abs(np.asarray(deviation, dtype=float))
    res = linprog(
        -d,
        A_ub=np.ones((1, d.size)),
        b_ub=[budget],
        bounds=[(0.0, 1.0)] * d.size,
        method="highs",
    )
    assert res.status == 0
    return float(-res.fun)


def budget_vertices(n_terms: int, budget: float) -> np.ndarray:
    """Vertices of {δ ∈ [−1, 1]^J : Σ|δ| ≤ Γ} (J small), one per row."""
    budget = min(budget, n_terms)
    whole = math.floor(budget + 1e-12)
    frac = budget - whole
    out = []
    for support in itertools.combinations(range(n_terms), whole):
        for signs in itertools.product((-1.0, 1.0), repeat=whole):
            base = np.zeros(n_terms)
            base[list(support)] = signs
            if frac > 1e-12:
                for t in set(range(n_terms)) - set(support):
                    for sign in (-1.0, 1.0):
                        v = base.copy()
                        v[t] = sign * frac
                        out.append(v)
            else:
                out.append(base)
    return np.array(out) if out else np.zeros((1, n_terms))


def cut_intervals(
    coef: np.ndarray, half_width: np.ndarray, sign_prior: bool
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(nominal, lower end, upper end) of each interval; with the sign prior the interval
    [K̂ − ΔK, K̂ + ΔK] is intersected with K >= 0 and the nominal is the estimate moved into
    the intersection; an interval entirely below 0 (a contradiction) becomes
    [0, |K̂| + ΔK] with nominal 0."""
    lo, hi = coef - half_width, coef + half_width
    nominal = coef.copy()
    if sign_prior:
        contradicted = hi < 0
        hi = np.where(contradicted, np.abs(coef) + half_width, hi)
        lo = np.maximum(lo, 0.0)
        nominal = np.minimum(np.maximum(coef, lo), hi)
    return nominal, lo, hi


def _node_sets(
    plants: list[PlantSpec], inputs: ControlInputs, sign_prior: bool
) -> tuple[np.ndarray, ...]:
    qc = np.array([p.q_control for p in plants])
    kq = np.where(qc, inputs.kq_pu_per_kvar, 0.0)
    dkq = np.where(qc, inputs.dkq_pu_per_kvar, 0.0)
    kp_n, kp_lo, kp_hi = cut_intervals(inputs.kp_pu_per_kw, inputs.dkp_pu_per_kw, sign_prior)
    kq_n, kq_lo, kq_hi = cut_intervals(kq, dkq, sign_prior)
    return kp_n, kp_lo, kp_hi, kq_n, kq_lo, kq_hi


def _vertex_coefficients(nominal: np.ndarray, lo: np.ndarray, hi: np.ndarray, delta: np.ndarray):
    """The coefficient at a vertex δ of the budget set: from the nominal towards hi (δ > 0)
    or towards lo (δ < 0) by the fraction |δ|."""
    return nominal + np.where(delta > 0, delta * (hi - nominal), delta * (nominal - lo))


def vertex_robust_qp(
    plants: list[PlantSpec],
    inputs: ControlInputs,
    xi: float,
    penalty: float,
    *,
    sign_prior: bool = False,
    nominal_weight: float | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The robust QP by vertex enumeration (SOC capability); returns p, q, slack [pu].

    ``sign_prior``: the intervals of :func:`cut_intervals`; ``nominal_weight``: the nominal
    floor (``v + K̂ Δu`` within the limits, slack cost ``nominal_weight · penalty``) at
    every node with ``xi > 0``.
    """
    n = len(plants)
    m = inputs.n_meas
    qc = np.array([p.q_control for p in plants])
    s_kva = np.array([p.s_kva for p in plants])
    zeta = np.array([p.zeta for p in plants])
    p = cp.Variable(n)
    q = cp.Variable(n)
    s = cp.Variable(m, nonneg=True)
    p_hat = np.maximum(inputs.p_mpp_kw, 0.0)
    q_m = np.where(qc, inputs.q_meas_kvar, 0.0)
    dp = p - inputs.p_meas_kw
    dq = q - q_m
    cons = [p >= 0, p <= p_hat, p <= s_kva, cp.abs(q) <= cp.multiply(zeta, p)]
    cons += [q[j] == 0 for j in range(n) if not qc[j]]
    cons += [cp.norm(cp.hstack([p[j], q[j]])) <= s_kva[j] for j in range(n) if qc[j]]
    vertices = budget_vertices(2 * n, xi)
    kp_n, kp_lo, kp_hi, kq_n, kq_lo, kq_hi = _node_sets(plants, inputs, sign_prior and xi > 0)
    for i in range(m):
        for delta in vertices:
            kp = _vertex_coefficients(kp_n[i], kp_lo[i], kp_hi[i], delta[:n])
            kq = _vertex_coefficients(kq_n[i], kq_lo[i], kq_hi[i], delta[n:])
            v = inputs.vm_pu[i] + kp @ dp + kq @ dq
            cons += [v <= inputs.v_max_pu[i] + s[i], v >= inputs.v_min_pu[i] - s[i]]
    objective = cp.sum_squares(p - p_hat) + cp.sum_squares(q) + penalty * cp.sum(s)
    if nominal_weight is not None and xi > 0:
        s_nom = cp.Variable(m, nonneg=True)
        v_nom = inputs.vm_pu + kp_n @ dp + kq_n @ dq
        cons += [v_nom <= inputs.v_max_pu + s_nom, v_nom >= inputs.v_min_pu - s_nom]
        objective = objective + nominal_weight * penalty * cp.sum(s_nom)
    prob = cp.Problem(cp.Minimize(objective), cons)
    prob.solve(solver=cp.CLARABEL)
    assert prob.status in (cp.OPTIMAL, cp.OPTIMAL_INACCURATE), prob.status
    return np.asarray(p.value), np.asarray(q.value), np.asarray(s.value)


def worst_case_voltages(
    plants: list[PlantSpec],
    inputs: ControlInputs,
    p: np.ndarray,
    q: np.ndarray,
    xi: float,
    *,
    sign_prior: bool = False,
) -> tuple[np.ndarray, np.ndarray]:
    """Max and min predicted voltage over the vertices of the uncertainty set."""
    n = len(plants)
    qc = np.array([pl.q_control for pl in plants])
    dp = p - inputs.p_meas_kw
    dq = np.where(qc, q - inputs.q_meas_kvar, 0.0)
    vertices = budget_vertices(2 * n, xi)
    # as in the controller, the sign prior shapes uncertainty sets only (nodes with xi > 0)
    kp_n, kp_lo, kp_hi, kq_n, kq_lo, kq_hi = _node_sets(plants, inputs, sign_prior and xi > 0)
    hi = np.full(inputs.n_meas, -np.inf)
    lo = np.full(inputs.n_meas, np.inf)
    for delta in vertices:
        kp = _vertex_coefficients(kp_n, kp_lo, kp_hi, delta[None, :n])
        kq = _vertex_coefficients(kq_n, kq_lo, kq_hi, delta[None, n:])
        v = inputs.vm_pu + kp @ dp + kq @ dq
        hi = np.maximum(hi, v)
        lo = np.minimum(lo, v)
    return hi, lo


def objective(
    inputs: ControlInputs,
    p: np.ndarray,
    q: np.ndarray,
    slack: np.ndarray,
    penalty: float,
    nominal_slack: np.ndarray | None = None,
    nominal_weight: float = 0.0,
) -> float:
    p_hat = np.maximum(inputs.p_mpp_kw, 0.0)
    extra = 0.0 if nominal_slack is None else nominal_weight * penalty * np.sum(nominal_slack)
    return float(np.sum((p - p_hat) ** 2) + np.sum(q**2) + penalty * np.sum(slack) + extra)


def nominal_violation(
    plants: list[PlantSpec], inputs: ControlInputs, p: np.ndarray, q: np.ndarray
) -> np.ndarray:
    """Violation of the limits by ``v + K̂p Δp + K̂q Δq`` with the inputs' estimates [pu]."""
    qc = np.array([pl.q_control for pl in plants])
    dp = p - inputs.p_meas_kw
    dq = np.where(qc, q - inputs.q_meas_kvar, 0.0)
    v = inputs.vm_pu + inputs.kp_pu_per_kw @ dp + np.where(qc, inputs.kq_pu_per_kvar, 0) @ dq
    return np.maximum(0.0, np.maximum(v - inputs.v_max_pu, inputs.v_min_pu - v))
