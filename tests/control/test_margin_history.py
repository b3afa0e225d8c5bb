"""The margin's history across the ring's wrap (issue 13: two stretches joined instead of a
modulo fancy-index) is the samples in time order, and the margins follow from it."""

from __future__ import annotations

import numpy as np

from voltsense.control.margin import DisturbanceMargin


def test_wrapped_history_is_in_time_order() -> None:
    rng = np.random.default_rng(8)
    dm = DisturbanceMargin(3, 2, horizon_s=600.0, period_s=30.0, min_windows=5)
    v_all, u_all = [], []
    for block in (17, 250, 301, 29, 400, 1, 30, 599):
        v = 1 + 0.01 * rng.normal(size=(block, 3))
        p, q = rng.normal(size=(block, 2)), rng.normal(size=(block, 2))
        dm.update(v, p, q)
        v_all.append(v)
        u_all.append(np.concatenate([p, q], axis=1))
        n = dm.n_samples
        want_v, want_u = np.concatenate(v_all)[-n:], np.concatenate(u_all)[-n:]
        got_v, got_u = dm.history()
        assert got_v.tobytes() == want_v.tobytes() and got_u.tobytes() == want_u.tobytes()
        assert got_v.flags.c_contiguous and got_u.flags.c_contiguous
        # the margin of a wrapped ring is the margin of the same samples in one stretch
        fresh = DisturbanceMargin(3, 2, horizon_s=600.0, period_s=30.0, min_windows=5)
        fresh.update(want_v, want_u[:, :2], want_u[:, 2:])
        kp, kq = np.full((3, 2), 1e-3), np.full((3, 2), 4e-4)
        a, b = dm.margin(kp, kq), fresh.margin(kp, kq)
        assert a.upper_pu.tobytes() == b.upper_pu.tobytes()
        assert a.lower_pu.tobytes() == b.lower_pu.tobytes()
