"""Reassemble whole frames from the byte chunks of a TCP stream.

TCP delivers bytes, not frames: a read may hold half a frame or several. The
:class:`FrameReassembler` buffers chunks and yields every whole, CRC-valid frame. After
garbage (bytes that are not a frame, a frame with a bad CRC, a corrupted FRAMESIZE) it
resynchronises on the next SYNC byte that starts a valid frame, and counts what it threw
away: bytes, and "rejections" (each maximal run of discarded bytes is one rejection,
filed under the reason that started it).
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field

from voltsense.live.c37118.common import MIN_FRAME_SIZE, SUPPORTED_VERSIONS, RejectReason
from voltsense.live.c37118.crc import crc_ccitt

__all__ = ["FrameReassembler", "StreamCounters"]


def _second_byte_reason(b: int) -> RejectReason | None:
    if b & 0x80:
        return "bad_sync"
    if (b >> 4) & 0x7 > 5:
        return "unknown_frame_type"
    if b & 0x0F not in SUPPORTED_VERSIONS:
        return "unsupported_version"
    return None


_SECOND = tuple(_second_byte_reason(b) for b in range(256))


@dataclass(frozen=True)
class StreamCounters:
    """What a :class:`FrameReassembler` has seen so far.

    Attributes
    ----------
    frames : int
        Whole, CRC-valid frames yielded.
    bytes_received : int
        Bytes fed in.
    bytes_discarded : int
        Bytes thrown away as not part of any valid frame.
    rejected : dict of str to int
        Runs of discarded bytes, by the reason that started each run.
    """

    frames: int
    bytes_received: int
    bytes_discarded: int
    rejected: dict[str, int] = field(default_factory=dict)

    @property
    def frames_rejected(self) -> int:
        """Number of rejections (runs of garbage), all reasons together."""
        return sum(self.rejected.values())


class FrameReassembler:
    """Turn TCP byte chunks into whole frames, resynchronising after garbage.

    Parameters
    ----------
    max_frame_size : int
        Largest FRAMESIZE accepted [bytes]; a smaller bound shortens the wait before a
        corrupted, huge FRAMESIZE is given up. 65535 (the protocol maximum) by default.

    Examples
    --------
    >>> r = FrameReassembler()
    >>> frames = r.feed(chunk)          # doctest: +SKIP
    >>> r.counters.bytes_discarded      # doctest: +SKIP
    """

    def __init__(self, *, max_frame_size: int = 0xFFFF) -> None:
        if not MIN_FRAME_SIZE <= max_frame_size <= 0xFFFF:
            raise ValueError(f"max_frame_size {max_frame_size} outside 16..65535")
        self.max_frame_size = max_frame_size
        self._buf = bytearray()
        self._frames = 0
        self._received = 0
        self._discarded = 0
        self._rejected: Counter[str] = Counter()
        self._in_garbage = False
        self._scan_rel = 1

    @property
    def pending(self) -> int:
        """Bytes held back, waiting for the rest of a frame."""
        return len(self._buf)

    @property
    def counters(self) -> StreamCounters:
        """A snapshot of the counters."""
        return StreamCounters(self._frames, self._received, self._discarded, dict(self._rejected))

    def reset(self) -> None:
        """Forget buffered bytes (on a new connection); they count as discarded."""
        if self._buf:
            self._discard(len(self._buf), "truncated")
            self._buf.clear()
        self._in_garbage = False

    def _discard(self, count: int, reason: RejectReason) -> None:
        self._discarded += count
        self._scan_rel = 1
        if not self._in_garbage:
            self._in_garbage = True
            self._rejected[reason] += 1

    def _embedded(self, pos: int, n: int) -> int:
        """Start of a complete valid frame after ``pos`` (the incomplete candidate), or -1."""
        buf = self._buf
        top = self.max_frame_size
        first_incomplete = -1
        j = buf.find(0xAA, pos + self._scan_rel)
        while 0 <= j <= n - 4:
            size = (buf[j + 2] << 8) | buf[j + 3]
            if _SECOND[buf[j + 1]] is None and MIN_FRAME_SIZE <= size <= top:
                end = j + size
                if end <= n:
                    frame = bytes(buf[j:end])
                    if crc_ccitt(memoryview(frame)[:-2]) == int.from_bytes(frame[-2:], "big"):
                        return j
                elif first_incomplete < 0:
                    first_incomplete = j
            j = buf.find(0xAA, j + 1)
        self._scan_rel = (first_incomplete if first_incomplete >= 0 else max(n - 3, pos + 1)) - pos
        return -1

    def feed(self, chunk: bytes | bytearray | memoryview) -> list[bytes]:
        """Add received bytes; return the whole, CRC-valid frames now complete, in order."""
        buf = self._buf
        buf += chunk
        self._received += len(chunk)
        out: list[bytes] = []
        pos = 0
        n = len(buf)
        top = self.max_frame_size
        while n - pos >= 4:
            if buf[pos] != 0xAA:
                j = buf.find(0xAA, pos + 1)
                if j < 0:
                    j = n
                self._discard(j - pos, "bad_sync")
                pos = j
                continue
            reason = _SECOND[buf[pos + 1]]
            if reason is not None:
                self._discard(1, reason)
                pos += 1
                continue
            size = (buf[pos + 2] << 8) | buf[pos + 3]
            if not MIN_FRAME_SIZE <= size <= top:
                self._discard(1, "bad_size")
                pos += 1
                continue
            end = pos + size
            if end > n:
                j = self._embedded(pos, n)
                if j < 0:
                    break
                self._discard(j - pos, "bad_size")
                pos = j
                continue
            frame = bytes(buf[pos:end])
            if crc_ccitt(memoryview(frame)[:-2]) == int.from_bytes(frame[-2:], "big"):
                out.append(frame)
                self._frames += 1
                self._in_garbage = False
                self._scan_rel = 1
                pos = end
            else:
                self._discard(1, "bad_crc")
                pos += 1
        if pos:
            del buf[:pos]
        return out
