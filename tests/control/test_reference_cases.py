"""The robust QP against the hand-solved cases of tests/data/control (closed form / KKT).

A case may give controller ``options`` (e.g. the paper's formulation, ``sign_prior`` and
``nominal_floor`` off) and an expected ``nominal_slack_pu``.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from voltsense.control import ControlInputs, PlantSpec, RobustController

DATA = Path(__file__).resolve().parents[1] / "data" / "control" / "hand_cases.json"
CASES = json.loads(DATA.read_text())["cases"]

BACKENDS = [
    {"formulation": "direct", "solver": "clarabel", "capability": "soc"},
    {"formulation": "direct", "solver": "clarabel", "capability": "polygon"},
    {"formulation": "direct", "solver": "osqp", "capability": "polygon"},
    {"formulation": "cvxpy", "solver": "clarabel", "capability": "soc"},
    {"formulation": "cvxpy", "solver": "osqp", "capability": "polygon"},
]
#: Setpoint tolerance [kW, kvar]: Clarabel's interior point is within ~1e-6 kW here; OSQP
#: (eps 1e-5, then polishing) is exact where the polish succeeds and at its eps where a
#: degenerate vertex defeats it (slack_voltage_too_high_full_curtailment: the nominal row
#: and p >= 0 both active at p = 0).
ATOL_KW = {"clarabel": 1e-5, "osqp": 5e-5}
#: Slack tolerance [pu]: the setpoint tolerance times the cases' coefficients (~2e-3 pu/kW).
ATOL_PU = {"clarabel": 1e-8, "osqp": 1e-7}


def _build(case: dict) -> tuple[list[PlantSpec], ControlInputs]:
    pl = case["plant"]
    plants = [PlantSpec("PV", "B11", pl["s_kva"], pl["pf_min"], pl["q_control"])]
    x = case["inputs"]
    inputs = ControlInputs(
        vm_pu=[x["vm_pu"]],
        kp_pu_per_kw=[[x["kp"]]],
        kq_pu_per_kvar=[[x["kq"]]],
        dkp_pu_per_kw=[[x["dkp"]]],
        dkq_pu_per_kvar=[[x["dkq"]]],
        p_meas_kw=[x["p_meas_kw"]],
        q_meas_kvar=[x["q_meas_kvar"]],
        p_mpp_kw=[x["p_mpp_kw"]],
        v_min_pu=x["v_min_pu"],
        v_max_pu=x["v_max_pu"],
    )
    return plants, inputs


@pytest.mark.parametrize("backend", BACKENDS, ids=lambda b: "-".join(b.values()))
@pytest.mark.parametrize("case", CASES, ids=[c["id"] for c in CASES])
def test_hand_case(case: dict, backend: dict) -> None:
    plants, inputs = _build(case)
    ctrl = RobustController(plants, 1, xi=case["xi"], **backend, **case.get("options", {}))
    result = ctrl.solve(inputs)
    exp = case["expected"]
    assert result.status == exp["status"], result.message
    atol = ATOL_KW[backend["solver"]]
    np.testing.assert_allclose(result.p_kw, [exp["p_kw"]], atol=atol)
    np.testing.assert_allclose(result.q_kvar, [exp["q_kvar"]], atol=atol)
    atol_pu = ATOL_PU[backend["solver"]]
    np.testing.assert_allclose(result.slack_pu, [exp["slack_pu"]], atol=atol_pu)
    if "nominal_slack_pu" in exp:
        assert result.nominal_slack_pu is not None
        np.testing.assert_allclose(result.nominal_slack_pu, [exp["nominal_slack_pu"]], atol=atol_pu)


def test_solving_twice_gives_the_same_answer() -> None:
    """In-place updates: a second solve of the same data repeats the first."""
    case = CASES[1]
    plants, inputs = _build(case)
    ctrl = RobustController(plants, 1, xi=case["xi"])
    first = ctrl.solve(inputs)
    second = ctrl.solve(inputs)
    np.testing.assert_allclose(first.p_kw, second.p_kw, atol=1e-9)
