"""A ring buffer of 1-s measurement rows: the loop's window onto the recent past."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from voltsense.errors import InputDataError

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class WindowView:
    """Rows of the window in time order (copies).

    Attributes
    ----------
    second : int array (T,)
        Time of each row [s since the epoch of the loop's clock, integer seconds].
    vm_pu : (T, n_pmu)
        Measured voltage magnitudes at the PMU buses, slack included [pu].
    p_kw, q_kvar : (T, n_inj)
        Measured injections at the injection buses [kW], [kvar].
    ghi, temp_air : (T,)
        Measured irradiance [W/m²] and air temperature [°C].
    """

    second: NDArray[np.int64]
    vm_pu: FloatArray
    p_kw: FloatArray
    q_kvar: FloatArray
    ghi: FloatArray
    temp_air: FloatArray


class MeasurementWindow:
    """Keeps the last ``capacity`` seconds of measurements; one row per second.

    A second that arrives twice replaces nothing (the first is kept and the duplicate is
    counted); a second older than the newest row is counted as late and dropped: rows stay in
    time order, and nothing is double-counted.
    """

    def __init__(self, capacity: int, n_pmu: int, n_inj: int) -> None:
        self.capacity = int(capacity)
        self.n_pmu = n_pmu
        self.n_inj = n_inj
        self._second = np.full(self.capacity, -1, dtype=np.int64)
        self._vm = np.full((self.capacity, n_pmu), np.nan)
        self._p = np.full((self.capacity, n_inj), np.nan)
        self._q = np.full((self.capacity, n_inj), np.nan)
        self._ghi = np.full(self.capacity, np.nan)
        self._temp = np.full(self.capacity, np.nan)
        self.rows_written = 0  # total rows ever accepted
        self.duplicates = 0
        self.late = 0
        self.last_second: int | None = None

    def append(
        self,
        second: ArrayLike,
        vm_pu: ArrayLike,
        p_kw: ArrayLike,
        q_kvar: ArrayLike,
        ghi: ArrayLike,
        temp_air: ArrayLike,
    ) -> int:
        """Append one row or a block of rows (time first); return the number accepted."""
        sec = np.atleast_1d(np.asarray(second, dtype=np.int64))
        n = sec.size
        vm = np.asarray(vm_pu, dtype=float).reshape(n, self.n_pmu)
        p = np.asarray(p_kw, dtype=float).reshape(n, self.n_inj)
        q = np.asarray(q_kvar, dtype=float).reshape(n, self.n_inj)
        g = _along(ghi, n)
        ta = _along(temp_air, n)
        if n > 1 and bool((sec[1:] <= sec[:-1]).any()):
            raise InputDataError(
                "MeasurementWindow.append: a block must be strictly increasing in time"
            )
        if n and self.last_second is not None and sec[0] <= self.last_second:
            keep = sec > self.last_second
            dup = sec == self.last_second
            self.duplicates += int(dup.sum())
            self.late += int((~keep & ~dup).sum())
            if not keep.any():
                return 0
            sec, vm, p, q, g, ta = sec[keep], vm[keep], p[keep], q[keep], g[keep], ta[keep]
        elif not n:
            return 0
        if sec.size > self.capacity:
            sl = slice(-self.capacity, None)
            skipped = sec.size - self.capacity
            sec, vm, p, q, g, ta = sec[sl], vm[sl], p[sl], q[sl], g[sl], ta[sl]
            self.rows_written += skipped
        start = self.rows_written % self.capacity
        if start + sec.size <= self.capacity:  # one stretch of the ring
            at: slice | NDArray[np.int64] = slice(start, start + sec.size)
        else:
            at = (self.rows_written + np.arange(sec.size)) % self.capacity
        self._second[at] = sec
        self._vm[at] = vm
        self._p[at] = p
        self._q[at] = q
        self._ghi[at] = g
        self._temp[at] = ta
        self.rows_written += sec.size
        self.last_second = int(sec[-1])
        return int(sec.size)

    @property
    def n_rows(self) -> int:
        """Rows currently held."""
        return min(self.rows_written, self.capacity)

    def since(self, row_number: int) -> WindowView:
        """Rows with absolute row number ``>= row_number`` (clipped to what is still held)."""
        first = max(row_number, self.rows_written - self.n_rows)
        start = first % self.capacity
        stop = start + (self.rows_written - first)
        if stop <= self.capacity:  # one stretch of the ring: slices (copied)
            return WindowView(
                second=self._second[start:stop].copy(),
                vm_pu=self._vm[start:stop].copy(),
                p_kw=self._p[start:stop].copy(),
                q_kvar=self._q[start:stop].copy(),
                ghi=self._ghi[start:stop].copy(),
                temp_air=self._temp[start:stop].copy(),
            )
        idx = np.arange(first, self.rows_written) % self.capacity
        return WindowView(
            second=self._second[idx],  # fancy indexing copies
            vm_pu=self._vm[idx],
            p_kw=self._p[idx],
            q_kvar=self._q[idx],
            ghi=self._ghi[idx],
            temp_air=self._temp[idx],
        )

    def view(self) -> WindowView:
        """Every row held, in time order."""
        return self.since(0)


def _along(values: ArrayLike, n: int) -> FloatArray:
    """``values`` as ``(n,)`` floats: as they are when already so shaped (a block's), else
    broadcast (a scalar for every row); np.broadcast_to alone costs ~5 µs a call."""
    x = np.asarray(values, dtype=float)
    return x if x.shape == (n,) else np.broadcast_to(x, (n,))
