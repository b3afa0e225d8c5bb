"""BLAS thread pinning for the small dense products of the power flow (issue 13).

The power flow's matrix products are small (a feeder has tens to hundreds of buses): BLAS
threads gain nothing on them, and on a loaded machine they oversubscribe the cores, where a
300-snapshot flow on a 44-bus feeder was measured 50x slower. :func:`single_threaded` pins the
BLAS libraries loaded in the process to one thread for the duration of a block and restores
their setting after it.

The setting is process-wide (BLAS has no per-thread one): code running BLAS in other Python
threads at the same time is pinned too while the block runs.
"""

from __future__ import annotations

import contextlib
import threading
from collections.abc import Iterator
from typing import Any

_lock = threading.Lock()
_blas: list[Any] | None = None
_depth = 0
_saved: list[int] = []


def _blas_controllers() -> list[Any]:
    """The threadpoolctl controllers of the loaded BLAS libraries (looked up once)."""
    global _blas
    if _blas is None:
        try:
            from threadpoolctl import ThreadpoolController

            _blas = [c for c in ThreadpoolController().lib_controllers if c.user_api == "blas"]
        except Exception:  # threadpoolctl missing or a library it cannot drive: no pinning
            _blas = []
    return _blas


@contextlib.contextmanager
def single_threaded(enabled: bool = True) -> Iterator[None]:
    """Run the block with every BLAS library at one thread (re-entrant; no-op if disabled)."""
    global _depth, _saved
    if not enabled:
        yield
        return
    libs = _blas_controllers()
    with _lock:
        if _depth == 0:
            _saved = [lib.num_threads for lib in libs]
            for lib in libs:
                if lib.num_threads != 1:
                    lib.set_num_threads(1)
        _depth += 1
    try:
        yield
    finally:
        with _lock:
            _depth -= 1
            if _depth == 0:
                for lib, n in zip(libs, _saved, strict=True):
                    if n != 1:
                        lib.set_num_threads(n)
