"""The first-order recursion ``y_t = x_t + c·y_{t−1}`` along the first axis, compiled.

The MA(1) prewhitening (:mod:`voltsense.estimation.prewhiten`) and the Ornstein-Uhlenbeck
profiles of the scenario (:mod:`voltsense.scenario.profiles`) need only this one filter.
``scipy.signal.lfilter`` did it, but importing ``scipy.signal`` costs about 1.1 s in a fresh
process (it pulls in ``scipy.stats``; docs/performance.md, fifth round), more than the whole
filtering of a day. numba is loaded for the RLS kernel anyway; it is imported here at the
first call, not with the module. Where numba cannot be loaded, the same recursion runs as a
loop of numpy row operations (slower, the same numbers).

The arithmetic is lfilter's for ``b = [1]``, ``a = [1, −c]``: ``y_t = x_t + (c·y_{t−1})``, the
initial state entering as ``y_0 = x_0 + c·y_{−1}``, so the results are the same to the bit.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from typing import Any

import numpy as np
from numpy.typing import NDArray

__all__ = ["ar1_filter"]

logger = logging.getLogger(__name__)


def _ar1_rows(x: np.ndarray, c: float, prev: np.ndarray, has_prev: bool, out: np.ndarray) -> None:
    rows, cols = x.shape
    for j in range(cols):
        out[0, j] = x[0, j] + c * prev[j] if has_prev else x[0, j]
    for t in range(1, rows):
        for j in range(cols):
            out[t, j] = x[t, j] + c * out[t - 1, j]


def _ar1_rows_numpy(
    x: np.ndarray, c: float, prev: np.ndarray, has_prev: bool, out: np.ndarray
) -> None:
    out[0] = x[0] + c * prev if has_prev else x[0]
    for t in range(1, x.shape[0]):
        np.add(x[t], c * out[t - 1], out=out[t])


_kernel: Callable[..., Any] | None = None


def _load() -> Callable[..., Any]:
    global _kernel
    if _kernel is None:
        try:
            from voltsense._numba import njit_cached

            compiled = njit_cached(_ar1_rows)
            probe = np.ones((2, 1))
            compiled(probe, 0.5, np.zeros(1), False, np.empty_like(probe))
            _kernel = compiled
        except Exception as exc:  # a broken numba must not stop a run: the loop gives the same
            logger.warning("AR(1) filter: numba unavailable (%s); using numpy rows", exc)
            _kernel = _ar1_rows_numpy
    return _kernel


def ar1_filter(
    x: NDArray[np.float64], c: float, previous: NDArray[np.float64] | None = None
) -> NDArray[np.float64]:
    """``y_t = x_t + c·y_{t−1}`` down the rows of ``x``.

    Parameters
    ----------
    x : numpy.ndarray, shape (T,) or (T, n)
        Input, filtered along axis 0.
    c : float
        Coefficient of the previous output.
    previous : numpy.ndarray, shape (n,) or (), optional
        ``y_{−1}``, the output before the first row; None: the recursion starts at
        ``y_0 = x_0``.

    Returns
    -------
    numpy.ndarray, shaped like ``x``
    """
    a = np.ascontiguousarray(x, dtype=np.float64)
    flat = a.ndim == 1
    a2 = a.reshape(-1, 1) if flat else a
    out = np.empty_like(a2)
    if a2.shape[0]:
        has_prev = previous is not None
        prev = (
            np.ascontiguousarray(previous, dtype=np.float64).reshape(-1)
            if has_prev
            else np.zeros(a2.shape[1])
        )
        _load()(a2, float(c), prev, has_prev, out)
    return out.reshape(-1) if flat else out
