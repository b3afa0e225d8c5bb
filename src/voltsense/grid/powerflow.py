"""Batched AC power flow: the Z-bus fixed point, with Newton-Raphson for hard snapshots.

Why the Z-bus method: a distribution feeder has one slack and only PQ buses, so

    V_L = Z_LL (conj(S_L / V_L) - Y_L0 V_0),      Z_LL = Y_LL^-1,

is a contraction for any realistic loading. Its matrix ``Z_LL`` does not depend on the operating
point, so one factorisation (dense for small feeders, sparse LU otherwise) serves every snapshot
of a batch and every iteration, and a day of 86 400 snapshots is one matrix product per
iteration. Newton-Raphson needs a new Jacobian per snapshot; it is used only for the few
snapshots the fixed point cannot settle (heavy loading near voltage collapse), starting from the
no-load voltage. A snapshot neither method solves is flagged (``converged`` False, NaN voltages).
"""

from __future__ import annotations

import contextlib
import logging
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from numpy.typing import NDArray

from voltsense.errors import InputDataError
from voltsense.grid.threads import single_threaded

log = logging.getLogger(__name__)

FloatArray = NDArray[np.float64]
ComplexArray = NDArray[np.complex128]

# Above this many non-slack buses the sparse LU replaces the dense inverse.
DENSE_LIMIT = 400
# Above this much work per call (snapshots x buses²) BLAS is pinned to one thread: the
# products are too small to gain from threads, which only oversubscribe a loaded machine.
SMALL_WORK = 20_000


@dataclass(frozen=True)
class PowerFlowResult:
    """Solution of a (batch of) power flow(s).

    Arrays are shaped ``(T, n_bus)`` for a batch and ``(n_bus,)`` for a single snapshot, in the
    network's ``bus_names`` order; per-snapshot flags are ``(T,)`` or scalars.

    Attributes
    ----------
    vm_pu : array
        Voltage magnitudes [pu]; NaN where the snapshot did not converge.
    va_degree : array
        Voltage angles [°], including transformer phase shifts.
    converged : bool array
        Whether each snapshot converged.
    iterations : int array
        Iterations used per snapshot (fixed point plus Newton where it was needed).
    max_mismatch_kva : array
        Largest complex power mismatch of the solution per snapshot [kVA] (physics check).
    p_kw, q_kvar : array
        The injections solved for, generator sign [kW], [kvar]; the slack's entries hold the
        slack injection that balances the network.
    vm_slack_pu : array
        Slack voltage magnitude per snapshot [pu].
    """

    vm_pu: FloatArray
    va_degree: FloatArray
    converged: NDArray[np.bool_]
    iterations: NDArray[np.int64]
    max_mismatch_kva: FloatArray
    p_kw: FloatArray
    q_kvar: FloatArray
    vm_slack_pu: FloatArray

    @property
    def v_pu(self) -> ComplexArray:
        """Complex voltages [pu]."""
        return np.asarray(self.vm_pu * np.exp(1j * np.deg2rad(self.va_degree)), dtype=complex)

    @property
    def batched(self) -> bool:
        """True when the result holds a batch ``(T, n_bus)``."""
        return self.vm_pu.ndim == 2

    def snapshot(self, t: int) -> PowerFlowResult:
        """The single-snapshot result of row ``t`` of a batch."""
        if not self.batched:
            raise IndexError("snapshot() needs a batched result")
        return PowerFlowResult(
            vm_pu=self.vm_pu[t],
            va_degree=self.va_degree[t],
            converged=self.converged[t],
            iterations=self.iterations[t],
            max_mismatch_kva=self.max_mismatch_kva[t],
            p_kw=self.p_kw[t],
            q_kvar=self.q_kvar[t],
            vm_slack_pu=self.vm_slack_pu[t],
        )

    @property
    def losses_kw(self) -> FloatArray:
        """Active power losses per snapshot [kW]: the sum of all injections, slack included."""
        return np.sum(self.p_kw, axis=-1)


@dataclass(frozen=True, eq=False)
class _Factor:
    """The operating-point-independent part of the Z-bus iteration.

    ``dense_zt`` is ``Z_LL`` transposed, so that a time-first block of currents ``(c, n_l)``
    maps to voltages with one matrix product ``I @ Z_LLᵀ``; ``ybus_t`` (dense ``Yᵀ``, small
    feeders only) serves the mismatch check the same way.
    """

    dense_zt: ComplexArray | None
    lu: spla.SuperLU | None
    w_unit: ComplexArray  # no-load voltage of the non-slack buses for V_0 = 1
    ybus_t: ComplexArray | None = None

    def solve_rows(self, rhs: ComplexArray) -> ComplexArray:
        """``(Z_LL rhsᵀ)ᵀ`` for a time-first block ``rhs`` shaped ``(c, n_l)``."""
        if self.dense_zt is not None:
            return rhs @ self.dense_zt
        assert self.lu is not None
        return np.ascontiguousarray(self.lu.solve(np.ascontiguousarray(rhs.T)).T)


def factorise(ybus: sp.csr_matrix) -> _Factor:
    """Factorise ``Y_LL`` (the slack is bus 0) once for all snapshots."""
    y = sp.csc_matrix(ybus)
    y_ll = y[1:, 1:]
    y_l0 = y[1:, 0].toarray().ravel()
    n_l = y_ll.shape[0]
    if n_l <= DENSE_LIMIT:
        z = np.linalg.inv(y_ll.toarray())
        return _Factor(
            dense_zt=np.ascontiguousarray(z.T),
            lu=None,
            w_unit=-(z @ y_l0),
            ybus_t=np.ascontiguousarray(y.toarray().T),
        )
    lu = spla.splu(sp.csc_matrix(y_ll))
    return _Factor(dense_zt=None, lu=lu, w_unit=-lu.solve(y_l0.astype(complex)))


def _validate(name: str, a: FloatArray, n_bus: int) -> FloatArray:
    a = np.asarray(a, dtype=float)
    if a.ndim not in (1, 2) or a.shape[-1] != n_bus:
        raise InputDataError(
            f"{name} must be shaped (n_bus,) or (T, n_bus) with n_bus={n_bus}, got {a.shape}"
        )
    if np.isfinite(a).all():  # the usual case: one test, no mask kept
        return a
    bad = ~np.isfinite(a)
    if bad.any():
        where = np.argwhere(bad)[:10]
        listing = ", ".join(str(tuple(int(i) for i in w)) for w in where)
        more = f" and {int(bad.sum()) - len(where)} more" if bad.sum() > len(where) else ""
        raise InputDataError(f"{name} has NaN or infinite entries at {listing}{more}")
    return a


def _newton(
    ybus_dense: ComplexArray,
    s_pu: ComplexArray,
    v_start: ComplexArray,
    *,
    tol: float,
    max_iter: int,
) -> tuple[ComplexArray, bool, int]:
    """Polar Newton-Raphson for one snapshot; bus 0 is the slack."""
    v = v_start.copy()
    for it in range(1, max_iter + 1):
        i_bus = ybus_dense @ v
        mismatch = v * np.conj(i_bus) - s_pu
        f = np.concatenate([mismatch.real[1:], mismatch.imag[1:]])
        if not np.all(np.isfinite(f)):
            return v, False, it
        if np.max(np.abs(f)) < tol:
            return v, True, it
        d_va, d_vm = _ds_dv(ybus_dense, v)
        jac = np.block(
            [[d_va.real[1:, 1:], d_vm.real[1:, 1:]], [d_va.imag[1:, 1:], d_vm.imag[1:, 1:]]]
        )
        try:
            dx = np.linalg.solve(jac, -f)
        except np.linalg.LinAlgError:
            return v, False, it
        n_l = v.size - 1
        va = np.angle(v)
        vm = np.abs(v)
        va[1:] += dx[:n_l]
        vm[1:] += dx[n_l:]
        v = vm * np.exp(1j * va)
    return v, False, max_iter


def _ds_dv(ybus_dense: ComplexArray, v: ComplexArray) -> tuple[ComplexArray, ComplexArray]:
    """Derivatives of the complex bus injections w.r.t. voltage angle and magnitude."""
    i_bus = ybus_dense @ v
    v_norm = v / np.abs(v)
    d_vm = v[:, None] * np.conj(ybus_dense * v_norm[None, :]) + np.diag(np.conj(i_bus) * v_norm)
    d_va = 1j * v[:, None] * np.conj(np.diag(i_bus) - ybus_dense * v[None, :])
    return d_va, d_vm


def _chunk_rows(n_l: int) -> int:
    """Snapshots per block: the block's working arrays (about ten complex ``(c, n_l)``
    arrays) stay within a typical 1 MiB L2 cache, so the cost per snapshot does not grow
    with the batch (issue 13: 2.7x slower per snapshot on a day than on 300 snapshots)."""
    return int(min(4096, max(64, (1 << 20) // (160 * max(n_l, 1)))))


def _fixed_point(
    factor: _Factor,
    s_l: ComplexArray,
    v0: ComplexArray,
    out: ComplexArray,
    iterations: NDArray[np.int64],
    converged: NDArray[np.bool_],
    *,
    tolerance_pu: float,
    max_iterations: int,
) -> None:
    """Z-bus fixed point for one time-first block ``s_l`` ``(c, n_l)``; results into ``out``.

    Each snapshot stops at its own convergence (the block shrinks to the unfinished rows),
    so a snapshot's iterates do not depend on its neighbours in the batch. A step above
    10 pu or not finite (NaN fails both comparisons) ends a snapshot unconverged.
    """
    w = v0[:, None] * factor.w_unit[None, :]
    v = w
    s_a, w_a = s_l, w
    rows: NDArray[np.int64] | None = None  # None: every row of the block is still active
    for it in range(1, max_iterations + 1):
        v_new = factor.solve_rows(np.conj(s_a / v))
        v_new += w_a
        step = np.abs(v_new - v).max(axis=1)
        keep = step >= tolerance_pu
        keep &= step <= 10.0
        if keep.all():
            v = v_new
            continue
        done = step < tolerance_pu
        if rows is None:
            out[...] = v_new
            iterations[...] = it
            converged[done] = True
            rows = np.flatnonzero(keep)
        else:
            out[rows] = v_new
            finished = rows[~keep]
            iterations[finished] = it
            converged[rows[done]] = True
            rows = rows[keep]
        if rows.size == 0:
            return
        v, s_a, w_a = v_new[keep], s_a[keep], w_a[keep]
    if rows is None:
        out[...] = v
        iterations[...] = max_iterations
    else:
        out[rows] = v
        iterations[rows] = max_iterations


def _snapshot_outputs(
    factor: _Factor,
    ybus: sp.csr_matrix,
    v: ComplexArray,
    p: FloatArray,
    q: FloatArray,
    s_scale: float,
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray, FloatArray]:
    """Magnitudes, angles, mismatch and slack injection of a block of solved voltages."""
    i_bus = v @ factor.ybus_t if factor.ybus_t is not None else (ybus @ v.T).T
    s_calc = v * np.conj(i_bus)
    s_calc *= s_scale
    if v.shape[1] > 1:
        mismatch = np.max(np.abs(s_calc[:, 1:] - (p[:, 1:] + 1j * q[:, 1:])), axis=1)
    else:
        mismatch = np.zeros(v.shape[0])
    return (
        np.abs(v),
        np.rad2deg(np.angle(v)),
        mismatch,
        s_calc[:, 0].real.copy(),
        s_calc[:, 0].imag.copy(),
    )


def solve_batch(
    ybus: sp.csr_matrix,
    factor: _Factor,
    p_kw: FloatArray,
    q_kvar: FloatArray,
    *,
    vm_slack_pu: float | FloatArray,
    va_slack_degree: float,
    s_base_mva: float,
    tolerance_pu: float = 1e-11,
    max_iterations: int = 60,
) -> PowerFlowResult:
    """Solve power flows for injections shaped ``(n_bus,)`` or ``(T, n_bus)``.

    See :meth:`voltsense.grid.network.Network.power_flow` for the parameters. The batch is
    solved time-first in cache-sized blocks (:func:`_chunk_rows`), each block's fixed point
    and outputs computed before the next, with BLAS pinned to one thread for large blocks
    (:func:`voltsense.grid.threads.single_threaded`).
    """
    n_bus = ybus.shape[0]
    p = _validate("p_kw", p_kw, n_bus)
    q = _validate("q_kvar", q_kvar, n_bus)
    if p.shape != q.shape:
        raise InputDataError(f"p_kw {p.shape} and q_kvar {q.shape} must have the same shape")
    single = p.ndim == 1
    p2 = p.reshape(1, -1) if single else p
    q2 = q.reshape(1, -1) if single else q
    n_t = p2.shape[0]
    vm0 = np.asarray(vm_slack_pu, dtype=float)
    if vm0.ndim == 0:
        vm0 = np.full(n_t, float(vm0))
    if vm0.shape != (n_t,):
        raise InputDataError(f"vm_slack_pu must be a scalar or shaped ({n_t},), got {vm0.shape}")
    if not (np.isfinite(vm0).all() and (vm0 > 0).all()):
        bad = np.flatnonzero(~np.isfinite(vm0) | (vm0 <= 0))[:10]
        raise InputDataError(
            f"vm_slack_pu must be finite and positive; bad at snapshots {bad.tolist()}"
        )

    s_scale = 1000.0 * s_base_mva
    n_l = n_bus - 1
    if va_slack_degree == 0.0:  # vm0 · e^{j0}: the same numbers, a+0j, without the exp
        v0: ComplexArray = vm0.astype(complex)
    else:
        v0 = np.asarray(vm0 * np.exp(1j * np.deg2rad(va_slack_degree)), complex)
    full_v = np.empty((n_t, n_bus), dtype=complex)
    full_v[:, 0] = v0
    iterations = np.zeros(n_t, dtype=np.int64)
    converged = np.zeros(n_t, dtype=bool)
    vm = np.empty((n_t, n_bus))
    va = np.empty((n_t, n_bus))
    max_mismatch = np.empty(n_t)
    p_out = p2.copy()
    q_out = q2.copy()
    chunk = _chunk_rows(n_l)
    pinned = single_threaded() if n_t * n_l * n_l > SMALL_WORK else contextlib.nullcontext()
    with np.errstate(all="ignore"), pinned:
        for c0 in range(0, n_t, chunk):
            sl = slice(c0, min(c0 + chunk, n_t))
            if n_l:
                s_l: ComplexArray = np.asarray((p2[sl, 1:] + 1j * q2[sl, 1:]) / s_scale, complex)
                _fixed_point(
                    factor,
                    s_l,
                    v0[sl],
                    full_v[sl, 1:],
                    iterations[sl],
                    converged[sl],
                    tolerance_pu=tolerance_pu,
                    max_iterations=max_iterations,
                )
            else:
                converged[sl] = True
            vm[sl], va[sl], max_mismatch[sl], p_out[sl, 0], q_out[sl, 0] = _snapshot_outputs(
                factor, ybus, full_v[sl], p2[sl], q2[sl], s_scale
            )

        hard = np.flatnonzero(~converged) if not converged.all() else ()
        if len(hard):
            y_dense = ybus.toarray()
            for t in hard:
                s_t = np.concatenate([[0.0], (p2[t, 1:] + 1j * q2[t, 1:]) / s_scale])
                start = np.concatenate([[v0[t]], factor.w_unit * v0[t]])
                v_t, ok, it = _newton(y_dense, s_t, start, tol=1e-12, max_iter=40)
                iterations[t] += it
                if ok:
                    full_v[t] = v_t
                    converged[t] = True
                    rows = slice(t, t + 1)
                    vm[rows], va[rows], max_mismatch[rows], p_out[rows, 0], q_out[rows, 0] = (
                        _snapshot_outputs(factor, ybus, full_v[rows], p2[rows], q2[rows], s_scale)
                    )
            n_bad = int((~converged).sum())
            if n_bad:
                log.warning("power flow: %d of %d snapshots did not converge", n_bad, n_t)
                vm[~converged] = np.nan
                va[~converged] = np.nan
                max_mismatch[~converged] = np.nan
                p_out[~converged, 0] = np.nan
                q_out[~converged, 0] = np.nan

    if single:
        return PowerFlowResult(
            vm_pu=vm[0],
            va_degree=va[0],
            converged=converged[0],
            iterations=iterations[0],
            max_mismatch_kva=max_mismatch[0],
            p_kw=p_out[0],
            q_kvar=q_out[0],
            vm_slack_pu=vm0[0],
        )
    return PowerFlowResult(
        vm_pu=vm,
        va_degree=va,
        converged=converged,
        iterations=iterations,
        max_mismatch_kva=max_mismatch,
        p_kw=p_out,
        q_kvar=q_out,
        vm_slack_pu=vm0,
    )
