"""The compiled RLS block update (numba): the hot path of :class:`RecursiveLeastSquares`.

The same rows' arithmetic as the numpy kernel of :meth:`RecursiveLeastSquares._run_numpy`
(which stays the reference the tests compare against), written as plain loops: the
a-priori residual, the gain, the covariance downdate ``P − u uᵀ`` (``u = P h / √s``), the
Joseph form of the estimate's covariance ``Q`` with the MA(1) cross term, RLS-F's division
by ``μ`` behind the trace guard, RLS-SF's affine map with the drift allowance, and the
noise-variance window. The loops sum in another order than BLAS, so the results agree with
the numpy kernel to rounding (~1e-16 relative), not bit for bit (docs/performance.md,
fourth round). No ``fastmath``: no reassociation, no fused multiply-adds.

Compiled on first use and cached on disk (``cache=True``, numba's ``__pycache__`` next to
this file or ``NUMBA_CACHE_DIR``); where no cache directory is writable the functions are
compiled in memory in every process instead (:func:`voltsense._numba.njit_cached`).

Not handled here (the caller uses the numpy kernel or Python): RLS-SF while an eigenvalue
of ``P`` exceeds ``τ_max`` (the eigendecomposition), the repair of a non-positive innovation
factor (the kernel stops at that row and says so), the periodic positive-definiteness check.
"""

from __future__ import annotations

import math

import numpy as np

from voltsense._numba import njit_cached as _jit

__all__ = ["push_noise", "run_rows"]


def _run_rows(
    hs: np.ndarray,
    g: np.ndarray,
    cont: np.ndarray,
    start: int,
    previous: int,
    x: np.ndarray,
    p: np.ndarray,
    q: np.ndarray,
    g_prev: np.ndarray,
    has_prev: bool,
    is_f: bool,
    mu: float,
    tau_min: float,
    keep: float,
    q_shift: float,
    limit: float,
    rho: float,
    drift_f: float,
    trace: float,
    res: np.ndarray,
    innov: np.ndarray,
    scratch: np.ndarray,
) -> tuple[int, int, bool, int, float]:
    """Process rows ``start, start + 1, …`` of the scaled block ``hs`` in place.

    ``x``, ``p``, ``q``: the state (features × outputs, features × features twice), updated
    in place; ``g_prev``: the last gain when ``has_prev`` (overwritten with each row's gain);
    ``previous``: the index of the last row used (``-1`` continues the chain into row 0,
    ``-2`` starts afresh); ``res``, ``innov``: the a-priori residuals and the innovation
    factors of the rows used (left NaN for the others); ``scratch``: ``(5, n)`` work.

    Returns ``(stop, n_bad, has_prev, n_limited, trace)``: ``stop`` is the number of rows
    processed (``rows``, or the index of a row whose innovation factor is not positive and
    finite: the caller repairs ``P`` and continues after it), ``n_bad`` the rows skipped for
    NaN/inf values.
    """
    rows, n = hs.shape
    m = g.shape[1]
    inv_mu = 1.0 / mu
    s_add = mu if is_f else 1.0
    k = scratch[0]
    w = scratch[1]
    u = scratch[2]
    gain = scratch[3]
    a = scratch[4]
    hx = np.empty(m)
    n_bad = 0
    n_limited = 0
    for i in range(start, rows):
        finite = True
        for j in range(n):
            if not math.isfinite(hs[i, j]):
                finite = False
        for c in range(m):
            if not math.isfinite(g[i, c]):
                finite = False
        if not finite:
            n_bad += 1
            continue
        if not cont[i] or i != previous + 1:
            has_prev = False  # chain broken (or a row skipped): no noise cross term
        previous = i
        # h X̂, hᵀP = (P h)ᵀ, w = hᵀQ
        for c in range(m):
            hx[c] = 0.0
        for c in range(n):
            k[c] = 0.0
            w[c] = 0.0
        for j in range(n):
            hj = hs[i, j]
            for c in range(m):
                hx[c] += hj * x[j, c]
            for c in range(n):
                k[c] += hj * p[j, c]
                w[c] += hj * q[j, c]
        hph = 0.0
        hqh = 0.0
        for j in range(n):
            hph += k[j] * hs[i, j]
            hqh += w[j] * hs[i, j]
        s = hph + s_add
        if not (s > 0.0 and math.isfinite(s)):
            return i, n_bad, has_prev, n_limited, trace
        for c in range(m):
            res[i, c] = g[i, c] - hx[c]
        inv_s = 1.0 / s
        inv_root = 1.0 / math.sqrt(s)
        for j in range(n):
            gain[j] = k[j] * inv_s
            u[j] = k[j] * inv_root
            a[j] = gain[j] * (hqh + 1.0) - w[j]
        var = 1.0 + hqh
        if rho != 0.0 and has_prev:
            # Cov(X̃_{t−1}, n_t)/σ² = ρ g_{t−1}: in e_t and X̃_t
            hc = 0.0
            for j in range(n):
                hc += hs[i, j] * (rho * g_prev[j])
            var -= 2.0 * hc
            for j in range(n):
                cross = rho * g_prev[j] - gain[j] * hc  # (I − g hᵀ) c
                a[j] += cross
                w[j] -= cross
        for j in range(n):
            g_prev[j] = gain[j]
        has_prev = True
        innov[i] = max(var, 1e-12)
        if drift_f != 0.0:
            for r in range(n):
                for c in range(n):
                    q[r, c] += drift_f * p[r, c]
        # X̂ + g eᵀ, P − u uᵀ, Q − w gᵀ + g aᵀ
        for r in range(n):
            gr = gain[r]
            for c in range(m):
                x[r, c] += gr * res[i, c]
            ur = u[r]
            wr = w[r]
            for c in range(n):
                p[r, c] += -(ur * u[c])
                q[r, c] += wr * -gain[c] + gr * a[c]
        if is_f:
            uu = 0.0
            for j in range(n):
                uu += u[j] * u[j]
            trace -= uu
            if trace * inv_mu <= limit:
                for r in range(n):
                    for c in range(n):
                        p[r, c] *= inv_mu
                trace *= inv_mu
            else:
                n_limited += 1
        else:
            # RLS-SF's affine map (1 − τ_min/τ_max) P̄ + τ_min I, the drift on Q's diagonal
            for r in range(n):
                for c in range(n):
                    p[r, c] *= keep
                p[r, r] += tau_min
                q[r, r] += q_shift
    return rows, n_bad, has_prev, n_limited, trace


def _push_noise(
    res: np.ndarray,
    innov: np.ndarray,
    buf: np.ndarray,
    buf_sum: np.ndarray,
    pos: int,
    filled: int,
) -> tuple[int, int]:
    """Push the used rows' standardised squared residuals ``e² / innov`` into the window.

    The arithmetic of :meth:`RecursiveLeastSquares._push_noise` (its sums along the rows are
    numpy's sequential ones). Returns the new ``(position, filled)``.
    """
    rows, m = res.shape
    window = buf.shape[0]
    used = 0
    for i in range(rows):
        if math.isfinite(innov[i]):
            used += 1
    if used == 0:
        return pos, filled
    w2 = np.empty((used, m))
    r = 0
    for i in range(rows):
        if math.isfinite(innov[i]):
            for c in range(m):
                w2[r, c] = res[i, c] * res[i, c] / innov[i]
            r += 1
    if used >= window:
        for t in range(window):
            for c in range(m):
                buf[t, c] = w2[used - window + t, c]
        _sum_rows(buf, buf_sum)
        return 0, window
    end = pos + used
    if end <= window:
        for c in range(m):
            new = 0.0
            old = 0.0
            for t in range(used):
                new += w2[t, c]
                old += buf[pos + t, c]
            buf_sum[c] += new - old
        for t in range(used):
            for c in range(m):
                buf[pos + t, c] = w2[t, c]
    else:
        first = window - pos
        for t in range(used):
            slot = pos + t if t < first else t - first
            for c in range(m):
                buf[slot, c] = w2[t, c]
        _sum_rows(buf, buf_sum)
    pos = end % window
    filled = min(window, filled + used)
    if pos == 0:  # once per window: remove the running sum's rounding drift
        _sum_rows(buf, buf_sum)
    return pos, filled


def _sum_rows(a: np.ndarray, out: np.ndarray) -> None:
    """``out[...] = a.sum(axis=0)`` in numpy's order for a C-contiguous ``a`` (row by row)."""
    for c in range(a.shape[1]):
        out[c] = a[0, c]
    for t in range(1, a.shape[0]):
        for c in range(a.shape[1]):
            out[c] += a[t, c]


_sum_rows = _jit(_sum_rows)
run_rows = _jit(_run_rows)
push_noise = _jit(_push_noise)
