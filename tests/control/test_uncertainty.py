"""Coefficient intervals with the physical sign prior (voltsense.control.uncertainty)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from voltsense.control.uncertainty import deviations, intervals


@pytest.mark.parametrize(
    ("coef", "half_width", "nominal", "lo", "hi", "conflict"),
    [
        (2e-3, 5e-4, 2e-3, 1.5e-3, 2.5e-3, False),  # away from 0: unchanged
        (5.6e-4, 5.7e-4, 5.6e-4, 0.0, 1.13e-3, False),  # issue 9: across 0, cut at 0
        (-1e-4, 3e-4, 0.0, 0.0, 2e-4, False),  # negative estimate, interval reaches 0
        # entirely negative: the data contradict the physics; no lever, bounded harm
        (-5e-4, 2e-4, 0.0, 0.0, 7e-4, True),
        (0.0, 0.0, 0.0, 0.0, 0.0, False),  # a P-only plant's Kq
    ],
)
def test_cut_intervals(
    coef: float, half_width: float, nominal: float, lo: float, hi: float, conflict: bool
) -> None:
    iv = intervals([coef], [half_width], sign_prior=True)
    assert iv.nominal[0] == pytest.approx(nominal, abs=1e-15)
    assert iv.nominal[0] - iv.down[0] == pytest.approx(lo, abs=1e-15)
    assert iv.nominal[0] + iv.up[0] == pytest.approx(hi, abs=1e-15)
    assert bool(iv.conflicts[0]) is conflict


def test_without_the_prior_intervals_are_plain() -> None:
    k = np.array([[5.6e-4, -5e-4]])
    dk = np.array([[5.7e-4, 2e-4]])
    iv = intervals(k, dk, sign_prior=False)
    np.testing.assert_array_equal(iv.nominal, k)
    np.testing.assert_array_equal(iv.up, dk)
    np.testing.assert_array_equal(iv.down, dk)
    assert not iv.conflicts.any()


@settings(max_examples=200, deadline=None, derandomize=True)
@given(
    coef=st.floats(-3e-3, 3e-3),
    half_width=st.floats(0.0, 3e-3),
    du=st.floats(-20.0, 20.0),
)
def test_deviation_is_the_extreme_over_the_interval(
    coef: float, half_width: float, du: float
) -> None:
    """The worst-case push of K·Δu over the cut interval, by its two end points."""
    iv = intervals([coef], [half_width], sign_prior=True)
    lo, hi = iv.nominal - iv.down, iv.nominal + iv.up
    assert iv.up[0] >= 0 and iv.down[0] >= 0
    assert lo[0] >= 0  # a contradicted interval too: [0, |K̂| + ΔK]
    up, down = deviations(iv.up, iv.down, [du])
    ends = np.array([lo[0] * du, hi[0] * du]) - iv.nominal[0] * du
    assert up[0] == pytest.approx(max(ends.max(), 0.0), abs=1e-15)
    assert down[0] == pytest.approx(max(-ends.min(), 0.0), abs=1e-15)
