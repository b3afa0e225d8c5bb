"""Properties of the robust QP on random realistic instances (hypothesis-driven seeds).

References: the cvxpy formulation vs the hand-built standard form (Clarabel, OSQP), the
vertex-enumerated robust QP (no dual variables), brute-force worst cases over the
uncertainty set, a phase-1 feasibility problem for the slack, and the non-robust
controller's violation, worst case plus nominal (issue 9: robust must never do worse on it).

Widths: ``NARROW`` intervals (``ΔK ≤ 0.4 K̂``) and ``WIDE`` ones (``ΔK`` up to 2.5 K̂, so
that many contain 0, where the sign prior and the nominal floor matter).
"""

from __future__ import annotations

import functools

import cvxpy as cp
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from tests.control.reference import (
    budget_vertices,
    cut_intervals,
    nominal_violation,
    objective,
    random_inputs,
    random_plants,
    vertex_robust_qp,
    worst_case_voltages,
)
from voltsense.control import DEFAULT_PENALTY, PlantSpec, RobustController
from voltsense.control.robust import DEFAULT_NOMINAL_WEIGHT

SETTINGS = settings(
    max_examples=25,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow],
    derandomize=True,
)
seeds = st.integers(0, 2**32 - 1)
NARROW = (0.0, 0.4)
WIDE = (0.5, 2.5)
widths = st.sampled_from([NARROW, WIDE])


@functools.cache
def _plants(seed: int, n_pv: int) -> tuple[PlantSpec, ...]:
    return tuple(random_plants(np.random.default_rng(seed), n_pv))


@functools.cache
def _controller(
    plant_seed: int,
    n_pv: int,
    n_meas: int,
    xi: float,
    formulation: str,
    solver: str,
    capability: str,
    sign_prior: bool = True,
    nominal_floor: bool = True,
) -> RobustController:
    """Cached so that later examples exercise the in-place updates of a built controller."""
    return RobustController(
        _plants(plant_seed, n_pv),
        n_meas,
        xi=xi,
        formulation=formulation,
        solver=solver,
        capability=capability,
        sign_prior=sign_prior,
        nominal_floor=nominal_floor,
    )


def _instance(seed: int, plant_seed: int, n_pv: int, n_meas: int, width=NARROW, **kw):
    plants = list(_plants(plant_seed, n_pv))
    return plants, random_inputs(np.random.default_rng(seed), plants, n_meas, width=width, **kw)


shapes = st.tuples(st.integers(0, 3), st.integers(1, 3), st.integers(1, 4))  # plant seed, n_pv, m
budgets = st.sampled_from([0.0, 0.5, 1.0, 1.7, 2.0, 6.0])


@SETTINGS
@given(seed=seeds, shape=shapes, xi_frac=st.sampled_from([0.0, 0.3, 0.5, 1.0]), width=widths)
def test_direct_clarabel_equals_cvxpy(seed: int, shape: tuple, xi_frac: float, width) -> None:
    plant_seed, n_pv, m = shape
    xi = xi_frac * 2 * n_pv
    _, inputs = _instance(seed, plant_seed, n_pv, m, width)
    a = _controller(plant_seed, n_pv, m, xi, "direct", "clarabel", "soc").solve(inputs)
    b = _controller(plant_seed, n_pv, m, xi, "cvxpy", "clarabel", "soc").solve(inputs)
    assert a.status == b.status
    np.testing.assert_allclose(a.p_kw, b.p_kw, atol=5e-4)
    np.testing.assert_allclose(a.q_kvar, b.q_kvar, atol=5e-4)
    np.testing.assert_allclose(a.slack_pu, b.slack_pu, atol=1e-7)


@SETTINGS
@given(seed=seeds, shape=shapes, xi_frac=st.sampled_from([0.0, 0.5, 1.0]))
def test_direct_osqp_equals_cvxpy_polygon(seed: int, shape: tuple, xi_frac: float) -> None:
    """Narrow intervals only: on wide ones OSQP's answers are further than its usual
    ~1e-2 kW from the exact ones (ADMM; not the chosen solver)."""
    plant_seed, n_pv, m = shape
    xi = xi_frac * 2 * n_pv
    _, inputs = _instance(seed, plant_seed, n_pv, m)
    a = _controller(plant_seed, n_pv, m, xi, "direct", "osqp", "polygon").solve(inputs)
    b = _controller(plant_seed, n_pv, m, xi, "cvxpy", "clarabel", "polygon").solve(inputs)
    assert b.ok
    if not a.ok:
        # OSQP (not chosen) stalls at max_iter on some cycles, more often with the nominal
        # floor (docs/control.md: ~5 % before, ~10 % with it on these instances); such a
        # cycle is a reported failure (a fallback), never a wrong answer
        assert a.status == "solver_failed" and "maximum iterations" in a.message
        return
    # OSQP (ADMM, eps 1e-5 + polishing) is the least accurate of the solvers: exact when its
    # polish succeeds, otherwise within a few 1e-2 kW (0.042 kW seen for seed=2, shape
    # (2, 2, 2), xi_frac=1 in a full-suite run, where the first call's polish failed)
    np.testing.assert_allclose(a.p_kw, b.p_kw, atol=5e-2)
    np.testing.assert_allclose(a.q_kvar, b.q_kvar, atol=5e-2)
    np.testing.assert_allclose(a.slack_pu, b.slack_pu, atol=1e-5)


@settings(SETTINGS, max_examples=60)
@given(
    seed=seeds,
    plant_seed=st.integers(0, 3),
    n_pv=st.integers(1, 2),
    m=st.integers(1, 2),
    xi_frac=st.sampled_from([0.0, 0.25, 0.5, 0.85, 1.0, 1.5]),
    width=widths,
    sign_prior=st.booleans(),
)
def test_equals_vertex_enumerated_robust_qp(
    seed: int, plant_seed: int, n_pv: int, m: int, xi_frac: float, width, sign_prior: bool
) -> None:
    """Bertsimas–Sim's dual reformulation (budget nodes) and the box shortcut solve the
    same problem as enumerating the vertices of the uncertainty set (plain or sign-cut
    intervals, with the nominal floor)."""
    plants = list(_plants(plant_seed, n_pv))
    n_uncertain = n_pv + sum(p.q_control for p in plants)  # ξ >= this: box nodes
    xi = min(xi_frac * n_uncertain, 2 * n_pv)
    # voltages near the upper limit, so that the robust constraints bind
    inputs = random_inputs(
        np.random.default_rng(seed), plants, m, v_range=(1.03, 1.06), width=width
    )
    ctrl = _controller(plant_seed, n_pv, m, xi, "direct", "clarabel", "soc", sign_prior)
    res = ctrl.solve(inputs)
    w = DEFAULT_NOMINAL_WEIGHT
    p, q, s = vertex_robust_qp(
        plants, inputs, xi, DEFAULT_PENALTY, sign_prior=sign_prior, nominal_weight=w
    )
    ref = RobustController(plants, m, xi=xi, sign_prior=sign_prior)  # its nominal model
    s_nom_ref = ref._evaluate(ref._clean(inputs)[0], p, q).nominal_slack
    # both are interior-point solutions: where p = p̂ with a zero multiplier they are only
    # ~1e-3 kW accurate (ours is snapped onto p̂ there), so the objectives agree to ~1e-6
    f_ours = objective(
        inputs, res.p_kw, res.q_kvar, res.slack_pu, DEFAULT_PENALTY, res.nominal_slack_pu, w
    )
    f_ref = objective(inputs, p, q, s, DEFAULT_PENALTY, s_nom_ref, w)
    assert f_ours == pytest.approx(f_ref, rel=1e-6, abs=1e-5)
    np.testing.assert_allclose(res.p_kw, p, atol=5e-3)
    np.testing.assert_allclose(res.q_kvar, q, atol=5e-3)
    # where not even the nominal limits can be met, the objective is dominated by the
    # 1e10 kW²/pu nominal penalty and both solutions are ~1e-4 kW apart (~1e-7 pu)
    slack_tol = 3e-7 if s_nom_ref.max() > 1e-6 else 1e-7
    np.testing.assert_allclose(res.slack_pu, s, atol=slack_tol)
    assert res.status == ("optimal_with_slack" if s.max() > 1e-6 else "optimal")


@SETTINGS
@given(seed=seeds, shape=shapes, xi=budgets, width=widths, sign_prior=st.booleans())
def test_protection_is_the_worst_case_over_the_set(
    seed: int, shape: tuple, xi: float, width, sign_prior: bool
) -> None:
    """At the solution, the reported protections (upwards and downwards) equal the
    brute-force worst cases, and the worst-case voltages respect the limits up to the
    reported slack."""
    plant_seed, n_pv, m = shape
    xi = min(xi, 2 * n_pv)
    if 2 * n_pv > 4:
        xi = min(xi, 2.0)  # keep the vertex count small
    plants, inputs = _instance(seed, plant_seed, n_pv, m, width)
    ctrl = _controller(plant_seed, n_pv, m, xi, "direct", "clarabel", "soc", sign_prior)
    res = ctrl.solve(inputs)
    assert res.ok
    hi, lo = worst_case_voltages(plants, inputs, res.p_kw, res.q_kvar, xi, sign_prior=sign_prior)
    np.testing.assert_allclose(hi - res.predicted_vm_pu, res.protection_pu, atol=1e-12)
    np.testing.assert_allclose(res.predicted_vm_pu - lo, res.protection_lower_pu, atol=1e-12)
    assert np.all(hi <= inputs.v_max_pu + res.slack_pu + 1e-9)
    assert np.all(lo >= inputs.v_min_pu - res.slack_pu - 1e-9)


@SETTINGS
@given(seed=seeds, shape=shapes)
def test_robust_costs_at_least_nonrobust(seed: int, shape: tuple) -> None:
    """The robust feasible set is inside the non-robust one: its optimum is never better,
    and with one plant it never delivers more power when the upper limit binds."""
    plant_seed, n_pv, m = shape
    _, inputs = _instance(seed, plant_seed, n_pv, m)
    rob = _controller(plant_seed, n_pv, m, 2.0 * n_pv, "direct", "clarabel", "soc").solve(inputs)
    non = _controller(plant_seed, n_pv, m, 0.0, "direct", "clarabel", "soc").solve(inputs)
    f_rob = objective(inputs, rob.p_kw, rob.q_kvar, rob.slack_pu, DEFAULT_PENALTY)
    f_non = objective(inputs, non.p_kw, non.q_kvar, non.slack_pu, DEFAULT_PENALTY)
    assert f_rob >= f_non - 1e-6 * max(1.0, abs(f_non))
    assert rob.slack_pu.sum() >= non.slack_pu.sum() - 1e-9


@SETTINGS
@given(seed=seeds, shape=shapes, xi=budgets, capability=st.sampled_from(["soc", "polygon"]))
def test_plant_constraints_hold(seed: int, shape: tuple, xi: float, capability: str) -> None:
    plant_seed, n_pv, m = shape
    xi = min(xi, 2 * n_pv)
    plants, inputs = _instance(seed, plant_seed, n_pv, m)
    res = _controller(plant_seed, n_pv, m, xi, "direct", "clarabel", capability).solve(inputs)
    s = np.array([p.s_kva for p in plants])
    zeta = np.array([p.zeta for p in plants])
    qc = np.array([p.q_control for p in plants])
    assert np.all(res.p_kw >= 0)
    assert np.all(res.p_kw <= np.maximum(inputs.p_mpp_kw, 0))
    assert np.all(np.abs(res.q_kvar) <= zeta * res.p_kw + 1e-12)
    assert np.all(res.q_kvar[~qc] == 0)
    assert np.all(res.p_kw**2 + res.q_kvar**2 <= s**2 * (1 + 1e-12))


@SETTINGS
@given(seed=seeds, shape=shapes, xi=st.sampled_from([0.0, 2.0]), width=widths)
def test_slack_only_when_the_limits_cannot_be_met(
    seed: int, shape: tuple, xi: float, width
) -> None:
    """A phase 1 (vertex form) tells whether the hard problem is feasible: slack appears
    exactly when the robust constraints cannot all be met. The violation the controller
    minimises, the robust one plus ``nominal_weight`` times the nominal one (issue 9; 1 by
    default), is then near the least any admissible setpoint achieves."""
    plant_seed, n_pv, m = shape
    xi = min(xi, 2 * n_pv)
    # voltages spread wider so that infeasible cases occur
    plants, inputs = _instance(seed, plant_seed, n_pv, m, width, v_range=(0.95, 1.1))
    res = _controller(plant_seed, n_pv, m, xi, "direct", "clarabel", "soc").solve(inputs)
    min_slack, min_total = _phase1(plants, inputs, xi)
    if min_slack > 1e-6:
        assert res.status == "optimal_with_slack"
    if min_slack < 1e-9:
        assert res.status == "optimal"
    p_hat = np.maximum(inputs.p_mpp_kw, 0)
    s = np.array([p.s_kva for p in plants])
    f_max = float(np.sum(p_hat**2) + np.sum(s**2))
    total = res.slack_pu.sum()
    if xi > 0:
        total += DEFAULT_NOMINAL_WEIGHT * res.nominal_slack_pu.sum()
    assert total <= min_total + f_max / DEFAULT_PENALTY + 1e-7


def _phase1(plants: list[PlantSpec], inputs, xi: float) -> tuple[float, float]:
    """Over all admissible setpoints: the least total slack of the robust voltage
    constraints (sign-cut intervals, the controllers' default) alone, and the least of it
    plus ``DEFAULT_NOMINAL_WEIGHT`` times the nominal violation at the protected nodes."""
    n, m = len(plants), inputs.n_meas
    qc = np.array([p.q_control for p in plants])
    zeta = np.array([p.zeta for p in plants])
    s_kva = np.array([p.s_kva for p in plants])
    p = cp.Variable(n)
    q = cp.Variable(n)
    s = cp.Variable(m, nonneg=True)
    s_nom = cp.Variable(m, nonneg=True)
    dp = p - inputs.p_meas_kw
    dq = q - np.where(qc, inputs.q_meas_kvar, 0)
    cons = [p >= 0, p <= np.maximum(inputs.p_mpp_kw, 0), p <= s_kva]
    cons += [cp.abs(q) <= cp.multiply(zeta, p)]
    cons += [q[j] == 0 for j in range(n) if not qc[j]]
    cons += [cp.norm(cp.hstack([p[j], q[j]])) <= s_kva[j] for j in range(n) if qc[j]]
    kp_n, kp_lo, kp_hi = cut_intervals(inputs.kp_pu_per_kw, inputs.dkp_pu_per_kw, xi > 0)
    kq_n, kq_lo, kq_hi = cut_intervals(inputs.kq_pu_per_kvar, inputs.dkq_pu_per_kvar, xi > 0)
    v_nom = inputs.vm_pu + kp_n @ dp + kq_n @ dq
    cons += [v_nom <= inputs.v_max_pu + s_nom, v_nom >= inputs.v_min_pu - s_nom]
    for i in range(m):
        for d in budget_vertices(2 * n, xi):
            kp = kp_n[i] + np.where(
                d[:n] > 0, d[:n] * (kp_hi[i] - kp_n[i]), d[:n] * (kp_n[i] - kp_lo[i])
            )
            kq = kq_n[i] + np.where(
                d[n:] > 0, d[n:] * (kq_hi[i] - kq_n[i]), d[n:] * (kq_n[i] - kq_lo[i])
            )
            v = inputs.vm_pu[i] + kp @ dp + kq @ dq
            cons += [v <= inputs.v_max_pu[i] + s[i], v >= inputs.v_min_pu[i] - s[i]]
    alone = cp.Problem(cp.Minimize(cp.sum(s)), cons)
    alone.solve(solver=cp.CLARABEL)
    assert alone.status in (cp.OPTIMAL, cp.OPTIMAL_INACCURATE)
    if xi == 0:
        return float(alone.value), float(alone.value)
    both = cp.Problem(cp.Minimize(cp.sum(s) + DEFAULT_NOMINAL_WEIGHT * cp.sum(s_nom)), cons)
    both.solve(solver=cp.CLARABEL)
    assert both.status in (cp.OPTIMAL, cp.OPTIMAL_INACCURATE)
    return float(alone.value), float(both.value)


@pytest.mark.parametrize("xi", [0.5, 1.0, 1.5, 2.0])
def test_four_quadrant_plant_vs_vertex_enumeration(xi: float) -> None:
    """Deterministic companion of the test above, aimed at the Q terms: one four-quadrant
    plant and one P-only plant (J = 3), budget (ξ < 3) nodes, voltages near the limit."""
    plants = [
        PlantSpec("PV1", "B11", 15.0, 0.9, q_control=False),
        PlantSpec("PV2", "B09", 25.0, 0.85, q_control=True),
    ]
    ctrl = RobustController(plants, 2, xi=xi)  # the defaults: sign prior, nominal floor
    w = DEFAULT_NOMINAL_WEIGHT
    for seed in range(8):
        inputs = random_inputs(np.random.default_rng(seed), plants, 2, v_range=(1.03, 1.06))
        res = ctrl.solve(inputs)
        p, q, s = vertex_robust_qp(
            plants, inputs, xi, DEFAULT_PENALTY, sign_prior=True, nominal_weight=w
        )
        s_nom = ctrl._evaluate(ctrl._clean(inputs)[0], p, q).nominal_slack
        f_ours = objective(
            inputs, res.p_kw, res.q_kvar, res.slack_pu, DEFAULT_PENALTY, res.nominal_slack_pu, w
        )
        f_ref = objective(inputs, p, q, s, DEFAULT_PENALTY, s_nom, w)
        assert f_ours == pytest.approx(f_ref, rel=1e-6, abs=1e-5)
        np.testing.assert_allclose(res.q_kvar, q, atol=5e-3)
        np.testing.assert_allclose(res.slack_pu, s, atol=1e-7)


@settings(SETTINGS, max_examples=60)
@given(
    seed=seeds,
    shape=shapes,
    xi_frac=st.sampled_from([0.25, 0.5, 1.0]),
    sign_prior=st.booleans(),
)
def test_violation_never_worse_than_nonrobust(
    seed: int, shape: tuple, xi_frac: float, sign_prior: bool
) -> None:
    """Issue 9: over robust's own uncertainty set, the worst-case violation of its setpoints
    plus ``nominal_weight`` times their nominal violation (summed over nodes) is no larger
    than the same measure of the non-robust controller's setpoints, on random inputs with
    wide intervals (most contain 0) and voltages often beyond the limits. Estimates are
    physical (K̂ >= 0), so both controllers predict with the same nominal model. Brute force
    over the vertices; the nominal violations are recomputed from the inputs."""
    plant_seed, n_pv, m = shape
    xi = xi_frac * 2 * n_pv
    plants, inputs = _instance(
        seed, plant_seed, n_pv, m, (0.0, 2.5), v_range=(0.95, 1.08), kq_range=(0.0, 1.5e-3)
    )
    rob = _controller(plant_seed, n_pv, m, xi, "direct", "clarabel", "soc", sign_prior)
    non = _controller(plant_seed, n_pv, m, 0.0, "direct", "clarabel", "soc")
    a, b = rob.solve(inputs), non.solve(inputs)
    assert a.ok and b.ok
    v_rob = nominal_violation(plants, inputs, a.p_kw, a.q_kvar)
    np.testing.assert_allclose(v_rob, a.nominal_slack_pu, atol=1e-12)

    def measure(p: np.ndarray, q: np.ndarray) -> float:
        hi, lo = worst_case_voltages(plants, inputs, p, q, xi, sign_prior=sign_prior)
        worst = np.maximum(np.maximum(hi - inputs.v_max_pu, inputs.v_min_pu - lo), 0.0)
        nominal = nominal_violation(plants, inputs, p, q)
        return float(worst.sum() + DEFAULT_NOMINAL_WEIGHT * nominal.sum())

    p_hat = np.maximum(inputs.p_mpp_kw, 0)
    s = np.array([p.s_kva for p in plants])
    f_max = float(np.sum(p_hat**2) + np.sum(s**2))
    assert measure(a.p_kw, a.q_kvar) <= measure(b.p_kw, b.q_kvar) + f_max / DEFAULT_PENALTY + 1e-7
