"""deliver_injection without nan_to_num/clip (issue 13) gives the same bytes as the formula
written with them, and a per-plant setpoint broadcast along a block equals the block."""

from __future__ import annotations

import numpy as np

from voltsense.actuation.simulated import deliver_injection


def _reference(p_set, q_set, p_av, s, pf, q_ok):
    p_set = np.nan_to_num(np.asarray(p_set, dtype=float), nan=0.0, posinf=np.inf)
    q_set = np.nan_to_num(np.asarray(q_set, dtype=float), nan=0.0, posinf=0.0, neginf=0.0)
    p_av = np.nan_to_num(np.asarray(p_av, dtype=float), nan=0.0, posinf=0.0)
    p = np.maximum(np.minimum(np.minimum(p_set, p_av), s), 0.0)
    zeta = np.sqrt(1.0 - pf**2) / pf
    q_max = np.where(q_ok, np.minimum(np.sqrt(np.maximum(s**2 - p**2, 0.0)), zeta * p), 0.0)
    return p, np.clip(q_set, -q_max, q_max) + 0.0


def _with_specials(rng, shape, low, high):
    x = rng.uniform(low, high, shape)
    for value, share in ((np.nan, 0.1), (np.inf, 0.1), (-np.inf, 0.05), (-0.0, 0.05)):
        x[rng.random(shape) < share] = value
    return x


def test_bytes_equal_the_nan_to_num_formula_with_nan_inf_and_negative_zero():
    rng = np.random.default_rng(13)
    s = np.array([30.0, 20.0, 5.0])
    pf = np.array([0.9, 0.95, 1.0])
    q_ok = np.array([True, False, True])
    for _ in range(200):
        p_set = _with_specials(rng, (30, 3), -5.0, 40.0)
        q_set = _with_specials(rng, (30, 3), -25.0, 25.0)
        p_av = _with_specials(rng, (30, 3), -1.0, 35.0)
        got = deliver_injection(p_set, q_set, p_av, s_kva=s, pf_min=pf, q_capable=q_ok)
        want_p, want_q = _reference(p_set, q_set, p_av, s, pf, q_ok)
        assert got.p_kw.tobytes() == want_p.tobytes()
        assert got.q_kvar.tobytes() == want_q.tobytes()


def test_per_plant_setpoints_broadcast_along_the_block():
    rng = np.random.default_rng(7)
    s, pf, q_ok = np.array([30.0, 20.0]), np.array([0.9, 0.95]), np.array([True, True])
    cap, q_set = np.array([12.0, np.inf]), np.array([-3.0, 4.0])
    p_av = rng.uniform(0.0, 35.0, (30, 2))
    one = deliver_injection(cap, q_set, p_av, s_kva=s, pf_min=pf, q_capable=q_ok)
    block = deliver_injection(
        np.broadcast_to(cap, (30, 2)),
        np.broadcast_to(q_set, (30, 2)),
        p_av,
        s_kva=s,
        pf_min=pf,
        q_capable=q_ok,
    )
    assert one.p_kw.shape == (30, 2)
    assert one.p_kw.tobytes() == block.p_kw.tobytes()
    assert one.q_kvar.tobytes() == block.q_kvar.tobytes()
