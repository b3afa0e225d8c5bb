"""make_controller: names, options, baselines on the same footing."""

from __future__ import annotations

import numpy as np
import pytest

from voltsense.control import (
    CONTROLLER_NAMES,
    ControlInputs,
    LocalSettings,
    PlantSpec,
    RobustController,
    make_controller,
)
from voltsense.errors import ConfigError

PLANTS = [PlantSpec("PV1", "B11", 25.0, 0.9, False), PlantSpec("PV2", "B09", 20.0, 0.9, True)]


def _inputs() -> ControlInputs:
    return ControlInputs(
        vm_pu=[1.045],
        kp_pu_per_kw=[[2e-3, 1e-3]],
        kq_pu_per_kvar=[[4e-4, 3e-4]],
        dkp_pu_per_kw=[[4e-4, 2e-4]],
        dkq_pu_per_kvar=[[1e-4, 1e-4]],
        p_meas_kw=[20.0, 18.0],
        q_meas_kvar=[0.0, 0.0],
        p_mpp_kw=[18.0, 16.0],
        v_min_pu=0.96,
        v_max_pu=1.04,
    )


@pytest.mark.parametrize("name", CONTROLLER_NAMES)
def test_every_name_builds_and_solves(name: str) -> None:
    ctrl = make_controller(name, PLANTS, 1)
    assert ctrl.name == name
    res = ctrl.solve(_inputs())
    assert res.ok and res.p_kw.shape == (2,) and res.solve_ms >= 0


def test_nonrobust_and_oracle_have_zero_budget() -> None:
    for name in ("nonrobust", "oracle"):
        ctrl = make_controller(name, PLANTS, 1)
        assert isinstance(ctrl, RobustController)
        assert np.all(ctrl.xi == 0)
    robust = make_controller("robust", PLANTS, 1)
    assert isinstance(robust, RobustController) and np.all(robust.xi == 4.0)
    assert make_controller("robust", PLANTS, 1, xi=1.5).xi.tolist() == [1.5]  # type: ignore[attr-defined]


def test_none_never_binds() -> None:
    res = make_controller("none", PLANTS, 1).solve(_inputs())
    assert res.status == "passthrough"
    np.testing.assert_array_equal(res.p_kw, [25.0, 20.0])
    np.testing.assert_array_equal(res.q_kvar, [0.0, 0.0])
    assert make_controller("none", PLANTS, 1).local_settings is None


def test_local_carries_its_settings() -> None:
    ctrl = make_controller("local", PLANTS, 1, volt_watt_v_pu=(1.04, 1.06))
    assert ctrl.local_settings is not None
    assert ctrl.local_settings.volt_watt_v_pu == (1.04, 1.06)
    given = LocalSettings(volt_var=False)
    assert make_controller("local", PLANTS, 1, settings=given).local_settings is given
    mapped = make_controller("local", PLANTS, 1, settings={"priority": "active"})
    assert mapped.local_settings is not None and mapped.local_settings.priority == "active"
    assert make_controller("local", PLANTS, 1).local_settings == LocalSettings()
    assert make_controller("robust", PLANTS, 1).local_settings is None


def test_unknown_name() -> None:
    with pytest.raises(ConfigError, match=r"'mpc'.*allowed.*'robust'"):
        make_controller("mpc", PLANTS, 1)


@pytest.mark.parametrize(
    ("name", "options", "bad"),
    [
        ("robust", {"budget": 1.0}, "budget"),
        ("nonrobust", {"xi": 1.0}, "xi"),
        ("oracle", {"xi": 0.0}, "xi"),
        ("nonrobust", {"sign_prior": False}, "sign_prior"),
        ("oracle", {"nominal_floor": False}, "nominal_floor"),
        ("none", {"penalty": 1.0}, "penalty"),
        ("local", {"xi": 1.0}, "xi"),
    ],
)
def test_unknown_options_rejected(name: str, options: dict, bad: str) -> None:
    with pytest.raises(ConfigError, match=f"unknown option '{bad}'"):
        make_controller(name, PLANTS, 1, **options)


def test_local_settings_and_fields_together_rejected() -> None:
    with pytest.raises(ConfigError, match="either settings"):
        make_controller("local", PLANTS, 1, settings=LocalSettings(), priority="active")


def test_options_pass_through_to_the_qp() -> None:
    ctrl = make_controller("oracle", PLANTS, 1, capability="polygon", solver="osqp")
    assert isinstance(ctrl, RobustController) and ctrl.solver == "osqp"
    with pytest.raises(ConfigError, match="penalty"):
        make_controller("robust", PLANTS, 1, penalty=0.0)


def test_robust_defaults_and_issue9_options() -> None:
    """The robust controller cuts its intervals at 0 and floors the nominal prediction by
    default; both can be switched off (the paper's formulation)."""
    robust = make_controller("robust", PLANTS, 1)
    assert isinstance(robust, RobustController)
    assert robust.sign_prior and robust.nominal_floor
    paper = make_controller("robust", PLANTS, 1, sign_prior=False, nominal_floor=False)
    assert isinstance(paper, RobustController)
    assert not paper.sign_prior and not paper.nominal_floor
    weighted = make_controller("robust", PLANTS, 1, nominal_weight=50.0)
    assert isinstance(weighted, RobustController) and weighted.nominal_weight == 50.0
