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
symmetric, ``up = down = ΔK``, or cut by the sign prior). The change of an injection is
split, ``y⁺ ≥ max(Δu, 0)``, ``y⁻ ≥ max(−Δu, 0)``, so that the worst-case push of a term is
linear: ``up·y⁺ + down·y⁻`` upwards, ``down·y⁺ + up·y⁻`` downwards (at the optimum one of
``y⁺, y⁻`` is 0 wherever it matters: both only add protection).

Variables ``x`` (in this order): ``p`` [kW] (n_pv), ``q`` [kvar] (one per four-quadrant
plant), ``yp⁺, yp⁻`` [kW], ``yq⁺, yq⁻`` [kvar], ``z↑, z↓`` [mpu] (per budget node),
``gp↑, gp↓`` [mpu] (per budget node × plant), ``gq↑, gq↓`` [mpu] (per budget node ×
four-quadrant plant), ``s`` [mpu] (n_meas), ``s_nom`` [mpu / weight] (per protected node,
with the nominal floor; in units of ``1/weight`` mpu, ``weight = nominal_penalty/penalty``,
so that its cost per unit is the robust slack's: the same problem without a huge multiplier
on ``s_nom ≥ 0``, which made OSQP stall). Voltages are written in milli-pu
(``VOLT_SCALE = 1000``) so that ``K`` entries (~1e-3 pu/kW) become ~1.

Three kinds of node, by their budget ``ξ_i`` against the number of coefficients that can
move the voltage, ``J = n_pv + n_q`` (a P-only plant's ``Kq`` multiplies ``Δq = 0``):

- ``ξ_i = 0``: no protection;
- ``0 < ξ_i < J`` (*budget* nodes): Bertsimas–Sim's dual, one ``(z, g)`` per side (upper and
  lower limit), since the worst-case deviations differ by side when ``up ≠ down``;
- ``ξ_i ≥ J`` (*box* nodes, the default ``ξ = 2 n_pv``): the dual's optimum is ``z = 0``,
  ``g`` = the deviations, so the protection is written into the voltage row directly.

``y`` exists only if some node is protected.

Rows (DESIGN section 2, errata applied: one protection term per coefficient)::

    v + K̂p Δp + K̂q Δq + ξ z↑ + Σ gp↑ + Σ gq↑ − s ≤ v_max                    (budget nodes)
   −v − K̂p Δp − K̂q Δq + ξ z↓ + Σ gp↓ + Σ gq↓ − s ≤ −v_min
    v + K̂p Δp + K̂q Δq + Σ (up yp⁺ + down yp⁻) + Σ (up yq⁺ + down yq⁻) − s ≤ v_max   (box)
   −v − K̂p Δp − K̂q Δq + Σ (down yp⁺ + up yp⁻) + Σ (down yq⁺ + up yq⁻) − s ≤ −v_min
    up yp⁺ + down yp⁻ − z↑ − gp↑ ≤ 0,  down yp⁺ + up yp⁻ − z↓ − gp↓ ≤ 0      (and for q)
    ±(v + K̂p Δp + K̂q Δq) − s_nom/weight ≤ ±v_lim   (nominal floor, protected nodes)
    Δp − yp⁺ ≤ 0,  −Δp − yp⁻ ≤ 0,  Δq − yq⁺ ≤ 0,  −Δq − yq⁻ ≤ 0
    −p ≤ 0,  p ≤ min(p̂, S),  ±q − ζ p ≤ 0
    −y ≤ 0, −z ≤ 0, −g ≤ 0, −s ≤ 0, −s_nom ≤ 0
    polygon facets cos θ p + sin θ q ≤ S cos(π/N)    or    ‖(p, q)‖ ≤ S (cone)

Objective: ``Σ (p − p̂)² + Σ q² + penalty·Σ s + nominal_penalty·Σ s_nom + ε (Σ y + Σ z +
Σ g)`` where the tiny ``ε`` keeps the auxiliary variables bounded (they are otherwise free
along directions of zero cost, e.g. ``y`` when the half-widths are 0); its effect on
``p, q`` is below 1e-6 kW.

**Nominal floor** (issue 9). When the robust rows cannot be met (an interval contains 0: no
action provably lowers the voltage), the slack penalty alone may prefer doing nothing. The
nominal rows, with a penalty ``nominal_penalty ≫ penalty``, make the controller meet the
non-robust prediction first and the robust one as well as it can after that: the
nominal violation is (up to the penalties' ratio) the least any admissible setpoint
achieves, i.e. never worse than the non-robust controller's. Where the robust rows hold the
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
    "box_pp_up", "box_pm_up", "box_qp_up", "box_qm_up",
    "dp_pp_up", "dp_pm_up", "dq_qp_up", "dq_qm_up",
    "box_pp_lo", "box_pm_lo", "box_qp_lo", "box_qm_lo",
    "dp_pp_lo", "dp_pm_lo", "dq_qp_lo", "dq_qm_lo",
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
        self.o_ypp = self.o_q + nq
        self.o_ypm = self.o_ypp + ny
        self.o_yqp = self.o_ypm + ny
        self.o_yqm = self.o_yqp + nyq
        o_aux = self.o_ypp
        self.o_z = {"up": self.o_yqm + nyq}
        self.o_z["lo"] = self.o_z["up"] + mr
        self.o_gp = {"up": self.o_z["lo"] + mr}
        self.o_gp["lo"] = self.o_gp["up"] + mr * n
        self.o_gq = {"up": self.o_gp["lo"] + mr * n}
        self.o_gq["lo"] = self.o_gq["up"] + mr * nq
        self.o_s = self.o_gq["lo"] + mr * nq
        self.o_sn = self.o_s + m
        self.n_x = self.o_sn + mn
        # s_nom is stored in units of 1/weight mpu, so that its cost per unit equals the
        # robust slack's: the same penalty, without a huge multiplier on s_nom >= 0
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

        # voltage rows: upper then lower. K̂ entries are written per cycle (sign + for "up",
        # − for "lo"); so are the half-widths of box nodes: on y⁺ the one in the row's
        # direction (up for "up", down for "lo"), on y⁻ the other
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
            self._pos[f"box_pp_{tag}"] = add(r_box, self.o_ypp + jj[None, :], 0.0)
            self._pos[f"box_pm_{tag}"] = add(r_box, self.o_ypm + jj[None, :], 0.0)
            self._pos[f"box_qp_{tag}"] = add(r_box, self.o_yqp + kk[None, :], 0.0)
            self._pos[f"box_qm_{tag}"] = add(r_box, self.o_yqm + kk[None, :], 0.0)
            add(r_block, self.o_s + ii, -1.0)
        # nominal floor at the protected nodes: ±(v + K̂ Δu) − s_nom <= ±v_lim
        self.r_nom_up = new_rows(mn)
        self.r_nom_lo = new_rows(mn)
        for r_block, tag in ((self.r_nom_up, "up"), (self.r_nom_lo, "lo")):
            self._pos[f"kpn_{tag}"] = add(r_block[grid_n], self.o_p + grid_nj, 0.0)
            self._pos[f"kqn_{tag}"] = add(r_block[grid_nq], self.o_q + grid_nk, 0.0)
            add(r_block, self.o_sn + np.arange(mn), -self._nominal_unit)
        # protection rows of budget nodes, per side: dev(y⁺, y⁻) − z − g <= 0
        for tag in ("up", "lo"):
            r_p = new_rows(mr * n).reshape(mr, n)
            self._pos[f"dp_pp_{tag}"] = add(r_p, self.o_ypp + grid_rj, 0.0)
            self._pos[f"dp_pm_{tag}"] = add(r_p, self.o_ypm + grid_rj, 0.0)
            add(r_p, self.o_z[tag] + grid_r, -1.0)
            add(r_p, self.o_gp[tag] + grid_r * n + grid_rj, -1.0)
            r_q = new_rows(mr * nq).reshape(mr, nq)
            self._pos[f"dq_qp_{tag}"] = add(r_q, self.o_yqp + grid_rk, 0.0)
            self._pos[f"dq_qm_{tag}"] = add(r_q, self.o_yqm + grid_rk, 0.0)
            add(r_q, self.o_z[tag] + grid_rq, -1.0)
            add(r_q, self.o_gq[tag] + grid_rq * nq + grid_rk, -1.0)
        # Δp <= yp⁺, −Δp <= yp⁻, Δq <= yq⁺, −Δq <= yq⁻
        jy, ky = np.arange(ny), np.arange(nyq)
        self.r_ypp = new_rows(ny)
        add(self.r_ypp, self.o_p + jy, 1.0)
        add(self.r_ypp, self.o_ypp + jy, -1.0)
        self.r_ypm = new_rows(ny)
        add(self.r_ypm, self.o_p + jy, -1.0)
        add(self.r_ypm, self.o_ypm + jy, -1.0)
        self.r_yqp = new_rows(nyq)
        add(self.r_yqp, self.o_q + ky, 1.0)
        add(self.r_yqp, self.o_yqp + ky, -1.0)
        self.r_yqm = new_rows(nyq)
        add(self.r_yqm, self.o_q + ky, -1.0)
        add(self.r_yqm, self.o_yqm + ky, -1.0)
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
        # nonnegativity of y, z, g, s, s_nom
        nonneg_cols = np.arange(o_aux, self.n_x)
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
        self._vals = np.concatenate(vals)
        order = np.lexsort((all_rows, all_cols))  # CSC order: by column, then row
        self._perm = order
        key = all_cols[order] * self.n_rows + all_rows[order]
        if np.any(np.diff(key) == 0):  # pragma: no cover - construction bug guard
            raise AssertionError("duplicate entries in the standard form")
        # built from (data, indices, indptr) so explicit zeros stay in the pattern
        indptr = np.searchsorted(all_cols[order], np.arange(self.n_x + 1))
        self.A = sp.csc_matrix(
            (self._vals[order].copy(), all_rows[order].copy(), indptr),
            shape=(self.n_rows, self.n_x),
        )
        # the per-cycle entries, as positions in A.data (CSC order), in _DYNAMIC_KEYS order
        sizes = {
            "kp": m * n, "kq": m * nq, "kpn": mn * n, "kqn": mn * nq,
            "box_pp": mb * n, "box_pm": mb * n, "box_qp": mb * nq, "box_qm": mb * nq,
            "dp_pp": mr * n, "dp_pm": mr * n, "dq_qp": mr * nq, "dq_qm": mr * nq,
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
        # objective
        diag = np.zeros(self.n_x)
        diag[self.o_p : self.o_p + n] = 2.0
        diag[self.o_q : self.o_q + nq] = 2.0
        # the whole diagonal as the pattern (explicit zeros kept): upper triangular, fixed
        self.P = sp.csc_matrix((diag, np.arange(self.n_x), np.arange(self.n_x + 1)))
        self._c_static = np.zeros(self.n_x)
        self._c_static[o_aux : self.o_s] = AUX_COST
        self._c_static[self.o_s : self.o_s + m] = penalty / VOLT_SCALE
        if mn:
            assert nominal_penalty is not None
            self._c_static[self.o_sn : self.o_sn + mn] = penalty / VOLT_SCALE

    # ------------------------------------------------------------------ per cycle
    def a_data(self, d: CycleData) -> FloatArray:
        """CSC data of ``A`` for this cycle (same pattern as :attr:`A`)."""
        c = VOLT_SCALE
        q_cols, box, prot, nom = self.q_plants, self.box_nodes, self.prot, self.nom_nodes
        kp = c * d.kp
        kq = c * d.kq[:, q_cols]
        p_up, p_dn = c * d.kp_up, c * d.kp_down
        q_up, q_dn = c * d.kq_up[:, q_cols], c * d.kq_down[:, q_cols]
        # on y⁺ (an increase) the row's own direction, on y⁻ (a decrease) the other;
        # the order is that of _DYNAMIC_KEYS
        blocks = (
            kp, -kp, kq, -kq, kp[nom], -kp[nom], kq[nom], -kq[nom],
            p_up[box], p_dn[box], q_up[box], q_dn[box],
            p_up[prot], p_dn[prot], q_up[prot], q_dn[prot],
            p_dn[box], p_up[box], q_dn[box], q_up[box],
            p_dn[prot], p_up[prot], q_dn[prot], q_up[prot],
        )  # fmt: skip
        out = self._a_static.copy()
        out[self._a_dynamic] = np.concatenate([blk.ravel() for blk in blocks])
        return out

    def b_vector(self, d: CycleData) -> FloatArray:
        """Right-hand side ``b`` for this cycle."""
        c = VOLT_SCALE
        q_m = d.q_meas_kvar[self.q_plants]
        base = d.kp @ d.p_meas_kw + d.kq[:, self.q_plants] @ q_m  # [pu]
        b = np.zeros(self.n_rows)
        up = c * (d.v_max_pu - d.vm_pu + base)
        lo = c * (d.vm_pu - d.v_min_pu - base)
        up[~d.active] = INACTIVE_RHS_MPU
        lo[~d.active] = INACTIVE_RHS_MPU
        b[self.r_up] = up
        b[self.r_lo] = lo
        b[self.r_nom_up] = up[self.nom_nodes]
        b[self.r_nom_lo] = lo[self.nom_nodes]
        if self.has_y:
            b[self.r_ypp] = d.p_meas_kw
            b[self.r_ypm] = -d.p_meas_kw
            b[self.r_yqp] = q_m
            b[self.r_yqm] = -q_m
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
