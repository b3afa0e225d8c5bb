"""The closed-form Bertsimas–Sim protection against LP over the uncertainty set."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from tests.control.reference import budget_vertices, lp_protection
from voltsense.control import protection

deviations = arrays(np.float64, st.integers(1, 6), elements=st.floats(0.0, 10.0, allow_nan=False))


@settings(max_examples=200, deadline=None)
@given(d=deviations, frac=st.floats(0.0, 1.0))
def test_closed_form_equals_lp(d: np.ndarray, frac: float) -> None:
    budget = frac * d.size
    # HiGHS solves to ~1e-7 absolute (primal feasibility tolerance): solve the LP on the
    # deviations scaled to a largest value of 1, so that its tolerance is relative.
    scale = max(float(d.max()), 1e-300)
    tol = 1e-7 * scale * max(1.0, float(d.sum()) / scale)
    expected = lp_protection(d / scale, budget) * scale
    assert protection(d, budget) == pytest.approx(expected, abs=tol)


@settings(max_examples=100, deadline=None)
@given(d=deviations, frac=st.floats(0.0, 1.0))
def test_closed_form_equals_vertex_enumeration(d: np.ndarray, frac: float) -> None:
    budget = frac * d.size
    worst = max(float(np.abs(v) @ d) for v in budget_vertices(d.size, budget))
    assert protection(d, budget) == pytest.approx(worst, abs=1e-9)


def test_hand_values() -> None:
    d = np.array([1.0, 4.0, 2.0])
    assert protection(d, 0.0) == 0.0
    assert protection(d, 1.0) == 4.0
    assert protection(d, 1.5) == 5.0  # 4 + 0.5·2
    assert protection(d, 3.0) == 7.0  # full box: the sum
    assert protection(d, 10.0) == 7.0  # clipped to J
    assert protection(-d, 2.0) == 6.0  # |d| is used


def test_vectorised_over_constraints() -> None:
    d = np.array([[1.0, 4.0, 2.0], [3.0, 0.0, 1.0]])
    np.testing.assert_allclose(protection(d, [1.0, 2.5]), [4.0, 4.0])
    np.testing.assert_allclose(protection(d, 3.0), [7.0, 4.0])


@pytest.mark.parametrize("n_terms", [1, 2, 4, 7])
def test_the_controllers_kept_budget_positions_give_protection_bit_for_bit(n_terms: int) -> None:
    """The robust controller's per-cycle protections (issue 13: positions kept per ``xi``)
    equal :func:`protection`, for budgets at 0, fractional, whole and past ``J``."""
    from voltsense.control.robust import _BudgetTable

    rng = np.random.default_rng(n_terms)
    xi = np.array([0.0, 0.3, 1.0, 1.5, n_terms - 0.5, n_terms, n_terms + 2.0])
    table = _BudgetTable(xi, (2, xi.size, n_terms))
    for _ in range(50):
        dev = rng.exponential(size=(2, xi.size, n_terms)) * (
            rng.random((2, xi.size, n_terms)) > 0.3
        )
        assert np.array_equal(table.protection(dev), protection(dev, xi[None, :]))
