"""The standard form's per-cycle ``A`` and ``b`` (issue 13: one gather, shared terms) equal
the block-by-block construction they replace, bit for bit, at every kind of node."""

from __future__ import annotations

import numpy as np
import pytest

from voltsense.control.standard_form import VOLT_SCALE, CycleData, StandardForm
from voltsense.control.types import PlantSpec

PLANTS = (
    PlantSpec("PV1", "B11", 21.0, 0.9, q_control=False),
    PlantSpec("PV2", "B09", 27.0, 0.85, q_control=True),
    PlantSpec("PV3", "B05", 12.0, 0.9, q_control=True),
)


def _old_a_data(f: StandardForm, d: CycleData) -> np.ndarray:
    c = VOLT_SCALE
    q_cols, box, prot, nom = f.q_plants, f.box_nodes, f.prot, f.nom_nodes
    k_rob_p, k_rob_q = f._robust_coefficients(d)
    kp, kq = c * k_rob_p, c * k_rob_q[:, q_cols]
    kpn, kqn = c * d.kp[nom], c * d.kq[nom][:, q_cols]
    ap, hp = 0.5 * c * (d.kp_up - d.kp_down), 0.5 * c * (d.kp_up + d.kp_down)
    aq = 0.5 * c * (d.kq_up - d.kq_down)[:, q_cols]
    hq = 0.5 * c * (d.kq_up + d.kq_down)[:, q_cols]
    blocks = (
        kp, -kp, kq, -kq, kpn, -kpn, kqn, -kqn,
        hp[box], hp[box], hq[box], hq[box],
        ap[prot], hp[prot], aq[prot], hq[prot], -ap[prot], hp[prot], -aq[prot], hq[prot],
    )  # fmt: skip
    out = f._a_static.copy()
    out[f._a_dynamic] = np.concatenate([blk.ravel() for blk in blocks])
    return out


def _old_b_prot(f: StandardForm, d: CycleData) -> dict[str, np.ndarray]:
    c = VOLT_SCALE
    q_m = d.q_meas_kvar[f.q_plants]
    prot = f.prot
    ap = 0.5 * c * (d.kp_up - d.kp_down)[prot] * d.p_meas_kw[None, :]
    aq = 0.5 * c * (d.kq_up - d.kq_down)[prot][:, f.q_plants] * q_m[None, :]
    return {"p": ap.ravel(), "q": aq.ravel()}


def _data(rng: np.random.Generator, m: int, n: int) -> CycleData:
    nominal = rng.uniform(-1e-4, 2e-3, (m, 2 * n))  # views, as the controller builds them
    up = rng.uniform(0, 1e-3, (m, 2 * n))
    down = rng.uniform(0, 1e-3, (m, 2 * n))
    active = rng.random(m) > 0.2
    return CycleData(
        vm_pu=rng.uniform(0.98, 1.05, m),
        kp=nominal[:, :n],
        kq=nominal[:, n:],
        kp_up=up[:, :n],
        kp_down=down[:, :n],
        kq_up=up[:, n:],
        kq_down=down[:, n:],
        p_meas_kw=rng.uniform(0, 20, n),
        q_meas_kvar=np.array([0.0, *rng.uniform(-5, 5, n - 1)]),
        p_mpp_kw=rng.uniform(0, 25, n),
        v_min_pu=np.full(m, 0.96),
        v_max_pu=np.full(m, 1.04),
        active=active,
    )


@pytest.mark.parametrize("capability", ["soc", "polygon"])
@pytest.mark.parametrize("nominal", [None, 5e5])
def test_cycle_data_equals_the_block_construction(capability: str, nominal: float | None) -> None:
    rng = np.random.default_rng(11)
    m, n = 7, len(PLANTS)
    xi = np.array([0.0, 1.0, 2.5, 5.0, 6.0, 0.5, 3.0])  # none, budget and box nodes
    form = StandardForm(
        PLANTS,
        m,
        xi=xi,
        penalty=1e5,
        nominal_penalty=nominal,
        capability=capability,  # type: ignore[arg-type]
        n_sides=16,
    )
    assert (
        len(form.box_nodes)
        and len(form.prot)
        and len(form.nom_nodes) == (0 if nominal is None else 6)
    )
    for _ in range(20):
        d = _data(rng, m, n)
        assert form.a_data(d).tobytes() == _old_a_data(form, d).tobytes()
        b = form.b_vector(d)
        want = _old_b_prot(form, d)
        assert b[form.r_prot_p["up"].ravel()].tobytes() == want["p"].tobytes()
        assert b[form.r_prot_p["lo"].ravel()].tobytes() == (-want["p"]).tobytes()
        assert b[form.r_prot_q["up"].ravel()].tobytes() == want["q"].tobytes()
        assert b[form.r_prot_q["lo"].ravel()].tobytes() == (-want["q"]).tobytes()
        # the shared terms follow the data: a second cycle's data is not the first's
        other = _data(rng, m, n)
        assert form.a_data(other).tobytes() == _old_a_data(form, other).tobytes()
