"""Model-based voltage sensitivity coefficients: the ground truth the estimates are judged by.

At an operating point the power-flow equations ``S(θ, |V|) = S_spec`` of the non-slack buses
define ``(θ, |V|)`` as a function of the injections; differentiating gives

    J [dθ; d|V|] = [dP; dQ] - ∂S/∂|V_0| d|V_0|,

with ``J`` the polar power-flow Jacobian. The |V| rows of ``J⁻¹`` are the coefficients
``∂|v_i|/∂p_j`` and ``∂|v_i|/∂q_j`` (equivalent to Christakou et al. 2013, which solves the same
linear system in complex form). Computed for a batch of snapshots at once, in chunks so that
memory stays bounded.
"""

from __future__ import annotations

import weakref
from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from numpy.typing import NDArray

from voltsense.grid.powerflow import PowerFlowResult
from voltsense.grid.threads import single_threaded

FloatArray = NDArray[np.float64]

_CHUNK = 2048
# From this many buses up, the Jacobian's inverse is big enough for BLAS to start threads,
# which on a loaded machine oversubscribe the cores (measured: 10 ms instead of ~1 ms for
# one 59-bus snapshot under load): the computation runs pinned to one thread.
PIN_BUSES = 30

# Dense copies of admittance matrices, by the sparse matrix's identity: the simulated loop
# asks for one snapshot's coefficients every cycle (issue 13: the conversion was a tenth of
# the call). An entry dies with its matrix.
_DENSE: dict[int, tuple[Any, np.ndarray]] = {}


def _dense(ybus: sp.spmatrix) -> np.ndarray:
    key = id(ybus)
    hit = _DENSE.get(key)
    if hit is not None and hit[0]() is ybus:
        return hit[1]
    dense = np.asarray(ybus.toarray())
    dense.flags.writeable = False

    def forget(_: Any) -> None:
        _DENSE.pop(key, None)

    try:
        ref = weakref.ref(ybus, forget)
    except TypeError:  # not weak-referenceable: no caching
        return dense
    _DENSE[key] = (ref, dense)
    return dense


def _one_snapshot(y: np.ndarray, v: np.ndarray, to_kw: float) -> Sensitivities:
    """The coefficients of one converged snapshot: the arithmetic of the batched path."""
    n_bus = v.size
    n_l = n_bus - 1
    i_bus = y @ v
    v_norm = v / np.abs(v)
    d_vm = v[:, None] * np.conj(y * v_norm[None, :])
    diag = np.arange(n_bus)
    d_vm[diag, diag] += np.conj(i_bus) * v_norm
    d_va = -1j * v[:, None] * np.conj(y * v[None, :])
    d_va[diag, diag] += 1j * v * np.conj(i_bus)
    jac = np.empty((2 * n_l, 2 * n_l))
    jac[:n_l, :n_l] = d_va.real[1:, 1:]
    jac[:n_l, n_l:] = d_vm.real[1:, 1:]
    jac[n_l:, :n_l] = d_va.imag[1:, 1:]
    jac[n_l:, n_l:] = d_vm.imag[1:, 1:]
    rhs_v0 = np.concatenate([d_vm.real[1:, 0], d_vm.imag[1:, 0]])
    inv = np.linalg.inv(jac)
    kp = np.zeros((n_bus, n_bus))
    kq = np.zeros((n_bus, n_bus))
    kv0 = np.zeros(n_bus)
    kv0[0] = 1.0
    kp[1:, 1:] = inv[n_l:, :n_l] * to_kw
    kq[1:, 1:] = inv[n_l:, n_l:] * to_kw
    kv0[1:] = -(inv[n_l:, :] @ rhs_v0)
    return Sensitivities(kp_pu_per_kw=kp, kq_pu_per_kvar=kq, kv0_pu_per_pu=kv0)


@dataclass(frozen=True)
class Sensitivities:
    """Voltage magnitude sensitivity coefficients at one or several operating points.

    Attributes
    ----------
    kp_pu_per_kw : array, shape (T, n_bus, n_bus) or (n_bus, n_bus)
        ``[t, i, j] = ∂|v_i|/∂p_j`` [pu/kW]; slack row and column are zero.
    kq_pu_per_kvar : array, same shape
        ``[t, i, j] = ∂|v_i|/∂q_j`` [pu/kvar].
    kv0_pu_per_pu : array, shape (T, n_bus) or (n_bus,)
        ``∂|v_i|/∂|v_0|`` at constant injections [pu/pu]; 1 at the slack.
    """

    kp_pu_per_kw: FloatArray
    kq_pu_per_kvar: FloatArray
    kv0_pu_per_pu: FloatArray


def sensitivities(
    ybus: sp.csr_matrix, result: PowerFlowResult, *, s_base_mva: float
) -> Sensitivities:
    """Coefficients at the operating points of ``result`` (NaN where it did not converge)."""
    with single_threaded(ybus.shape[0] >= PIN_BUSES):
        return _sensitivities(ybus, result, s_base_mva=s_base_mva)


def _sensitivities(
    ybus: sp.csr_matrix, result: PowerFlowResult, *, s_base_mva: float
) -> Sensitivities:
    to_kw = 1.0 / (1000.0 * s_base_mva)
    if not result.batched and np.ndim(result.vm_pu) == 1:
        v_one = np.asarray(result.v_pu)
        if v_one.size > 1 and np.isfinite(v_one).all():
            return _one_snapshot(_dense(ybus), v_one, to_kw)
    v_all = np.atleast_2d(result.v_pu)
    n_t, n_bus = v_all.shape
    n_l = n_bus - 1
    y = _dense(ybus)
    kp = np.zeros((n_t, n_bus, n_bus))
    kq = np.zeros((n_t, n_bus, n_bus))
    kv0 = np.zeros((n_t, n_bus))
    kv0[:, 0] = 1.0
    ok: NDArray[np.bool_] = np.asarray(np.isfinite(v_all).all(axis=1))
    # snapshots per block: the block's complex n x n derivatives within ~64 MB
    chunk = max(1, min(_CHUNK, (64 << 20) // (16 * 4 * n_bus * n_bus)))
    for start in range(0, n_t, chunk):
        sl = slice(start, min(start + chunk, n_t))
        v = v_all[sl]
        good = ok[sl]
        v = np.where(good[:, None], v, 1.0)
        i_bus = v @ y.T  # (c, n)
        v_norm = v / np.abs(v)
        # dS/d|V| and dS/dθ, batched: [c, i, k]
        d_vm = v[:, :, None] * np.conj(y[None, :, :] * v_norm[:, None, :])
        d_vm[:, np.arange(n_bus), np.arange(n_bus)] += np.conj(i_bus) * v_norm
        d_va = -1j * v[:, :, None] * np.conj(y[None, :, :] * v[:, None, :])
        d_va[:, np.arange(n_bus), np.arange(n_bus)] += 1j * v * np.conj(i_bus)
        jac = np.empty((v.shape[0], 2 * n_l, 2 * n_l))
        jac[:, :n_l, :n_l] = d_va.real[:, 1:, 1:]
        jac[:, :n_l, n_l:] = d_vm.real[:, 1:, 1:]
        jac[:, n_l:, :n_l] = d_va.imag[:, 1:, 1:]
        jac[:, n_l:, n_l:] = d_vm.imag[:, 1:, 1:]
        rhs_v0 = np.concatenate([d_vm.real[:, 1:, 0], d_vm.imag[:, 1:, 0]], axis=1)
        inv = np.linalg.inv(jac)
        kp[sl, 1:, 1:] = inv[:, n_l:, :n_l] * to_kw
        kq[sl, 1:, 1:] = inv[:, n_l:, n_l:] * to_kw
        kv0[sl, 1:] = -np.einsum("cij,cj->ci", inv[:, n_l:, :], rhs_v0)
        bad = ~good
        if bad.any():
            kp[sl][bad] = np.nan
            kq[sl][bad] = np.nan
            kv0[sl][bad] = np.nan
    if not result.batched:
        return Sensitivities(kp_pu_per_kw=kp[0], kq_pu_per_kvar=kq[0], kv0_pu_per_pu=kv0[0])
    return Sensitivities(kp_pu_per_kw=kp, kq_pu_per_kvar=kq, kv0_pu_per_pu=kv0)


# From this many buses up, coefficients_at factorises the Jacobian sparsely (a radial feeder's
# Jacobian has a few entries per row: the factorisation grows about linearly with the buses,
# the dense inverse with their cube; measured in docs/performance.md).
SPARSE_BUSES = 90


def coefficients_at(
    ybus: sp.csr_matrix,
    result: PowerFlowResult,
    *,
    s_base_mva: float,
    outputs: NDArray[np.integer] | list[int],
    inputs: NDArray[np.integer] | list[int],
) -> tuple[FloatArray, FloatArray]:
    """Only the coefficients ``∂|v_i|/∂p_j``, ``∂|v_i|/∂q_j`` for ``i`` in ``outputs`` and ``j``
    in ``inputs`` (bus positions), shaped ``(T, n_out, n_in)`` or ``(n_out, n_in)`` [pu/kW],
    [pu/kvar]: what the simulated loop judges its estimates by, without the whole inverse.

    The Jacobian is solved for the ``2·n_in`` unit right-hand sides only (dense below
    :data:`SPARSE_BUSES` buses, a sparse LU above). Equal to the matching entries of
    :func:`sensitivities` (slack rows and columns 0; NaN where the snapshot did not converge).
    """
    out_idx = np.asarray(outputs, dtype=np.int64).reshape(-1)
    in_idx = np.asarray(inputs, dtype=np.int64).reshape(-1)
    v_all = np.atleast_2d(np.asarray(result.v_pu))
    n_t, n_bus = v_all.shape
    n_l = n_bus - 1
    to_kw = 1.0 / (1000.0 * s_base_mva)
    kp = np.zeros((n_t, out_idx.size, in_idx.size))
    kq = np.zeros_like(kp)
    rows_out = out_idx >= 1  # the slack's row stays 0
    cols_in = np.flatnonzero(in_idx >= 1)  # the slack's column stays 0
    if n_l and cols_in.size and rows_out.any():
        rhs = np.zeros((2 * n_l, 2 * cols_in.size))
        rhs[in_idx[cols_in] - 1, np.arange(cols_in.size)] = 1.0
        rhs[n_l + in_idx[cols_in] - 1, cols_in.size + np.arange(cols_in.size)] = 1.0
        vm_rows = n_l + out_idx[rows_out] - 1
        sparse = n_bus >= SPARSE_BUSES
        y_sparse = sp.csr_matrix(ybus)
        y_dense = None if sparse else _dense(ybus)
        ok = np.isfinite(v_all).all(axis=1)
        kp[~ok] = np.nan
        kq[~ok] = np.nan
        k_in = cols_in.size
        block = np.ix_(rows_out, cols_in)
        with single_threaded(n_bus >= PIN_BUSES):
            if sparse:
                for t in np.flatnonzero(ok):
                    x = spla.splu(_jacobian_sparse(y_sparse, v_all[t])).solve(rhs)
                    sel = x[vm_rows] * to_kw
                    kp[t][block] = sel[:, :k_in]
                    kq[t][block] = sel[:, k_in:]
            else:
                assert y_dense is not None
                good = np.flatnonzero(ok)
                # snapshots per batched solve: Jacobians of at most ~32 MB at a time
                step = max(1, min(_CHUNK, (32 << 20) // (8 * (2 * n_l) ** 2)))
                for c0 in range(0, good.size, step):
                    rows = good[c0 : c0 + step]
                    jac = _jacobian_dense_batch(y_dense, v_all[rows])
                    x = np.linalg.solve(jac, np.broadcast_to(rhs, (rows.size, *rhs.shape)))
                    sel = x[:, vm_rows] * to_kw
                    where = np.ix_(rows, np.flatnonzero(rows_out), cols_in)
                    kp[where] = sel[:, :, :k_in]
                    kq[where] = sel[:, :, k_in:]
    if not result.batched:
        return kp[0], kq[0]
    return kp, kq


def _jacobian_dense_batch(y: np.ndarray, v: np.ndarray) -> FloatArray:
    """The Jacobians of a block of snapshots ``v`` ``(c, n_bus)``, as in :func:`sensitivities`."""
    c, n_bus = v.shape
    n_l = n_bus - 1
    i_bus = v @ y.T
    v_norm = v / np.abs(v)
    diag = np.arange(n_bus)
    d_vm = v[:, :, None] * np.conj(y[None, :, :] * v_norm[:, None, :])
    d_vm[:, diag, diag] += np.conj(i_bus) * v_norm
    d_va = -1j * v[:, :, None] * np.conj(y[None, :, :] * v[:, None, :])
    d_va[:, diag, diag] += 1j * v * np.conj(i_bus)
    jac = np.empty((c, 2 * n_l, 2 * n_l))
    jac[:, :n_l, :n_l] = d_va.real[:, 1:, 1:]
    jac[:, :n_l, n_l:] = d_vm.real[:, 1:, 1:]
    jac[:, n_l:, :n_l] = d_va.imag[:, 1:, 1:]
    jac[:, n_l:, n_l:] = d_vm.imag[:, 1:, 1:]
    return jac


def _jacobian_dense(y: np.ndarray, v: np.ndarray) -> FloatArray:
    """The polar Jacobian of the non-slack buses, as in :func:`_one_snapshot`."""
    n_bus = v.size
    n_l = n_bus - 1
    i_bus = y @ v
    v_norm = v / np.abs(v)
    d_vm = v[:, None] * np.conj(y * v_norm[None, :])
    diag = np.arange(n_bus)
    d_vm[diag, diag] += np.conj(i_bus) * v_norm
    d_va = -1j * v[:, None] * np.conj(y * v[None, :])
    d_va[diag, diag] += 1j * v * np.conj(i_bus)
    jac = np.empty((2 * n_l, 2 * n_l))
    jac[:n_l, :n_l] = d_va.real[1:, 1:]
    jac[:n_l, n_l:] = d_vm.real[1:, 1:]
    jac[n_l:, :n_l] = d_va.imag[1:, 1:]
    jac[n_l:, n_l:] = d_vm.imag[1:, 1:]
    return jac


def _jacobian_sparse(y: sp.csr_matrix, v: np.ndarray) -> sp.csc_matrix:
    """The same Jacobian as a sparse matrix, built from ``Y``'s entries (four blocks)."""
    coo = y.tocoo()
    r, c, yv = coo.row, coo.col, coo.data
    n_l = v.size - 1
    i_bus = y @ v
    v_norm = v / np.abs(v)
    d_vm = v[r] * np.conj(yv * v_norm[c])
    d_va = -1j * v[r] * np.conj(yv * v[c])
    # the diagonal terms, at the diagonal positions (Y has every bus on its diagonal)
    d = np.arange(v.size)
    rows = np.concatenate([r, d])
    cols = np.concatenate([c, d])
    vm_vals = np.concatenate([d_vm, np.conj(i_bus) * v_norm])
    va_vals = np.concatenate([d_va, 1j * v * np.conj(i_bus)])
    keep = (rows >= 1) & (cols >= 1)
    rows, cols = rows[keep] - 1, cols[keep] - 1
    vm_vals, va_vals = vm_vals[keep], va_vals[keep]
    jac = sp.coo_matrix(
        (
            np.concatenate([va_vals.real, vm_vals.real, va_vals.imag, vm_vals.imag]),
            (
                np.concatenate([rows, rows, rows + n_l, rows + n_l]),
                np.concatenate([cols, cols + n_l, cols, cols + n_l]),
            ),
        ),
        shape=(2 * n_l, 2 * n_l),
    )
    return jac.tocsc()  # duplicates (the diagonal terms) are summed
