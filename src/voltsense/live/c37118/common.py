"""Words common to every C37.118.2-2011 frame: SYNC, FRAMESIZE, IDCODE, SOC, FRACSEC, CHK.

Every frame starts with the same 14 bytes and ends with a 2-byte CRC::

    SYNC(2) FRAMESIZE(2) IDCODE(2) SOC(4) FRACSEC(4) ... CHK(2)

SYNC is 0xAA followed by a byte whose bit 7 is reserved (0), bits 6-4 give the frame
type and bits 3-0 the version (1 = C37.118-2005, 2 = C37.118.2-2011). FRACSEC carries the
message time-quality byte in its top 8 bits and the fraction-of-second count (in units of
the configuration's TIME_BASE) in its low 24 bits.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from enum import IntEnum
from typing import Literal, get_args

from voltsense.errors import ProtocolError
from voltsense.live.c37118.crc import crc_ccitt

__all__ = [
    "EPOCH",
    "HEADER_SIZE",
    "MIN_FRAME_SIZE",
    "SUPPORTED_VERSIONS",
    "SYNC_BYTE",
    "FrameError",
    "FrameHeader",
    "FrameType",
    "RejectReason",
    "Timestamp",
    "check_frame",
    "peek_header",
]

SYNC_BYTE = 0xAA
#: SYNC + FRAMESIZE + IDCODE + SOC + FRACSEC.
HEADER_SIZE = 14
#: The smallest possible frame: the common header and CHK (an empty header frame).
MIN_FRAME_SIZE = HEADER_SIZE + 2
#: Versions this codec reads and writes (1 = 2005, 2 = 2011).
SUPPORTED_VERSIONS = (1, 2)

_COMMON = struct.Struct(">BBHHII")

RejectReason = Literal[
    "bad_sync",
    "bad_size",
    "truncated",
    "bad_crc",
    "unknown_frame_type",
    "unsupported_version",
    "unsupported_frame",
    "bad_field",
    "out_of_range",
    "config_missing",
    "config_mismatch",
    "unknown_idcode",
]
REJECT_REASONS: tuple[str, ...] = get_args(RejectReason)


class FrameError(ProtocolError):
    """A C37.118.2 frame is malformed or cannot be encoded.

    Parameters
    ----------
    reason : RejectReason
        Machine-readable reason, for counting (``"bad_crc"``, ``"truncated"``...).
    message : str
        What was wrong, for people.
    """

    def __init__(self, reason: RejectReason, message: str) -> None:
        self.reason: RejectReason = reason
        super().__init__(f"C37.118 {reason.replace('_', ' ')}: {message}")


class FrameType(IntEnum):
    """Frame type, bits 6-4 of the second SYNC byte."""

    DATA = 0
    HEADER = 1
    CFG1 = 2
    CFG2 = 3
    COMMAND = 4
    CFG3 = 5


@dataclass(frozen=True, slots=True)
class Timestamp:
    """SOC and FRACSEC of a frame, with the message time-quality flags.

    Parameters
    ----------
    soc : int
        Second of century: seconds since 1970-01-01 00:00 UTC, leap seconds excluded
        (32-bit unsigned).
    fracsec : int
        Fraction of the second as a count of ``1 / TIME_BASE`` (24-bit unsigned; must be
        below the configuration's TIME_BASE).
    time_quality : int
        Message time-quality code, 4 bits: 0 = clock locked to UTC, 1..11 = time within
        10^(n-10) s of UTC (1 = 1 ns ... 11 = 10 s), 15 = clock failure.
    leap_second_pending, leap_second_occurred, leap_second_delete : bool
        Leap-second flags (bits 4, 5 and 6 of the time-quality byte); ``delete`` is the
        direction (False = add a second).
    """

    soc: int = 0
    fracsec: int = 0
    time_quality: int = 0
    leap_second_pending: bool = False
    leap_second_occurred: bool = False
    leap_second_delete: bool = False

    @property
    def fracsec_word(self) -> int:
        """The 32-bit FRACSEC word: time-quality byte and 24-bit fraction."""
        flags = (
            (self.time_quality & 0x0F)
            | (0x10 if self.leap_second_pending else 0)
            | (0x20 if self.leap_second_occurred else 0)
            | (0x40 if self.leap_second_delete else 0)
        )
        return (flags << 24) | (self.fracsec & 0xFFFFFF)

    @classmethod
    def from_words(cls, soc: int, fracsec_word: int) -> Timestamp:
        """Timestamp from the SOC word and the 32-bit FRACSEC word (bit 31 ignored)."""
        flags = fracsec_word >> 24
        return cls(
            soc,
            fracsec_word & 0xFFFFFF,
            flags & 0x0F,
            bool(flags & 0x10),
            bool(flags & 0x20),
            bool(flags & 0x40),
        )

    @classmethod
    def from_unix_ns(cls, t_ns: int, time_base: int, *, time_quality: int = 0) -> Timestamp:
        """Timestamp of an instant given in integer nanoseconds since the Unix epoch.

        The fraction is rounded down to a whole count of ``1 / time_base``.
        """
        soc, rest_ns = divmod(int(t_ns), 1_000_000_000)
        fracsec = rest_ns * int(time_base) // 1_000_000_000
        return cls(soc, fracsec, time_quality)

    def to_unix_ns(self, time_base: int) -> int:
        """The instant in integer nanoseconds since the Unix epoch (fraction rounded)."""
        return self.soc * 1_000_000_000 + (self.fracsec * 1_000_000_000 + time_base // 2) // (
            time_base
        )

    def seconds(self, time_base: int) -> float:
        """The instant in seconds since the Unix epoch, as a float."""
        return self.soc + self.fracsec / time_base

    def validate(self) -> list[str]:
        """Problems that stop this timestamp being encoded (empty if none)."""
        problems = []
        if not 0 <= self.soc <= 0xFFFFFFFF:
            problems.append(f"SOC {self.soc} outside 0..4294967295")
        if not 0 <= self.fracsec <= 0xFFFFFF:
            problems.append(f"FRACSEC {self.fracsec} outside 0..16777215")
        if not 0 <= self.time_quality <= 15:
            problems.append(f"message time quality {self.time_quality} outside 0..15")
        return problems


#: The zero timestamp (1970-01-01 00:00:00 UTC), a default for frames built in code.
EPOCH = Timestamp()


@dataclass(frozen=True, slots=True)
class FrameHeader:
    """The common words of a frame, read without decoding its body."""

    frame_type: FrameType
    version: int
    size: int
    idcode: int
    timestamp: Timestamp


def peek_header(buf: bytes | bytearray | memoryview) -> FrameHeader:
    """Read and check the SYNC, FRAMESIZE, IDCODE, SOC and FRACSEC words.

    Raises
    ------
    FrameError
        ``truncated`` if fewer than 14 bytes, ``bad_sync`` if the first byte is not 0xAA
        or the reserved bit is set, ``unknown_frame_type`` for types 6 and 7,
        ``unsupported_version`` for versions other than 1 and 2, ``bad_size`` if FRAMESIZE
        is below the 16-byte minimum.
    """
    if len(buf) < HEADER_SIZE:
        raise FrameError("truncated", f"{len(buf)} bytes, fewer than the 14-byte frame header")
    sync, second, size, idcode, soc, fracsec = _COMMON.unpack_from(buf, 0)
    if sync != SYNC_BYTE:
        raise FrameError("bad_sync", f"first byte is 0x{sync:02X}, not 0xAA")
    if second & 0x80:
        raise FrameError("bad_sync", f"reserved bit 7 of SYNC byte 2 is set (0x{second:02X})")
    ftype = (second >> 4) & 0x07
    if ftype > 5:
        raise FrameError("unknown_frame_type", f"frame type {ftype} (SYNC 0xAA{second:02X})")
    version = second & 0x0F
    if version not in SUPPORTED_VERSIONS:
        raise FrameError("unsupported_version", f"version {version} (SYNC 0xAA{second:02X})")
    if size < MIN_FRAME_SIZE:
        raise FrameError("bad_size", f"FRAMESIZE {size} is below the minimum of 16 bytes")
    return FrameHeader(FrameType(ftype), version, size, idcode, Timestamp.from_words(soc, fracsec))


def check_frame(buf: bytes | bytearray | memoryview) -> FrameHeader:
    """Check a whole frame: header words, exact length and CRC.

    Raises
    ------
    FrameError
        As :func:`peek_header`, plus ``truncated`` if the buffer is shorter than
        FRAMESIZE, ``bad_size`` if it is longer, ``bad_crc`` if CHK does not match.
    """
    head = peek_header(buf)
    n = len(buf)
    if n < head.size:
        raise FrameError("truncated", f"FRAMESIZE says {head.size} bytes but only {n} arrived")
    if n > head.size:
        raise FrameError("bad_size", f"FRAMESIZE says {head.size} bytes but the buffer has {n}")
    expected = crc_ccitt(memoryview(buf)[: n - 2])
    got = (buf[n - 2] << 8) | buf[n - 1]
    if expected != got:
        raise FrameError("bad_crc", f"CHK is 0x{got:04X}, the frame's CRC is 0x{expected:04X}")
    return head


def pack_common(
    frame_type: FrameType, version: int, size: int, idcode: int, timestamp: Timestamp
) -> bytes:
    """The 14 common header bytes, after checking every field fits."""
    problems = timestamp.validate()
    if version not in SUPPORTED_VERSIONS:
        problems.append(f"version {version} is not one of {SUPPORTED_VERSIONS}")
    if not 1 <= idcode <= 65534:
        problems.append(f"IDCODE {idcode} outside 1..65534 (0 and 65535 are reserved)")
    if not MIN_FRAME_SIZE <= size <= 0xFFFF:
        problems.append(f"frame of {size} bytes does not fit FRAMESIZE (16..65535)")
    if problems:
        raise FrameError("out_of_range", "; ".join(problems))
    return _COMMON.pack(
        SYNC_BYTE,
        (int(frame_type) << 4) | version,
        size,
        idcode,
        timestamp.soc,
        timestamp.fracsec_word,
    )


def append_crc(body: bytes | bytearray) -> bytes:
    """``body`` followed by its CHK word."""
    return bytes(body) + crc_ccitt(body).to_bytes(2, "big")
