"""The robust voltage-control QP in solver standard form, built once, updated per cycle.

Standard form (Clarabel's): minimise ``½ xᵀPx + cᵀx`` subject to ``Ax + s = b``,
``s ∈ K`` with ``K`` = nonnegative orthant (``Ax ≤ b`` rows) × second-order cones (one
``(S_j, p_j, q_j)`` cone per four-quadrant plant when ``capability="soc"``). With
``capability="polygon"`` every constraint is linear and the same data is an OSQP QP
(``l = −∞``, ``u = b``).

The sparsity pattern of ``A`` never changes; each cycle only the values of the
coefficient blocks (``K̂p``, ``K̂q`` and the half-widths), the right-hand side ``b`` and the
linear cost ``c`` are rewritten, so solvers can update their factorisation in place.

Each coefficient's interval is ``[K̂ − down, K̂ + up]`` (:mod:`voltsense.control.uncertainty`:
symmetric, ``up = down = ΔK``, or cut by the sign prior). Written with its asymmetry
``a = (up − down)/2`` and mean half-width ``h = (up + down)/2``, a term's worst-case push is
linear in ``Δu`` and ``y ≥ |Δu|``: ``a Δu + h y`` upwards and ``−a Δu + h y`` downwards
(exact at ``y = |Δu|``: ``up·max(Δu, 0) + down·max(−Δu, 0)`` and the mirror image).

Variables ``x`` (in this order): ``p`` [kW] (n_pv), ``q`` [kvar] (one per four-quadrant
plant), ``yp`` [kW], ``yq`` [kvar], ``z↑, z↓`` [mpu] (per budget node), ``gp↑, gp↓`` [mpu]
(per budget node × plant), ``gq↑, gq↓`` [mpu] (per budget node × four-quadrant plant),
``s`` [mpu] (n_meas), ``s_nom`` [mpu / weight] (per protected node, with the nominal floor;
in units of ``1/weight`` mpu, ``weight = nominal_penalty/penalty``, so that its cost per
unit is the robust slack's: the same problem without a huge multiplier on ``s_nom ≥ 0``,
which made OSQP stall). Voltages are written in milli-pu (``VOLT_SCALE = 1000``) so that
``K`` entries (~1e-3 pu/kW) become ~1.

Three kinds of node, by their budget ``ξ_i`` against the number of coefficients that can
move the voltage, ``J = n_pv + n_q`` (a P-only plant's ``Kq`` multiplies ``Δq = 0``):

- ``ξ_i = 0``: no protection;
- ``0 < ξ_i < J`` (*budget* nodes): Bertsimas–Sim's dual, one ``(z, g)`` per side (upper and
  lower limit), since the worst-case deviations differ by side when ``up ≠ down``;
- ``ξ_i ≥ J`` (*box* nodes, the default ``ξ = 2 n_pv``): every coefficient at its worst,
  which for a box is the recentred box: centre ``K̂ + a``, half-width ``h``, so the
  protection ``Σ h y`` is written into the voltage rows directly (no ``z``, ``g``).

``y`` exists only if some node is protected.

Rows (docs/method.md, errata applied: one protection term per coefficient)::

    v + K̂p Δp + K̂q Δq + ξ z↑ + Σ gp↑ + Σ gq↑ − s ≤ v_max                    (budget nodes)
   −v − K̂p Δp − K̂q Δq + ξ z↓ + Σ gp↓ + Σ gq↓ − s ≤ −v_min
    ±(v + (K̂p + ap) Δp + (K̂q + aq) Δq) + Σ hp yp + Σ hq yq − s ≤ ±v_lim       (box nodes)
    ap Δp + hp yp − z↑ − gp↑ ≤ 0,   −ap Δp + hp yp − z↓ − gp↓ ≤ 0           (and for q)
    ±(v + K̂p Δp + K̂q Δq) − s_nom/weight ≤ ±v_lim   (nominal floor, protected nodes)
    ±Δp − yp ≤ 0,  ±Δq − yq ≤ 0
    −p ≤ 0,  p ≤ min(p̂, S),  ±q − ζ p ≤ 0
    −z ≤ 0, −g ≤ 0, −s ≤ 0, −s_nom ≤ 0
    polygon facets cos θ p + sin θ q ≤ S cos(π/N)    or    ‖(p, q)‖ ≤ S (cone)

Objective: ``Σ (p − p̂)² + Σ q² + penalty·Σ s + nominal_penalty·Σ s_nom + ε (Σ y + Σ z +
Σ g)`` where the tiny ``ε`` keeps the auxiliary variables bounded (they are otherwise free
along directions of zero cost, e.g. ``y`` when the half-widths are 0); its effect on
``p, q`` is below 1e-6 kW.

**Nominal floor** (issue 9). When the robust rows cannot be met (an interval contains 0: no
action provably lowers the voltage), the slack penalty alone may prefer doing nothing. The
nominal rows make the controller meet the non-robust prediction as well; with
``nominal_penalty = penalty`` (the default) it minimises the sum of the two violations, with
``nominal_penalty ≫ penalty`` the nominal one first (never worse than the non-robust
controller's). Where the robust rows hold the
nominal ones hold too (the nominal is inside the interval), so nothing else changes.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray

from voltsense.control.types import PlantSpec

__all__ = ["VOLT_SCALE", "Capability", "CycleData", "StandardForm", "polygon_facets"]

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.intp]
Capability = Literal["soc", "polygon"]

VOLT_SCALE = 1000.0
"""Voltages, protection and slack are written in milli-pu inside the solver."""

AUX_COST = 1e-6
"""Linear cost ε on the auxiliary variables y, z, g [kW² per kW or per mpu]."""

INACTIVE_RHS_MPU = 1.0e3
"""Right-hand side given to the voltage rows of a node left out (1 pu: never binding)."""


_DYNAMIC_KEYS = (
    "kp_up", "kp_lo", "kq_up", "kq_lo", "kpn_up", "kpn_lo", "kqn_up", "kqn_lo",
    "box_p_up", "box_p_lo", "box_q_up", "box_q_lo",
    "dp_p_up", "dp_y_up", "dq_q_up", "dq_y_up",
    "dp_p_lo", "dp_y_lo", "dq_q_lo", "dq_y_lo",
)  # fmt: skip
"""Entries of ``A`` rewritten every cycle, in the order :meth:`StandardForm.a_data` builds them."""


def polygon_facets(n_sides: int) -> tuple[FloatArray, float]:
    """Facet normal angles covering ``p ≥ 0`` of a regular ``n_sides``-gon inscribed in the circle.

    Parameters
    ----------
    n_sides : int
        Number of sides of the full polygon (even, >= 4).

    Returns
    -------
    angles : ndarray
        Normal angles θ_k [rad] in ``[−π/2, π/2]``: facets ``cos θ p + sin θ q ≤ S cos(π/N)``.
    factor : float
        ``cos(π/N)``: the facet offset relative to ``S``. The polygon lies inside the disc
        of radius ``S`` and contains the disc of radius ``S cos(π/N)``: its largest error is
        ``S (1 − cos(π/N))``.
    """
    half = n_sides // 2
    angles = np.asarray(-np.pi / 2 + np.arange(half + 1) * (np.pi / half), dtype=np.float64)
    return angles, float(np.cos(np.pi / n_sides))


@dataclass(frozen=True, eq=False)
class CycleData:
    """One cycle's numbers, already cleaned (NaN nodes zeroed and marked inactive).

    Coefficient intervals are ``[k − k_down, k + k_up]`` (symmetric without the sign prior).
    """

    vm_pu: FloatArray
    kp: FloatArray  # (n_meas, n_pv) nominal [pu/kW]
    kq: FloatArray  # (n_meas, n_pv) nominal [pu/kvar]
    kp_up: FloatArray  # half-widths above / below the nominal
    kp_down: FloatArray
    kq_up: FloatArray
    kq_down: FloatArray
    p_meas_kw: FloatArray
    q_meas_kvar: FloatArray  # zero for P-only plants
    p_mpp_kw: FloatArray  # >= 0
    v_min_pu: FloatArray  # effective (margin-tightened)
    v_max_pu: FloatArray
    active: NDArray[np.bool_]  # (n_meas,) nodes whose constraints are enforced


@dataclass(frozen=True, eq=False)
class _Terms:
    """A cycle's coefficient terms shared by ``A`` and ``b``: the robust rows' coefficients
    (all plants) and the intervals' asymmetry ``a`` and half-width ``h`` in mpu per unit
    (``a`` and ``h`` of the four-quadrant plants only for Q)."""

    k_rob_p: FloatArray
    k_rob_q: FloatArray
    ap: FloatArray
    hp: FloatArray
    aq: FloatArray
    hq: FloatArray


class StandardForm:
    """Fixed-pattern standard-form data of the robust QP for given plants and nodes.

    Parameters
    ----------
    plants : sequence of PlantSpec
    n_meas : int
    xi : (n_meas,) budgets in ``[0, 2 n_pv]``
    penalty : float
        Cost of robust voltage slack [kW² per pu].
    nominal_penalty : float or None
        Cost of nominal voltage slack [kW² per pu] at the protected (``ξ > 0``) nodes; None:
        no nominal floor.
    capability : {"soc", "polygon"}
    n_sides : int
        Sides of the capability polygon (``capability="polygon"``).
    """

    def __init__(
        self,
        plants: tuple[PlantSpec, ...],
        n_meas: int,
        *,
        xi: FloatArray,
        penalty: float,
        nominal_penalty: float | None = None,
        capability: Capability,
        n_sides: int,
    ) -> None:
        self.plants = plants
        self.n_meas = m = n_meas
        self.n_pv = n = len(plants)
        self.q_plants: IntArray = np.array(
            [j for j, pl in enumerate(plants) if pl.q_control], dtype=np.intp
        )
        self.n_q = nq = len(self.q_plants)
        self.capability = capability
        self.s_kva = np.array([pl.s_kva for pl in plants])
        self.zeta = np.array([pl.zeta for pl in plants])

        # only nodes with xi > 0 get protection variables; y only if some node has them
        xi = np.asarray(xi, dtype=np.float64)
        n_uncertain = n + nq  # coefficients whose Δu can be non-zero (Δq = 0 if P-only)
        self.box_nodes: IntArray = np.flatnonzero(xi >= n_uncertain).astype(np.intp)
        self.prot: IntArray = np.flatnonzero((xi > 0) & (xi < n_uncertain)).astype(np.intp)
        self.n_box = mb = len(self.box_nodes)
        self.n_prot = mr = len(self.prot)
        self.has_y = bool(mr or mb)
        self.nom_nodes: IntArray = (
            np.flatnonzero(xi > 0).astype(np.intp)
            if nominal_penalty is not None
            else np.zeros(0, dtype=np.intp)
        )
        self.n_nom = mn = len(self.nom_nodes)
        ny, nyq = (n, nq) if self.has_y else (0, 0)
        xi_r = xi[self.prot]

        # variable offsets
        self.o_p = 0
        self.o_q = self.o_p + n
        self.o_yp = self.o_q + nq
        self.o_yq = self.o_yp + ny
        self.o_z = {"up": self.o_yq + nyq}
        self.o_z["lo"] = self.o_z["up"] + mr
        self.o_gp = {"up": self.o_z["lo"] + mr}
        self.o_gp["lo"] = self.o_gp["up"] + mr * n
        self.o_gq = {"up": self.o_gp["lo"] + mr * n}
        self.o_gq["lo"] = self.o_gq["up"] + mr * nq
        self.o_s = self.o_gq["lo"] + mr * nq
        self.o_sn = self.o_s + m
        self.n_x = self.o_sn + mn
        self._nominal_unit = penalty / nominal_penalty if nominal_penalty else 1.0

        rows: list[IntArray] = []
        cols: list[IntArray] = []
        vals: list[FloatArray] = []
        self._n_rows = 0

        def add(r: object, cc: object, v: object) -> int:
            """Append entries (rows r, columns cc, values v, broadcast together)."""
            r_arr, c_arr = np.broadcast_arrays(
                np.asarray(r, dtype=np.intp), np.asarray(cc, dtype=np.intp)
            )
            v_arr = np.broadcast_to(np.asarray(v, dtype=np.float64), r_arr.shape)
            start = sum(len(x) for x in rows)
            rows.append(r_arr.ravel())
            cols.append(c_arr.ravel())
            vals.append(v_arr.ravel().copy())
            return start

        def new_rows(k: int) -> IntArray:
            out = np.arange(self._n_rows, self._n_rows + k, dtype=np.intp)
            self._n_rows += k
            return out

        ii = np.arange(m)
        rr = np.arange(mr)
        jj = np.arange(n)
        kk = np.arange(nq)
        grid_i, grid_j = np.meshgrid(ii, jj, indexing="ij")  # (m, n)
        grid_iq, grid_k = np.meshgrid(ii, kk, indexing="ij")  # (m, nq)
        grid_r, grid_rj = np.meshgrid(rr, jj, indexing="ij")  # (mr, n)
        grid_rq, grid_rk = np.meshgrid(rr, kk, indexing="ij")  # (mr, nq)
        grid_n, grid_nj = np.meshgrid(np.arange(mn), jj, indexing="ij")  # (mn, n)
        grid_nq, grid_nk = np.meshgrid(np.arange(mn), kk, indexing="ij")  # (mn, nq)

        # voltage rows: upper then lower. The coefficients are written per cycle (sign + for
        # "up", − for "lo"): K̂ at budget nodes, the recentred K̂ + a at box nodes, whose
        # protection h·y sits in the same rows
        self.r_up = new_rows(m)
        self.r_lo = new_rows(m)
        self._pos: dict[str, int] = {}
        for r_block, tag in ((self.r_up, "up"), (self.r_lo, "lo")):
            self._pos[f"kp_{tag}"] = add(r_block[grid_i], self.o_p + grid_j, 0.0)
            self._pos[f"kq_{tag}"] = add(r_block[grid_iq], self.o_q + grid_k, 0.0)
            r_prot = r_block[self.prot]
            add(r_prot, self.o_z[tag] + rr, xi_r)
            add(r_prot[grid_r], self.o_gp[tag] + grid_r * n + grid_rj, 1.0)
            add(r_prot[grid_rq], self.o_gq[tag] + grid_rq * nq + grid_rk, 1.0)
            r_box = r_block[self.box_nodes][:, None]
            self._pos[f"box_p_{tag}"] = add(r_box, self.o_yp + jj[None, :], 0.0)
            self._pos[f"box_q_{tag}"] = add(r_box, self.o_yq + kk[None, :], 0.0)
            add(r_block, self.o_s + ii, -1.0)
        # nominal floor at the protected nodes: ±(v + K̂ Δu) − s_nom/weight <= ±v_lim
        self.r_nom_up = new_rows(mn)
        self.r_nom_lo = new_rows(mn)
        for r_block, tag in ((self.r_nom_up, "up"), (self.r_nom_lo, "lo")):
            self._pos[f"kpn_{tag}"] = add(r_block[grid_n], self.o_p + grid_nj, 0.0)
            self._pos[f"kqn_{tag}"] = add(r_block[grid_nq], self.o_q + grid_nk, 0.0)
            add(r_block, self.o_sn + np.arange(mn), -self._nominal_unit)
        # protection rows of budget nodes, per side: ±a Δu + h y − z − g <= 0
        self.r_prot_p: dict[str, IntArray] = {}
        self.r_prot_q: dict[str, IntArray] = {}
        for tag in ("up", "lo"):
            r_p = self.r_prot_p[tag] = new_rows(mr * n).reshape(mr, n)
            self._pos[f"dp_p_{tag}"] = add(r_p, self.o_p + grid_rj, 0.0)
            self._pos[f"dp_y_{tag}"] = add(r_p, self.o_yp + grid_rj, 0.0)
            add(r_p, self.o_z[tag] + grid_r, -1.0)
            add(r_p, self.o_gp[tag] + grid_r * n + grid_rj, -1.0)
            r_q = self.r_prot_q[tag] = new_rows(mr * nq).reshape(mr, nq)
            self._pos[f"dq_q_{tag}"] = add(r_q, self.o_q + grid_rk, 0.0)
            self._pos[f"dq_y_{tag}"] = add(r_q, self.o_yq + grid_rk, 0.0)
            add(r_q, self.o_z[tag] + grid_rq, -1.0)
            add(r_q, self.o_gq[tag] + grid_rq * nq + grid_rk, -1.0)
        # |Δp| <= yp, |Δq| <= yq
        jy, ky = np.arange(ny), np.arange(nyq)
        self.r_yp_pos = new_rows(ny)
        add(self.r_yp_pos, self.o_p + jy, 1.0)
        add(self.r_yp_pos, self.o_yp + jy, -1.0)
        self.r_yp_neg = new_rows(ny)
        add(self.r_yp_neg, self.o_p + jy, -1.0)
        add(self.r_yp_neg, self.o_yp + jy, -1.0)
        self.r_yq_pos = new_rows(nyq)
        add(self.r_yq_pos, self.o_q + ky, 1.0)
        add(self.r_yq_pos, self.o_yq + ky, -1.0)
        self.r_yq_neg = new_rows(nyq)
        add(self.r_yq_neg, self.o_q + ky, -1.0)
        add(self.r_yq_neg, self.o_yq + ky, -1.0)
        # 0 <= p <= min(p̂, S)
        self.r_p_lo = new_rows(n)
        add(self.r_p_lo, self.o_p + jj, -1.0)
        self.r_p_hi = new_rows(n)
        add(self.r_p_hi, self.o_p + jj, 1.0)
        # power factor: ±q − ζ p <= 0
        zeta_q = self.zeta[self.q_plants]
        self.r_pf_pos = new_rows(nq)
        add(self.r_pf_pos, self.o_q + kk, 1.0)
        add(self.r_pf_pos, self.o_p + self.q_plants, -zeta_q)
        self.r_pf_neg = new_rows(nq)
        add(self.r_pf_neg, self.o_q + kk, -1.0)
        add(self.r_pf_neg, self.o_p + self.q_plants, -zeta_q)
        # nonnegativity of z, g, s, s_nom (y >= |Δu| >= 0 already)
        nonneg_cols = np.arange(self.o_z["up"], self.n_x)
        self.r_nonneg = new_rows(len(nonneg_cols))
        add(self.r_nonneg, nonneg_cols, -1.0)
        # capability
        b_static = np.zeros(0)
        self.polygon_factor = 1.0
        if capability == "polygon":
            angles, factor = polygon_facets(n_sides)
            self.polygon_factor = factor
            n_f = len(angles)
            self.r_facets = new_rows(nq * n_f).reshape(nq, n_f)
            add(self.r_facets, (self.o_p + self.q_plants)[:, None], np.cos(angles)[None, :])
            add(self.r_facets, (self.o_q + kk)[:, None], np.sin(angles)[None, :])
            b_static = (self.s_kva[self.q_plants][:, None] * factor * np.ones(n_f)).ravel()
        self.n_linear = self._n_rows
        self.cone_sizes: list[int] = []
        if capability == "soc":
            for k, j in enumerate(self.q_plants):
                r = new_rows(3)
                add(r[1:], [self.o_p + j, self.o_q + k], -1.0)
                self.cone_sizes.append(3)
                b_static = np.concatenate([b_static, [self.s_kva[j], 0.0, 0.0]])
        self.n_rows = self._n_rows
        self._b_static_tail = b_static

        all_rows = np.concatenate(rows)
        all_cols = np.concatenate(cols)
        vals_all = np.concatenate(vals)
        order = np.lexsort((all_rows, all_cols))  # CSC order: by column, then row
        key = all_cols[order] * self.n_rows + all_rows[order]
        if np.any(np.diff(key) == 0):  # pragma: no cover - construction bug guard
            raise AssertionError("duplicate entries in the standard form")
        # built from (data, indices, indptr) so explicit zeros stay in the pattern
        indptr = np.searchsorted(all_cols[order], np.arange(self.n_x + 1))
        self.A = sp.csc_matrix(
            (vals_all[order].copy(), all_rows[order].copy(), indptr),
            shape=(self.n_rows, self.n_x),
        )
        # the per-cycle entries, as positions in A.data (CSC order), in _DYNAMIC_KEYS order
        sizes = {
            "kp": m * n, "kq": m * nq, "kpn": mn * n, "kqn": mn * nq,
            "box_p": mb * n, "box_q": mb * nq,
            "dp_p": mr * n, "dp_y": mr * n, "dq_q": mr * nq, "dq_y": mr * nq,
        }  # fmt: skip
        csc_position = np.empty_like(order)
        csc_position[order] = np.arange(order.size)
        self._a_dynamic = np.concatenate(
            [
                csc_position[self._pos[key] + np.arange(sizes[key.rsplit("_", 1)[0]])]
                for key in _DYNAMIC_KEYS
            ]
        )
        self._a_static = self.A.data.copy()
        self._a_static[self._a_dynamic] = 0.0
        self._a_gather, self._a_sign = self._gather_plan()
        self._terms: tuple[CycleData, _Terms] | None = None
        self._b_prot_rows = (
            self.r_prot_p["up"].ravel(),
            self.r_prot_p["lo"].ravel(),
            self.r_prot_q["up"].ravel(),
            self.r_prot_q["lo"].ravel(),
        )
        # objective
        diag = np.zeros(self.n_x)
        diag[self.o_p : self.o_p + n] = 2.0
        diag[self.o_q : self.o_q + nq] = 2.0
        # the whole diagonal as the pattern (explicit zeros kept): upper triangular, fixed
        self.P = sp.csc_matrix((diag, np.arange(self.n_x), np.arange(self.n_x + 1)))
        self._c_static = np.zeros(self.n_x)
        self._c_static[self.o_yp : self.o_s] = AUX_COST
        self._c_static[self.o_s : self.o_s + m] = penalty / VOLT_SCALE
        # s_nom is stored in units of 1/weight mpu: the same cost per unit as s
        self._c_static[self.o_sn : self.o_sn + mn] = penalty / VOLT_SCALE

    # ------------------------------------------------------------------ per cycle
    def _gather_plan(self) -> tuple[IntArray, FloatArray]:
        """Where each per-cycle entry of ``A`` comes from in :meth:`_sources` and its sign.

        The blocks of the dynamic entries (in :data:`_DYNAMIC_KEYS` order) written with
        positions instead of values: ``sources[gather] * sign`` is the blocks' concatenation
        (``× ±1`` is exact), one gather instead of twenty slices, negations and ravels.
        """
        m, n, nq = self.n_meas, self.n_pv, self.n_q
        mn = len(self.nom_nodes)
        sizes = ((m, n), (m, nq), (mn, n), (mn, nq), (m, n), (m, nq), (m, n), (m, nq))
        idx, offset = [], 0
        for rows, cols in sizes:
            idx.append(offset + np.arange(rows * cols).reshape(rows, cols))
            offset += rows * cols
        kp, kq, kpn, kqn, hp, hq, ap, aq = idx
        box, prot = self.box_nodes, self.prot
        blocks = (
            (kp, 1),
            (kp, -1),
            (kq, 1),
            (kq, -1),
            (kpn, 1),
            (kpn, -1),
            (kqn, 1),
            (kqn, -1),
            (hp[box], 1),
            (hp[box], 1),
            (hq[box], 1),
            (hq[box], 1),
            (ap[prot], 1),
            (hp[prot], 1),
            (aq[prot], 1),
            (hq[prot], 1),
            (ap[prot], -1),
            (hp[prot], 1),
            (aq[prot], -1),
            (hq[prot], 1),
        )  # the order of _DYNAMIC_KEYS
        gather = np.concatenate([b.ravel() for b, _ in blocks]).astype(np.intp)
        sign = np.concatenate([np.full(b.size, float(sg)) for b, sg in blocks])
        return gather, sign

    def _cycle_terms(self, d: CycleData) -> _Terms:
        """This cycle's coefficient terms, computed once for :meth:`a_data` and
        :meth:`b_vector` (the backend calls both with the same data)."""
        if self._terms is not None and self._terms[0] is d:
            return self._terms[1]
        c = VOLT_SCALE
        q_cols = self.q_plants
        k_rob_p, k_rob_q = self._robust_coefficients(d)
        terms = _Terms(
            k_rob_p=k_rob_p,
            k_rob_q=k_rob_q,
            ap=0.5 * c * (d.kp_up - d.kp_down),
            hp=0.5 * c * (d.kp_up + d.kp_down),
            aq=0.5 * c * (d.kq_up - d.kq_down)[:, q_cols],
            hq=0.5 * c * (d.kq_up + d.kq_down)[:, q_cols],
        )
        self._terms = (d, terms)
        return terms

    def _robust_coefficients(self, d: CycleData) -> tuple[FloatArray, FloatArray]:
        """Coefficients of the robust voltage rows [pu/kW], [pu/kvar] (all plants): the
        nominal, recentred by the asymmetry ``a = (up − down)/2`` at box nodes."""
        kp, kq = d.kp.copy(), d.kq.copy()
        box = self.box_nodes
        kp[box] += 0.5 * (d.kp_up[box] - d.kp_down[box])
        kq[box] += 0.5 * (d.kq_up[box] - d.kq_down[box])
        return kp, kq

    def a_data(self, d: CycleData) -> FloatArray:
        """CSC data of ``A`` for this cycle (same pattern as :attr:`A`)."""
        c = VOLT_SCALE
        q_cols, nom = self.q_plants, self.nom_nodes
        t = self._cycle_terms(d)
        sources = np.concatenate(
            [
                (c * t.k_rob_p).ravel(),
                (c * t.k_rob_q[:, q_cols]).ravel(),
                (c * d.kp[nom]).ravel(),
                (c * d.kq[nom][:, q_cols]).ravel(),
                t.hp.ravel(),
                t.hq.ravel(),
                t.ap.ravel(),
                t.aq.ravel(),
            ]
        )
        out = self._a_static.copy()
        out[self._a_dynamic] = sources[self._a_gather] * self._a_sign
        return out

    def b_vector(self, d: CycleData) -> FloatArray:
        """Right-hand side ``b`` for this cycle."""
        c = VOLT_SCALE
        q_m = d.q_meas_kvar[self.q_plants]
        t = self._cycle_terms(d)
        k_rob_p, k_rob_q = t.k_rob_p, t.k_rob_q
        b = np.zeros(self.n_rows)

        def limits(kp: FloatArray, kq: FloatArray) -> tuple[FloatArray, FloatArray]:
            base = kp @ d.p_meas_kw + kq[:, self.q_plants] @ q_m  # [pu]
            up = c * (d.v_max_pu - d.vm_pu + base)
            lo = c * (d.vm_pu - d.v_min_pu - base)
            up[~d.active] = INACTIVE_RHS_MPU
            lo[~d.active] = INACTIVE_RHS_MPU
            return up, lo

        b[self.r_up], b[self.r_lo] = limits(k_rob_p, k_rob_q)
        up, lo = limits(d.kp, d.kq)
        b[self.r_nom_up] = up[self.nom_nodes]
        b[self.r_nom_lo] = lo[self.nom_nodes]
        prot = self.prot
        ap = (t.ap[prot] * d.p_meas_kw[None, :]).ravel()
        aq = (t.aq[prot] * q_m[None, :]).ravel()
        p_up, p_lo, q_up, q_lo = self._b_prot_rows
        b[p_up] = ap
        b[p_lo] = -ap
        b[q_up] = aq
        b[q_lo] = -aq
        if self.has_y:
            b[self.r_yp_pos] = d.p_meas_kw
            b[self.r_yp_neg] = -d.p_meas_kw
            b[self.r_yq_pos] = q_m
            b[self.r_yq_neg] = -q_m
        b[self.r_p_hi] = np.minimum(d.p_mpp_kw, self.s_kva)
        b[self.n_rows - len(self._b_static_tail) :] = self._b_static_tail
        return b

    def c_vector(self, d: CycleData) -> FloatArray:
        """Linear cost ``c`` for this cycle."""
        cost = self._c_static.copy()
        cost[self.o_p : self.o_p + self.n_pv] = -2.0 * d.p_mpp_kw
        return cost

    def split(self, x: FloatArray) -> tuple[FloatArray, FloatArray]:
        """``(p_kw (n_pv,), q_kvar (n_pv,))`` from a solution vector (q = 0 for P-only)."""
        p = np.asarray(x[self.o_p : self.o_p + self.n_pv], dtype=np.float64).copy()
        q = np.zeros(self.n_pv)
        q[self.q_plants] = x[self.o_q : self.o_q + self.n_q]
        return p, q
