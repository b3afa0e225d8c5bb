"""numba's ``njit`` as voltsense compiles with it: cached on disk where it can be.

Imported only by the compiled kernels (:mod:`voltsense.estimation._rls_kernel`,
:mod:`voltsense._ar1` on first use), so that ``import voltsense`` does not pay for numba.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable
from typing import Any

import numba

__all__ = ["njit_cached"]


def njit_cached(fn: Callable[..., Any]) -> Any:
    """``numba.njit(cache=True, nogil=True)``, or without the disk cache when numba finds no
    writable cache directory for ``fn``'s file (a read-only install without a user cache).
    No ``fastmath``: no reassociation, no fused multiply-adds."""
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", numba.NumbaWarning)
            return numba.njit(cache=True, nogil=True)(fn)
    except RuntimeError:  # "cannot cache function ...: no locator available for file ..."
        return numba.njit(cache=False, nogil=True)(fn)
