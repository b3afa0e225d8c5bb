"""The STAT word of a data frame (C37.118.2-2011, Table 7).

=========  ======================================================================
bits       meaning
=========  ======================================================================
15-14      data error: 0 good, 1 PMU error (no information about data),
           2 PMU in test mode or absent data inserted by a PDC (do not use),
           3 PMU error (do not use)
13         PMU sync: 0 = in sync with a UTC traceable time source, 1 = not
12         data sorting: 0 = by time stamp, 1 = by arrival
11         PMU trigger detected
10         configuration change: set for one minute before a change
9          data modified by post-processing
8-6        PMU time quality: 0 not used (2005 profile), 1 < 100 ns, 2 < 1 µs,
           3 < 10 µs, 4 < 100 µs, 5 < 1 ms, 6 < 10 ms, 7 > 10 ms or unknown
5-4        unlocked time: 0 locked or unlocked < 10 s, 1 < 100 s, 2 < 1000 s,
           3 > 1000 s
3-0        trigger reason: 0 manual, 1 magnitude low, 2 magnitude high,
           3 phase-angle difference, 4 frequency high or low, 5 df/dt high,
           6 reserved, 7 digital, 8-15 user defined
=========  ======================================================================
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum

from voltsense.live.c37118.common import FrameError

__all__ = ["DataError", "Stat", "TriggerReason"]


class DataError(IntEnum):
    """Bits 15-14 of STAT."""

    GOOD = 0
    PMU_ERROR = 1
    TEST_MODE = 2
    ERROR_DO_NOT_USE = 3


class TriggerReason(IntEnum):
    """Bits 3-0 of STAT (8-15 are user defined and kept as plain integers)."""

    MANUAL = 0
    MAGNITUDE_LOW = 1
    MAGNITUDE_HIGH = 2
    PHASE_ANGLE_DIFF = 3
    FREQUENCY_HIGH_OR_LOW = 4
    DF_DT_HIGH = 5
    RESERVED = 6
    DIGITAL = 7


@dataclass(frozen=True, slots=True)
class Stat:
    """Decoded STAT word; the default is all bits zero (good data, in sync).

    Parameters
    ----------
    data_error : int
        0..3, see :class:`DataError`.
    in_sync : bool
        PMU synchronised to UTC (bit 13 clear).
    sorted_by_arrival : bool
        Bit 12.
    trigger : bool
        Bit 11, PMU trigger detected.
    config_change : bool
        Bit 10, the configuration changes within a minute.
    data_modified : bool
        Bit 9.
    time_quality : int
        0..7, PMU time quality (bits 8-6). 0 means "not used"; the default, because it is
        also what readers of the 2005 profile expect.
    unlocked_time : int
        0..3 (bits 5-4).
    trigger_reason : int
        0..15 (bits 3-0), see :class:`TriggerReason`.
    """

    data_error: int = 0
    in_sync: bool = True
    sorted_by_arrival: bool = False
    trigger: bool = False
    config_change: bool = False
    data_modified: bool = False
    time_quality: int = 0
    unlocked_time: int = 0
    trigger_reason: int = 0

    def __post_init__(self) -> None:
        problems = self.validate()
        if problems:
            raise FrameError("out_of_range", "; ".join(problems))

    @property
    def word(self) -> int:
        """The 16-bit STAT word."""
        return (
            (self.data_error & 0x3) << 14
            | (0 if self.in_sync else 1) << 13
            | int(self.sorted_by_arrival) << 12
            | int(self.trigger) << 11
            | int(self.config_change) << 10
            | int(self.data_modified) << 9
            | (self.time_quality & 0x7) << 6
            | (self.unlocked_time & 0x3) << 4
            | (self.trigger_reason & 0xF)
        )

    @classmethod
    def from_word(cls, word: int) -> Stat:
        """Decode a 16-bit STAT word (cached: streams repeat the same few words)."""
        cached = _CACHE.get(word)
        if cached is None:
            cached = cls(
                (word >> 14) & 0x3,
                not (word >> 13) & 1,
                bool((word >> 12) & 1),
                bool((word >> 11) & 1),
                bool((word >> 10) & 1),
                bool((word >> 9) & 1),
                (word >> 6) & 0x7,
                (word >> 4) & 0x3,
                word & 0xF,
            )
            if len(_CACHE) < 4096:
                _CACHE[word] = cached
        return cached

    @property
    def usable(self) -> bool:
        """True when the data error bits say the values may be used (bits 15-14 = 0)."""
        return self.data_error == DataError.GOOD

    def validate(self) -> list[str]:
        """Problems that stop this STAT being encoded (empty if none)."""
        problems = []
        for name, value, top in (
            ("data_error", self.data_error, 3),
            ("time_quality", self.time_quality, 7),
            ("unlocked_time", self.unlocked_time, 3),
            ("trigger_reason", self.trigger_reason, 15),
        ):
            if not 0 <= value <= top:
                problems.append(f"STAT {name}={value} outside 0..{top}")
        return problems


_CACHE: dict[int, Stat] = {}
