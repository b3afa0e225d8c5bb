"""ControlLoop._latest: the shortcut for a complete newest row gives the general answer."""

from __future__ import annotations

import numpy as np

from voltsense.loop.control_loop import ControlLoop


def _reference(values: np.ndarray) -> np.ndarray:
    out = np.full(values.shape[1], np.nan)
    for j in range(values.shape[1]):
        finite = np.flatnonzero(np.isfinite(values[:, j]))
        if finite.size:
            out[j] = values[finite[-1], j]
    return out


def test_latest_equals_the_column_by_column_answer() -> None:
    rng = np.random.default_rng(5)
    for rows in (0, 1, 2, 30):
        for share in (0.0, 0.3, 1.0):
            values = rng.normal(size=(rows, 6))
            values[rng.random(values.shape) < share] = np.nan
            got = ControlLoop._latest(None, values)  # type: ignore[arg-type]
            np.testing.assert_array_equal(got, _reference(values))
            if rows:
                values[-1] = 9.0
                got = ControlLoop._latest(None, values)  # type: ignore[arg-type]
                assert np.all(got == 9.0)
                values[-1, 0] = 8.0  # a copy, not a view of the window's row
                assert got[0] == 9.0
