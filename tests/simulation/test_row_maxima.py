"""The cycles table's per-cycle maxima in one call equal them one record at a time."""

from __future__ import annotations

import warnings

import numpy as np

from voltsense.simulation.engine import _row_maxima


def _one_by_one(rows):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        return [float(np.nanmax(r)) if r.size else 0.0 for r in rows]


def test_equal_sizes_in_one_call_and_mixed_sizes_row_by_row() -> None:
    rng = np.random.default_rng(4)
    rows = [rng.normal(size=6) for _ in range(50)]
    rows[3][2] = np.nan
    assert _row_maxima(rows) == _one_by_one(rows)
    mixed = [*rows[:5], np.zeros(0), rng.normal(size=2)]
    assert _row_maxima(mixed) == _one_by_one(mixed)
    assert _row_maxima([]) == []
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # an all-NaN row (a fallback cycle) is NaN, silently
        got = _row_maxima([np.full(3, np.nan), np.ones(3)])
        mixed_nan = _row_maxima([np.full(2, np.nan), np.ones(3)])
    assert np.isnan(got[0]) and got[1] == 1.0
    assert np.isnan(mixed_nan[0]) and mixed_nan[1] == 1.0
