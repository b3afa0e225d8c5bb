"""RobustController behaviour: ordering of curtailment, capability, slack, NaN and failures."""

from __future__ import annotations

import logging

import numpy as np
import pytest

from tests.control.reference import random_inputs, random_plants
from voltsense.control import ControlInputs, PlantSpec, RobustController
from voltsense.control.standard_form import polygon_facets
from voltsense.errors import ConfigError, InputDataError

PV1 = PlantSpec("PV1", "B11", 25.0, 0.9, q_control=False)
PV2 = PlantSpec("PV2", "B09", 25.0, 0.9, q_control=True)


def _inputs(**kw: object) -> ControlInputs:
    base: dict[str, object] = {
        "vm_pu": [1.045, 1.043],
        "kp_pu_per_kw": [[2.0e-3, 1.0e-3], [1.2e-3, 1.5e-3]],
        "kq_pu_per_kvar": [[4.0e-4, 3.0e-4], [3.0e-4, 5.0e-4]],
        "dkp_pu_per_kw": [[4.0e-4, 2.0e-4], [2.0e-4, 3.0e-4]],
        "dkq_pu_per_kvar": [[1.0e-4, 1.0e-4], [1.0e-4, 1.0e-4]],
        "p_meas_kw": [20.0, 18.0],
        "q_meas_kvar": [0.0, 0.0],
        "p_mpp_kw": [20.0, 18.0],
        "v_min_pu": 0.96,
        "v_max_pu": 1.04,
    }
    base.update(kw)
    return ControlInputs(**base)  # type: ignore[arg-type]


def test_curtailment_grows_with_the_budget() -> None:
    """ξ = 0 ≤ ξ = 1 ≤ ξ = 2 ≤ ξ = 4 (full box) in total curtailment, all satisfying limits."""
    totals = []
    for xi in (0.0, 1.0, 2.0, 4.0):
        res = RobustController([PV1, PV2], 2, xi=xi).solve(_inputs())
        assert res.status == "optimal"
        assert np.all(res.predicted_vm_pu + res.protection_pu <= 1.04 + 1e-9)
        totals.append(38.0 - res.p_kw.sum())
    assert totals == sorted(totals)
    assert totals[-1] > totals[0] + 0.1


def test_single_plant_robust_curtails_more_than_nonrobust() -> None:
    inputs = ControlInputs(
        vm_pu=[1.05],
        kp_pu_per_kw=[[2e-3]],
        kq_pu_per_kvar=[[0.0]],
        dkp_pu_per_kw=[[6e-4]],
        dkq_pu_per_kvar=[[0.0]],
        p_meas_kw=[20.0],
        q_meas_kvar=[0.0],
        p_mpp_kw=[22.0],
        v_min_pu=0.96,
        v_max_pu=1.04,
    )
    rob = RobustController([PV1], 1).solve(inputs)
    non = RobustController([PV1], 1, xi=0.0).solve(inputs)
    assert rob.p_kw[0] < non.p_kw[0]
    assert non.p_kw[0] == pytest.approx(20.0 - 0.01 / 2e-3, abs=1e-5)
    assert rob.p_kw[0] == pytest.approx(20.0 - 0.01 / 1.4e-3, abs=1e-5)


def test_margin_tightens_the_limit() -> None:
    base = RobustController([PV1], 1, xi=0.0)
    kwargs = {
        "vm_pu": [1.045],
        "kp_pu_per_kw": [[2e-3]],
        "kq_pu_per_kvar": [[0.0]],
        "p_meas_kw": [20.0],
        "q_meas_kvar": [0.0],
        "p_mpp_kw": [20.0],
        "v_min_pu": 0.96,
        "v_max_pu": 1.04,
    }
    plain = base.solve(ControlInputs(**kwargs))
    tight = base.solve(ControlInputs(**kwargs, margin_upper_pu=0.002))
    assert plain.predicted_vm_pu[0] == pytest.approx(1.04, abs=1e-8)
    assert tight.predicted_vm_pu[0] == pytest.approx(1.038, abs=1e-8)
    assert tight.p_kw[0] == pytest.approx(plain.p_kw[0] - 1.0, abs=1e-5)


@pytest.mark.parametrize("n_sides", [16, 32, 64])
def test_soc_and_polygon_agree_within_the_polygon_error(n_sides: int) -> None:
    """Rating binding (p̂ > S): P alone, and P with reactive absorption at the rating."""
    _, factor = polygon_facets(n_sides)
    err = 25.0 * (1.0 - factor)
    plant = PlantSpec("PV2", "B09", 25.0, 0.8, q_control=True)
    cases = [
        # no voltage problem: p = S (soc) or S cos(π/N) (polygon), q = 0
        {"vm_pu": [1.0], "kq_pu_per_kvar": [[3e-4]]},
        # voltage problem solved with q at the rating
        {"vm_pu": [1.042], "kq_pu_per_kvar": [[2e-3]]},
    ]
    for case in cases:
        inputs = ControlInputs(
            kp_pu_per_kw=[[1e-4]],
            p_meas_kw=[25.0],
            q_meas_kvar=[0.0],
            p_mpp_kw=[30.0],
            v_min_pu=0.96,
            v_max_pu=1.04,
            **case,
        )
        soc = RobustController([plant], 1, xi=0.0, capability="soc").solve(inputs)
        poly = RobustController([plant], 1, xi=0.0, capability="polygon", n_sides=n_sides).solve(
            inputs
        )
        assert soc.status == poly.status == "optimal"
        assert np.hypot(soc.p_kw[0], soc.q_kvar[0]) == pytest.approx(25.0, abs=1e-5)
        assert np.hypot(poly.p_kw[0], poly.q_kvar[0]) <= 25.0 + 1e-9
        assert abs(np.hypot(poly.p_kw[0], poly.q_kvar[0]) - 25.0) <= err + 1e-6
        assert (
            np.hypot(soc.p_kw[0] - poly.p_kw[0], soc.q_kvar[0] - poly.q_kvar[0]) <= 2 * err + 1e-5
        )


def test_pf_and_p_only_constraints() -> None:
    inputs = _inputs(vm_pu=[1.06, 1.058])  # strong overvoltage: q would like to absorb
    res = RobustController([PV1, PV2], 2).solve(inputs)
    assert res.q_kvar[0] == 0.0
    assert abs(res.q_kvar[1]) <= PV2.zeta * res.p_kw[1] + 1e-12
    assert res.q_kvar[1] < 0  # absorbs at high voltage


def test_slack_reported_when_no_curtailment_can_fix_it() -> None:
    """Slack voltage above the limit at every node: curtail fully, absorb, report s > 0."""
    res = RobustController([PV1, PV2], 2).solve(_inputs(vm_pu=[1.09, 1.09]))
    assert res.status == "optimal_with_slack"
    assert np.all(res.slack_pu > 0)
    np.testing.assert_allclose(res.p_kw, [0.0, 0.0], atol=1e-6)


def test_lower_limit() -> None:
    """Undervoltage: a four-quadrant plant injects reactive power up to its PF limit."""
    res = RobustController([PV1, PV2], 2, xi=0.0).solve(
        _inputs(vm_pu=[0.958, 0.959], p_mpp_kw=[20.0, 18.0])
    )
    assert res.q_kvar[1] > 0
    assert np.all(res.predicted_vm_pu >= 0.96 - 1e-9)
    assert res.status == "optimal"


def test_nan_node_is_dropped_and_logged(caplog: pytest.LogCaptureFixture) -> None:
    ctrl = RobustController([PV1, PV2], 2, xi=0.0)
    with caplog.at_level(logging.WARNING):
        res = ctrl.solve(_inputs(vm_pu=[np.nan, 1.043]))
    assert res.ok and res.dropped_nodes == (0,)
    assert np.isnan(res.predicted_vm_pu[0])
    assert res.predicted_vm_pu[1] <= 1.04 + 1e-9
    assert "left out" in caplog.text
    # the next cycle with full data uses node 0 again
    again = ctrl.solve(_inputs())
    assert again.dropped_nodes == () and again.predicted_vm_pu[0] <= 1.04 + 1e-9


def test_nan_plant_data_is_invalid_input(caplog: pytest.LogCaptureFixture) -> None:
    with caplog.at_level(logging.WARNING):
        res = RobustController([PV1, PV2], 2).solve(_inputs(p_mpp_kw=[np.nan, 18.0]))
    assert res.status == "invalid_input" and not res.ok
    assert np.all(np.isnan(res.p_kw))
    assert "p_mpp_kw[PV1]" in res.message and "PV1" in caplog.text


def test_nan_q_of_a_p_only_plant_is_ignored() -> None:
    res = RobustController([PV1, PV2], 2).solve(_inputs(q_meas_kvar=[np.nan, 0.0]))
    assert res.ok


def test_solver_failure_is_reported_not_raised(
    monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    ctrl = RobustController([PV1, PV2], 2)
    ctrl.solve(_inputs())
    backend = ctrl._backend

    class Broken:
        def update(self, **kwargs: object) -> None:
            raise RuntimeError("numerical trouble")

    monkeypatch.setattr(backend, "_solver", Broken())
    with caplog.at_level(logging.WARNING):
        res = ctrl.solve(_inputs())
    assert res.status == "solver_failed" and not res.ok
    assert "numerical trouble" in res.message and "solver failed" in caplog.text
    # rebuilt on the next cycle
    assert ctrl.solve(_inputs()).status == "optimal"


def test_infinite_data_never_raises() -> None:
    ctrl = RobustController([PV1, PV2], 2)
    res = ctrl.solve(_inputs(kp_pu_per_kw=[[1e30, 1.0e-3], [1.2e-3, 1.5e-3]]))
    assert res.status in ("optimal", "optimal_with_slack", "solver_failed")


def test_updates_match_fresh_controllers() -> None:
    """A controller re-solved 15 times gives what a freshly built one gives each time
    (to the interior-point accuracy, ~1e-4 kW: the updated solver re-equilibrates)."""
    rng = np.random.default_rng(5)
    plants = random_plants(rng, 2)
    kept = RobustController(plants, 3, xi=2.0)
    for _ in range(15):
        inputs = random_inputs(rng, plants, 3)
        a = kept.solve(inputs)
        b = RobustController(plants, 3, xi=2.0).solve(inputs)
        np.testing.assert_allclose(a.p_kw, b.p_kw, atol=5e-4)
        np.testing.assert_allclose(a.q_kvar, b.q_kvar, atol=5e-4)
        np.testing.assert_allclose(a.slack_pu, b.slack_pu, atol=1e-8)


def test_wrong_sizes_raise_input_data_error() -> None:
    ctrl = RobustController([PV1, PV2], 3)
    with pytest.raises(InputDataError, match="n_meas is 2, the controller was built for 3"):
        ctrl.solve(_inputs())


def test_control_inputs_list_every_shape_problem() -> None:
    with pytest.raises(InputDataError) as info:
        ControlInputs(
            vm_pu=[1.0, 1.0],
            kp_pu_per_kw=np.zeros((2, 2)),
            kq_pu_per_kvar=np.zeros((2, 3)),
            dkp_pu_per_kw=-np.ones((2, 2)),
            p_meas_kw=[1.0],
            q_meas_kvar=[0.0, 0.0],
            p_mpp_kw=[1.0, 1.0],
            v_min_pu=[0.96] * 3,
            v_max_pu=1.04,
        )
    text = str(info.value)
    for word in ("kq_pu_per_kvar", "p_meas_kw", "v_min_pu", "dkp_pu_per_kw"):
        assert word in text


def test_invalid_options_are_all_listed() -> None:
    with pytest.raises(ConfigError) as info:
        RobustController(
            [PV1, PV2],
            2,
            xi=5.0,
            penalty=-1.0,
            capability="circle",  # type: ignore[arg-type]
            n_sides=7,
            formulation="magic",  # type: ignore[arg-type]
            solver="gurobi",  # type: ignore[arg-type]
        )
    problems = info.value.problems
    assert len(problems) == 6
    joined = " ".join(problems)
    for word in ("xi", "penalty", "capability", "n_sides", "formulation", "solver"):
        assert word in joined


def test_osqp_needs_polygon() -> None:
    with pytest.raises(ConfigError, match="polygon"):
        RobustController([PV1], 1, solver="osqp")


def test_unknown_keyword_rejected() -> None:
    with pytest.raises(TypeError):
        RobustController([PV1], 1, budget=1.0)  # type: ignore[call-arg]


def test_plant_spec_validation() -> None:
    with pytest.raises(ConfigError) as info:
        PlantSpec("", "B01", -1.0, 1.5)
    assert len(info.value.problems) == 3
    assert PlantSpec("a", "b", 10.0, 1.0).zeta == 0.0
    assert PlantSpec("a", "b", 10.0, 0.8).zeta == pytest.approx(0.75)


def test_box_shortcut_equals_the_dual_form_at_the_threshold() -> None:
    """ξ ≥ J nodes skip z, g (protection Σ ΔK y); just below J the dual form is used:
    the two must meet (the protection is continuous in ξ)."""
    rng = np.random.default_rng(11)
    plants = [PV1, PV2]  # J = n_pv + n_q = 3
    for _ in range(10):
        inputs = random_inputs(rng, plants, 3)
        box = RobustController(plants, 3, xi=3.0)
        dual = RobustController(plants, 3, xi=3.0 - 1e-9)
        assert box._backend.form.n_prot == 0 and dual._backend.form.n_box == 0  # type: ignore[attr-defined]
        a, b = box.solve(inputs), dual.solve(inputs)
        np.testing.assert_allclose(a.p_kw, b.p_kw, atol=5e-4)
        np.testing.assert_allclose(a.q_kvar, b.q_kvar, atol=5e-4)
        np.testing.assert_allclose(a.protection_pu, b.protection_pu, atol=1e-6)


# --- issue 9: intervals that contain zero ------------------------------------------------


def _issue9_inputs(**kw: object) -> ControlInputs:
    """Node B09 over the limit; PV1's effect known (interval away from 0), PV2's not
    (Kp and Kq intervals across 0, the numbers measured in issue 9)."""
    base: dict[str, object] = {
        "vm_pu": [1.045],
        "kp_pu_per_kw": [[4.7e-4, 5.6e-4]],
        "kq_pu_per_kvar": [[0.0, 1.6e-4]],
        "dkp_pu_per_kw": [[2.0e-4, 5.7e-4]],
        "dkq_pu_per_kvar": [[0.0, 1.3e-3]],
        "p_meas_kw": [10.0, 20.0],
        "q_meas_kvar": [0.0, 0.0],
        "p_mpp_kw": [10.0, 20.0],
        "v_min_pu": 0.96,
        "v_max_pu": 1.04,
    }
    base.update(kw)
    return ControlInputs(**base)  # type: ignore[arg-type]


def test_sign_prior_alone_does_not_act() -> None:
    """Hand case `interval_contains_zero_*` with the nominal floor off: the sign-cut worst
    case of a curtailment is flat (no effect), so nothing is curtailed: the floor is needed."""
    inputs = ControlInputs(
        vm_pu=[1.045],
        kp_pu_per_kw=[[5.6e-4]],
        kq_pu_per_kvar=[[0.0]],
        dkp_pu_per_kw=[[5.7e-4]],
        p_meas_kw=[20.0],
        q_meas_kvar=[0.0],
        p_mpp_kw=[20.0],
        v_min_pu=0.96,
        v_max_pu=1.04,
    )
    alone = RobustController([PV1], 1, nominal_floor=False).solve(inputs)
    assert alone.status == "optimal_with_slack"
    assert alone.p_kw[0] == pytest.approx(20.0, abs=1e-2)  # interior point: ~1e-3 kW here
    assert alone.slack_pu[0] == pytest.approx(0.005, abs=1e-9)
    both = RobustController([PV1], 1).solve(inputs)
    assert both.p_kw[0] == pytest.approx(20.0 - 0.005 / 5.6e-4, abs=1e-5)


def test_robust_acts_first_with_the_plant_whose_effect_is_known() -> None:
    """Issue 9 in two plants: the paper's box freezes PV2 (its curtailment may raise the
    voltage in the worst case) and cannot meet the limit with PV1 alone. The defaults
    curtail PV1 fully (each kW provably lowers B09 by >= 2.7e-4 pu) and then PV2/Q until
    the nominal prediction is at the limit."""
    paper = RobustController([PV1, PV2], 1, sign_prior=False, nominal_floor=False)
    old = paper.solve(_issue9_inputs())
    assert old.status == "optimal_with_slack"
    assert old.p_kw[1] == pytest.approx(20.0, abs=1e-3) and old.q_kvar[1] == pytest.approx(0)
    assert old.predicted_vm_pu[0] > 1.04 + 1e-4  # not even the nominal prediction is met
    new = RobustController([PV1, PV2], 1).solve(_issue9_inputs())
    assert new.status == "optimal_with_slack"  # no setpoint *provably* meets the limit
    assert new.p_kw[0] == pytest.approx(0.0, abs=1e-4)
    assert new.predicted_vm_pu[0] == pytest.approx(1.04, abs=1e-9)
    assert new.nominal_slack_pu is not None and new.nominal_slack_pu[0] == pytest.approx(0)
    # 4.7e-3 pu from PV1, the remaining 3e-4 pu from PV2's P and Q (KKT split)
    dp2, q2 = new.p_kw[1] - 20.0, new.q_kvar[1]
    assert 5.6e-4 * dp2 + 1.6e-4 * q2 == pytest.approx(-3e-4, abs=1e-9)
    assert q2 / dp2 == pytest.approx(1.6e-4 / 5.6e-4, rel=1e-3)
    # and the worst case is better than doing nothing: 1.045 − 10·(4.7e-4 − 2e-4)
    assert new.slack_pu[0] == pytest.approx(0.005 - 10 * 2.7e-4, abs=1e-8)
    nonrobust = RobustController([PV1, PV2], 1, xi=0.0).solve(_issue9_inputs())
    assert nonrobust.status == "optimal" and nonrobust.p_kw[0] > 1.0  # spreads the effort


def test_sign_conflicts_are_counted_and_logged_once(caplog: pytest.LogCaptureFixture) -> None:
    """An interval entirely below 0 contradicts the prior: it is read as [0, |K̂| + ΔK], no
    lever (rural1, docs/control.md: a negative Kq made both controllers inject Q above the
    limit)."""
    ctrl = RobustController([PV1, PV2], 2)
    bad = _inputs(kq_pu_per_kvar=[[4.0e-4, -5.0e-4], [3.0e-4, 5.0e-4]])
    with caplog.at_level(logging.WARNING):
        first = ctrl.solve(bad)
        second = ctrl.solve(bad)
    assert first.sign_conflicts == 1 and second.sign_conflicts == 1
    assert ctrl.sign_conflict_cycles == 2
    assert caplog.text.count("entirely negative") == 1
    assert ctrl.solve(_inputs()).sign_conflicts == 0
    # PV2's Kq at node 0 is no lever: the same as an estimate of 0 with that upper bound
    zero = _inputs(
        kq_pu_per_kvar=[[4.0e-4, 0.0], [3.0e-4, 5.0e-4]],
        dkq_pu_per_kvar=[[1.0e-4, 6.0e-4], [1.0e-4, 1.0e-4]],  # [0, 5e-4 + 1e-4]
    )
    same = RobustController([PV1, PV2], 2).solve(zero)
    np.testing.assert_allclose(first.p_kw, same.p_kw, atol=1e-4)
    np.testing.assert_allclose(first.q_kvar, same.q_kvar, atol=1e-4)
    # and no Q is injected on the strength of the negative estimate, unlike the plain one
    plain = RobustController([PV1, PV2], 2, sign_prior=False).solve(bad)
    assert first.q_kvar[1] <= plain.q_kvar[1] + 1e-6


def test_sign_prior_only_where_there_is_an_uncertainty_set() -> None:
    """Nodes with ξ = 0 predict with the estimate as given (a negative one included);
    protected nodes with the estimate moved into the cut interval."""
    kq = [[4.0e-4, -1.0e-4], [3.0e-4, -1.0e-4]]  # PV2's Kq: −1e-4 ± 1e-4 → [0, 0]
    inputs = _inputs(kq_pu_per_kvar=kq, q_meas_kvar=[0.0, 2.0])
    res = RobustController([PV1, PV2], 2, xi=[0.0, 4.0]).solve(inputs)
    dp = res.p_kw - inputs.p_meas_kw
    dq = res.q_kvar - inputs.q_meas_kvar
    raw = inputs.vm_pu + inputs.kp_pu_per_kw @ dp + inputs.kq_pu_per_kvar @ dq
    assert res.predicted_vm_pu[0] == pytest.approx(raw[0], abs=1e-12)
    cut = inputs.vm_pu[1] + inputs.kp_pu_per_kw[1] @ dp  # PV2's Kq moved to 0
    assert res.predicted_vm_pu[1] == pytest.approx(cut, abs=1e-12)
    assert abs(dq[1]) > 1e-3  # so the two differ


def test_issue9_options_validated() -> None:
    with pytest.raises(ConfigError) as info:
        RobustController(
            [PV1],
            1,
            sign_prior="yes",
            nominal_floor=1,
            nominal_weight=0.5,  # type: ignore[arg-type]
        )
    joined = " ".join(info.value.problems)
    for word in ("sign_prior", "nominal_floor", "nominal_weight"):
        assert word in joined
    assert not RobustController([PV1], 1, xi=0.0).nominal_floor  # nothing to floor at ξ = 0


def _trade_case() -> tuple[PlantSpec, ControlInputs]:
    """No setpoint meets the limit; the nominal estimates say that raising P to absorb more Q
    helps a little (K̂q·ζ = 0.434 > K̂p = 0.42 pu/MW), the intervals say it may well hurt
    (Kq in [0, 1.87] after the sign cut). Evaluation day 20/cloudy/1.03 at 08:45:30, on one
    node (docs/control.md, "The floor's weight")."""
    plant = PlantSpec("PV2", "B09", 25.0, 0.85, q_control=True)
    inputs = ControlInputs(
        vm_pu=[1.045],
        kp_pu_per_kw=[[0.42e-3]],
        kq_pu_per_kvar=[[0.70e-3]],
        dkp_pu_per_kw=[[0.05e-3]],
        dkq_pu_per_kvar=[[1.17e-3]],
        p_meas_kw=[5.0],
        q_meas_kvar=[0.0],
        p_mpp_kw=[15.0],
        v_min_pu=0.96,
        v_max_pu=1.04,
    )
    return plant, inputs


def test_no_injection_raised_on_the_nominal_estimate_alone() -> None:
    """With the default weight (the worst-case plus the nominal violation) the controller
    curtails; minimising the nominal violation first (weight 1e3, the earlier default) it
    raised P to the MPP to absorb Q, which the worst case says raises the voltage."""
    plant, inputs = _trade_case()
    default = RobustController([plant], 1).solve(inputs)
    nominal_first = RobustController([plant], 1, nominal_weight=1e3).solve(inputs)
    assert default.status == nominal_first.status == "optimal_with_slack"
    assert default.p_kw[0] == pytest.approx(0.0, abs=1e-4)
    assert nominal_first.p_kw[0] == pytest.approx(15.0, abs=1e-3)
    assert nominal_first.q_kvar[0] < -9.0
    # the worst case of each: the robust slack
    assert default.slack_pu[0] == pytest.approx(1.045 - 0.37e-3 * 5.0 - 1.04, abs=1e-7)
    assert nominal_first.slack_pu[0] > default.slack_pu[0] + 6e-3
    # and the nominal prediction: the trade gains 0.2 mpu on the nominal model
    assert (
        nominal_first.nominal_slack_pu[0]
        < default.nominal_slack_pu[0]
        < (nominal_first.nominal_slack_pu[0] + 3e-4)
    )
