"""DisturbanceMargin.update writes a block as slices when it fits the ring, as indices when
it wraps: the history equals one row at a time."""

from __future__ import annotations

import numpy as np

from voltsense.control import DisturbanceMargin


def test_blocks_equal_rows_one_by_one_across_the_wrap() -> None:
    rng = np.random.default_rng(2)
    blocks, rows = DisturbanceMargin(3, 2), DisturbanceMargin(3, 2)
    for size in (30, 7, 1, 29, 3000, 45, 3599, 31, 30):
        v = rng.normal(1.0, 0.01, (size, 3))
        p, q = rng.random((size, 2)), rng.random((size, 2))
        v[rng.random(v.shape) < 0.05] = np.nan
        blocks.update(v, p, q)
        for k in range(size):
            rows.update(v[k], p[k], q[k])
        for a, b in zip(blocks.history(), rows.history(), strict=True):
            np.testing.assert_array_equal(a, b)
        assert blocks.n_samples == rows.n_samples
