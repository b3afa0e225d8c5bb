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
    for start in range(0, n_t, _CHUNK):
        sl = slice(start, min(start + _CHUNK, n_t))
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
