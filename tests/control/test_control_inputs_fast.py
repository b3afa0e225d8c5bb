"""ControlInputs' quick path (every argument already a float64 array of the right shape,
as the control loop passes them, issue 13) builds the same fields as the checks one by one,
and bad inputs given as arrays still raise, naming the problem."""

from __future__ import annotations

import numpy as np
import pytest

from voltsense.control import ControlInputs
from voltsense.control.types import _FIELDS
from voltsense.errors import InputDataError


def _arrays(rng: np.random.Generator, n: int = 4, k: int = 2) -> dict[str, object]:
    return {
        "vm_pu": rng.uniform(0.98, 1.04, n),
        "kp_pu_per_kw": rng.random((n, k)),
        "kq_pu_per_kvar": rng.random((n, k)),
        "dkp_pu_per_kw": rng.random((n, k)),
        "dkq_pu_per_kvar": rng.random((n, k)),
        "p_meas_kw": rng.random(k),
        "q_meas_kvar": rng.random(k),
        "p_mpp_kw": rng.random(k),
        "v_min_pu": 0.96,
        "v_max_pu": 1.04,
        "margin_upper_pu": rng.random(n) * 1e-3,
        "margin_lower_pu": rng.random(n) * 1e-3,
    }


def _as_lists(args: dict[str, object]) -> dict[str, object]:
    return {k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in args.items()}


def test_quick_path_equals_the_checks_one_by_one() -> None:
    rng = np.random.default_rng(1)
    for _ in range(20):
        args = _arrays(rng)
        args["dkp_pu_per_kw"][0, 0] = np.nan  # type: ignore[index]  # NaN is data, not an error
        quick, slow = ControlInputs(**args), ControlInputs(**_as_lists(args))  # type: ignore[arg-type]
        for name in _FIELDS:
            a, b = getattr(quick, name), getattr(slow, name)
            assert a.dtype == b.dtype == np.float64 and a.shape == b.shape, name
            np.testing.assert_array_equal(a, b)
            assert not a.flags.writeable, name


def test_quick_path_copies_its_arguments() -> None:
    args = _arrays(np.random.default_rng(2))
    inputs = ControlInputs(**args)  # type: ignore[arg-type]
    args["kp_pu_per_kw"][:] = 7.0  # type: ignore[index]
    args["margin_upper_pu"][:] = 7.0  # type: ignore[index]
    assert not np.any(inputs.kp_pu_per_kw == 7.0)
    assert not np.any(inputs.margin_upper_pu == 7.0)
    assert args["margin_upper_pu"].flags.writeable  # type: ignore[attr-defined]


@pytest.mark.parametrize(
    ("field", "value", "words"),
    [
        ("dkq_pu_per_kvar", -np.ones((4, 2)), "dkq_pu_per_kvar: must be >= 0"),
        ("margin_lower_pu", -np.ones(4), "margin_lower_pu: must be >= 0"),
        ("margin_upper_pu", np.zeros(3), "margin_upper_pu: shape (3,)"),
        ("kq_pu_per_kvar", np.zeros((4, 3)), "kq_pu_per_kvar: shape (4, 3)"),
        ("p_mpp_kw", np.zeros(3), "p_mpp_kw: shape (3,)"),
    ],
)
def test_bad_arrays_still_raise(field: str, value: np.ndarray, words: str) -> None:
    args = _arrays(np.random.default_rng(3))
    args[field] = value
    with pytest.raises(InputDataError, match=words.replace("(", r"\(").replace(")", r"\)")):
        ControlInputs(**args)  # type: ignore[arg-type]
