"""Align PMU reports from several streams by timestamp into 1-s measurement rows.

PMUs report every 100 ms (or at any DATA_RATE); the controller wants one row per UTC
second with every PMU's values. The :class:`Aligner` files each report under the second
of its timestamp (SOC), waits until the second is complete (every PMU delivered
DATA_RATE reports) or until ``wait_s`` after its end, and then emits the row:

- ``reduction="average"``: the mean of the usable reports of the second: mean magnitude
  and circular-mean angle per channel (averaging the complex phasors instead would shrink
  the magnitude when the angle rotates, off-nominal frequency), mean frequency;
- ``reduction="decimate"``: the report at the top of the second (FRACSEC = 0) only.

Accounting is exact: every PMU report handed to :meth:`Aligner.add` ends up in exactly
one place, ``reports_in == reports_in_rows + pending + late_dropped + duplicates +
unknown_pmu + out_of_window + layout_mismatch``. A report for a second already emitted is
``late_dropped``; a second report with the same (PMU, SOC, FRACSEC) is a duplicate.
Reports flagged "do not use" (STAT data error bits) are counted in their row
(``n_reports``) but not used; a PMU without usable reports in a second is NaN there.
Rows are emitted in order, one per second without gaps from the first report on.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np
import pandas as pd

from voltsense._options import check_choice
from voltsense.errors import ConfigError
from voltsense.live.c37118 import ConfigFrame, DataFrame, PhasorSample

__all__ = ["Aligner", "AlignerCounters", "MeasurementRow", "PmuLayout", "rows_to_frame"]

logger = logging.getLogger(__name__)

Reduction = Literal["average", "decimate"]


@dataclass(frozen=True)
class PmuLayout:
    """What the aligner expects of one PMU.

    Parameters
    ----------
    idcode : int
        IDCODE of the PMU (of its block in the configuration).
    name : str
        Name used in column labels (for example the bus, ``"B03"``).
    voltage_channels, current_channels : tuple of str
        Labels of the voltage and current phasors, in the order the PMU's configuration
        lists phasors of each kind.
    """

    idcode: int
    name: str
    voltage_channels: tuple[str, ...]
    current_channels: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        object.__setattr__(self, "voltage_channels", tuple(self.voltage_channels))
        object.__setattr__(self, "current_channels", tuple(self.current_channels))

    @classmethod
    def from_config(
        cls, config: ConfigFrame, *, index: int = 0, name: str | None = None
    ) -> PmuLayout:
        """The layout of PMU block ``index`` of a configuration, named by its station."""
        pmu = config.pmus[index]
        return cls(
            pmu.idcode,
            name if name is not None else pmu.station_name,
            tuple(p.name for p in pmu.phasors if p.kind == "voltage"),
            tuple(p.name for p in pmu.phasors if p.kind == "current"),
        )


@dataclass(frozen=True)
class MeasurementRow:
    """The measurements of one UTC second.

    Attributes
    ----------
    timestamp : pandas.Timestamp
        Start of the second (tz-aware UTC).
    soc : int
        The same second as a Unix time [s].
    vm_v, va_rad : numpy.ndarray
        Voltage magnitudes [V] and angles [rad], one per :attr:`Aligner.voltage_columns`.
    im_a, ia_rad : numpy.ndarray
        Current magnitudes [A] and angles [rad], one per :attr:`Aligner.current_columns`.
    freq_hz : numpy.ndarray
        Mean frequency per PMU [Hz].
    n_reports : numpy.ndarray of int
        Reports of each PMU counted in this row.
    n_used : numpy.ndarray of int
        Reports of each PMU whose values entered the row.
    """

    timestamp: pd.Timestamp
    soc: int
    vm_v: np.ndarray
    va_rad: np.ndarray
    im_a: np.ndarray
    ia_rad: np.ndarray
    freq_hz: np.ndarray
    n_reports: np.ndarray
    n_used: np.ndarray


@dataclass(frozen=True)
class AlignerCounters:
    """Accounting of an :class:`Aligner` (PMU reports: one per PMU block of a frame)."""

    reports_in: int
    reports_in_rows: int
    reports_unused: int
    pending: int
    late_dropped: int
    duplicates: int
    unknown_pmu: int
    out_of_window: int
    layout_mismatch: int
    rows_emitted: int

    @property
    def balanced(self) -> bool:
        """True when every report is accounted for exactly once."""
        return self.reports_in == (
            self.reports_in_rows
            + self.pending
            + self.late_dropped
            + self.duplicates
            + self.unknown_pmu
            + self.out_of_window
            + self.layout_mismatch
        )


class _Report:
    __slots__ = ("current", "fracsec", "freq", "usable", "voltage")

    def __init__(
        self,
        fracsec: int,
        voltage: list[complex],
        current: list[complex],
        freq: float,
        usable: bool,
    ) -> None:
        self.fracsec = fracsec
        self.voltage = voltage
        self.current = current
        self.freq = freq
        self.usable = usable


class Aligner:
    """Turn reports of several PMUs into 1-s rows, by timestamp.

    Parameters
    ----------
    pmus : sequence of PmuLayout
        The PMUs expected, in column order.
    reduction : {"average", "decimate"}
        How the reports of a second become one value (see the module docstring).
    wait_s : float
        How long after the end of a second late reports are still waited for [s].
    max_age_s, max_future_s : float
        Reports whose second lies further in the past or future than this relative to
        the clock, at the first report, are refused as ``out_of_window`` [s]. After the
        first row only the future bound applies; the past is handled as late.
    clock : callable
        Wall clock in integer ns since the Unix epoch, used when ``now_ns`` is not given.
    """

    def __init__(
        self,
        pmus: Sequence[PmuLayout],
        *,
        reduction: Reduction = "average",
        wait_s: float = 0.5,
        max_age_s: float = 60.0,
        max_future_s: float = 5.0,
        clock: Callable[[], int] = time.time_ns,
    ) -> None:
        check_choice("Aligner", "reduction", reduction, ("average", "decimate"))
        problems = []
        if not pmus:
            problems.append("no PMU given")
        ids = [p.idcode for p in pmus]
        if len(set(ids)) != len(ids):
            problems.append(f"IDCODEs are not unique: {ids}")
        names = [p.name for p in pmus]
        if len(set(names)) != len(names):
            problems.append(f"PMU names are not unique: {names}")
        for name, value in (
            ("wait_s", wait_s),
            ("max_age_s", max_age_s),
            ("max_future_s", max_future_s),
        ):
            if not value >= 0:
                problems.append(f"{name} must be >= 0, got {value!r}")
        if problems:
            raise ConfigError(problems, source="Aligner")
        self.pmus = tuple(pmus)
        self.reduction: Reduction = reduction
        self.wait_ns = round(wait_s * 1e9)
        self.max_age_s = max_age_s
        self.max_future_s = max_future_s
        self.clock = clock
        self._index = {p.idcode: k for k, p in enumerate(self.pmus)}
        self.voltage_columns = tuple(f"{p.name}.{c}" for p in self.pmus for c in p.voltage_channels)
        self.current_columns = tuple(f"{p.name}.{c}" for p in self.pmus for c in p.current_channels)
        self._v_slices: list[slice] = []
        self._i_slices: list[slice] = []
        v = i = 0
        for p in self.pmus:
            self._v_slices.append(slice(v, v + len(p.voltage_channels)))
            self._i_slices.append(slice(i, i + len(p.current_channels)))
            v += len(p.voltage_channels)
            i += len(p.current_channels)
        self._pending: dict[int, dict[int, dict[int, _Report]]] = {}
        self._expected: dict[int, int | None] = {}
        self._maps: dict[
            int, tuple[ConfigFrame, list[tuple[int, tuple[int, ...], tuple[int, ...]] | None]]
        ] = {}
        self._next: int | None = None
        self._n = dict.fromkeys(
            (
                "reports_in",
                "reports_in_rows",
                "reports_unused",
                "pending",
                "late_dropped",
                "duplicates",
                "unknown_pmu",
                "out_of_window",
                "layout_mismatch",
                "rows_emitted",
            ),
            0,
        )

    @property
    def pmu_names(self) -> tuple[str, ...]:
        """PMU names in column order."""
        return tuple(p.name for p in self.pmus)

    @property
    def counters(self) -> AlignerCounters:
        """A snapshot of the accounting."""
        return AlignerCounters(**self._n)

    def _mapping(
        self, config: ConfigFrame
    ) -> list[tuple[int, tuple[int, ...], tuple[int, ...]] | None]:
        """Per PMU block of ``config``: (layout index, voltage indices, current indices),
        None for an unknown IDCODE, or (-1, (), ()) for a layout mismatch."""
        entry = self._maps.get(id(config))
        if entry is not None and entry[0] is config:
            return entry[1]
        out: list[tuple[int, tuple[int, ...], tuple[int, ...]] | None] = []
        for block in config.pmus:
            k = self._index.get(block.idcode)
            if k is None:
                out.append(None)
                continue
            layout = self.pmus[k]
            vi, ii = block.voltage_indices, block.current_indices
            if len(vi) != len(layout.voltage_channels) or len(ii) != len(layout.current_channels):
                logger.warning(
                    "PMU %s (IDCODE %d) sends %d voltage, %d current phasors; expected %d and %d",
                    layout.name,
                    block.idcode,
                    len(vi),
                    len(ii),
                    len(layout.voltage_channels),
                    len(layout.current_channels),
                )
                out.append((-1, (), ()))
                continue
            out.append((k, vi, ii))
            self._expected[k] = config.data_rate if config.data_rate > 0 else None
        if len(self._maps) > 64:
            self._maps.clear()
        self._maps[id(config)] = (config, out)
        return out

    def add(
        self, frame: DataFrame, config: ConfigFrame, *, now_ns: int | None = None
    ) -> list[MeasurementRow]:
        """File the reports of a decoded data frame; return the rows that became ready."""
        now = self.clock() if now_ns is None else now_ns
        mapping = self._mapping(config)
        soc = frame.timestamp.soc
        fracsec = frame.timestamp.fracsec
        now_s = now // 1_000_000_000
        for entry, sample in zip(mapping, frame.pmus, strict=False):
            self._n["reports_in"] += 1
            if entry is None:
                self._n["unknown_pmu"] += 1
                continue
            k, vi, ii = entry
            if k < 0:
                self._n["layout_mismatch"] += 1
                continue
            if self._next is not None and soc < self._next:
                self._n["late_dropped"] += 1
                continue
            if soc > now_s + self.max_future_s or (
                self._next is None and soc < now_s - self.max_age_s
            ):
                self._n["out_of_window"] += 1
                continue
            if self._next is None:
                self._next = soc
            second = self._pending.setdefault(soc, {})
            reports = second.setdefault(k, {})
            if fracsec in reports:
                self._n["duplicates"] += 1
                continue
            reports[fracsec] = self._report(sample, fracsec, vi, ii)
            self._n["pending"] += 1
        return self.poll(now_ns=now)

    @staticmethod
    def _report(
        sample: PhasorSample, fracsec: int, vi: tuple[int, ...], ii: tuple[int, ...]
    ) -> _Report:
        ph = sample.phasors
        return _Report(
            fracsec, [ph[j] for j in vi], [ph[j] for j in ii], sample.freq_hz, sample.stat.usable
        )

    def _complete(self, soc: int) -> bool:
        second = self._pending.get(soc)
        if second is None:
            return False
        for k in range(len(self.pmus)):
            expected = self._expected.get(k)
            if expected is None or len(second.get(k, ())) < expected:
                return False
        return True

    def poll(self, *, now_ns: int | None = None) -> list[MeasurementRow]:
        """Emit the rows whose second is complete or whose waiting time has passed."""
        now = self.clock() if now_ns is None else now_ns
        rows = []
        while self._next is not None:
            s = self._next
            if now >= (s + 1) * 1_000_000_000 + self.wait_ns or self._complete(s):
                rows.append(self._row(s))
                self._next = s + 1
            else:
                break
        return rows

    def flush(self) -> list[MeasurementRow]:
        """Emit every pending second now, complete or not (at shutdown)."""
        rows = []
        if self._next is not None and self._pending:
            last = max(self._pending)
            while self._next <= last:
                rows.append(self._row(self._next))
                self._next += 1
        return rows

    def _row(self, soc: int) -> MeasurementRow:
        second = self._pending.pop(soc, {})
        n_pmu = len(self.pmus)
        vm = np.full(len(self.voltage_columns), np.nan)
        va = np.full(len(self.voltage_columns), np.nan)
        im = np.full(len(self.current_columns), np.nan)
        ia = np.full(len(self.current_columns), np.nan)
        freq = np.full(n_pmu, np.nan)
        n_reports = np.zeros(n_pmu, dtype=np.int64)
        n_used = np.zeros(n_pmu, dtype=np.int64)
        for k, reports in second.items():
            n_reports[k] = len(reports)
            use = [r for r in reports.values() if r.usable]
            if self.reduction == "decimate":
                use = [r for r in use if r.fracsec == 0]
            n_used[k] = len(use)
            if not use:
                continue
            if self._v_slices[k].stop > self._v_slices[k].start:
                vm[self._v_slices[k]], va[self._v_slices[k]] = _reduce([r.voltage for r in use])
            if self._i_slices[k].stop > self._i_slices[k].start:
                im[self._i_slices[k]], ia[self._i_slices[k]] = _reduce([r.current for r in use])
            freqs = [r.freq for r in use if not math.isnan(r.freq)]
            if freqs:
                freq[k] = sum(freqs) / len(freqs)
        counted = int(n_reports.sum())
        self._n["pending"] -= counted
        self._n["reports_in_rows"] += counted
        self._n["reports_unused"] += counted - int(n_used.sum())
        self._n["rows_emitted"] += 1
        return MeasurementRow(
            pd.Timestamp(soc, unit="s", tz="UTC"), soc, vm, va, im, ia, freq, n_reports, n_used
        )


def _reduce(phasors: list[list[complex]]) -> tuple[np.ndarray, np.ndarray]:
    """Mean magnitude and circular-mean angle per channel, ignoring NaN values."""
    z = np.asarray(phasors, dtype=complex)
    mag = np.abs(z)
    with np.errstate(invalid="ignore", divide="ignore"):
        unit = np.where(mag > 0, z / np.where(mag > 0, mag, 1.0), 0.0)
    ok = ~np.isnan(z)
    counts = ok.sum(axis=0)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean_mag = np.where(counts > 0, np.where(ok, mag, 0.0).sum(axis=0) / counts, np.nan)
        direction = np.where(ok, unit, 0.0).sum(axis=0)
        angle = np.where(counts > 0, np.angle(direction), np.nan)
    return mean_mag, angle


def rows_to_frame(rows: Sequence[MeasurementRow], aligner: Aligner) -> pd.DataFrame:
    """Rows as a table: a UTC :class:`pandas.DatetimeIndex` named ``timestamp`` and columns
    ``vm_v.<pmu>.<channel>``, ``va_rad.…``, ``im_a.…``, ``ia_rad.…``, ``freq_hz.<pmu>`` and
    ``n_reports.<pmu>``."""
    index = pd.DatetimeIndex([r.timestamp for r in rows], name="timestamp")
    if index.tz is None:
        index = index.tz_localize("UTC")
    blocks = []
    for prefix, attr, cols in (
        ("vm_v", "vm_v", aligner.voltage_columns),
        ("va_rad", "va_rad", aligner.voltage_columns),
        ("im_a", "im_a", aligner.current_columns),
        ("ia_rad", "ia_rad", aligner.current_columns),
        ("freq_hz", "freq_hz", aligner.pmu_names),
        ("n_reports", "n_reports", aligner.pmu_names),
    ):
        values = np.array([getattr(r, attr) for r in rows]).reshape(len(rows), len(cols))
        blocks.append(pd.DataFrame(values, index=index, columns=[f"{prefix}.{c}" for c in cols]))
    return pd.concat(blocks, axis=1)
