"""Frame reassembly from TCP chunks: any split, garbage in between, counting."""

from __future__ import annotations

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from voltsense.live.c37118 import (
    Command,
    CommandFrame,
    DataFrame,
    FrameReassembler,
    HeaderFrame,
    PhasorSample,
    Timestamp,
    encode_command,
    encode_config,
    encode_data,
    encode_header,
)

from .test_c37118_codec import simple_config

CFG = simple_config()


def frames(n: int) -> list[bytes]:
    out = [encode_config(CFG), encode_header(HeaderFrame(7, "a PMU", Timestamp(1, 0)))]
    for k in range(n):
        sample = PhasorSample((*tuple(complex(230 + k, k) for _ in range(3)), 1j, 2j, 3j), 50.0)
        out.append(
            encode_data(DataFrame(7, Timestamp(100 + k // 10, k % 10 * 100_000), (sample,)), CFG)
        )
    out.append(encode_command(CommandFrame(7, Command.TURN_ON, Timestamp(1, 0))))
    return out


FRAMES = frames(12)


def split(data: bytes, cuts: list[int]) -> list[bytes]:
    points = sorted({c % (len(data) + 1) for c in cuts})
    pieces, last = [], 0
    for p in [*points, len(data)]:
        pieces.append(data[last:p])
        last = p
    return pieces


@given(st.lists(st.integers(0, 10_000), max_size=40))
def test_any_split_gives_back_the_frames(cuts: list[int]) -> None:
    stream = b"".join(FRAMES)
    r = FrameReassembler()
    out = []
    for piece in split(stream, cuts):
        out += r.feed(piece)
    assert out == FRAMES
    c = r.counters
    assert c.frames == len(FRAMES) and c.bytes_discarded == 0 and c.frames_rejected == 0
    assert c.bytes_received == len(stream) and r.pending == 0


garbage = st.binary(min_size=1, max_size=60)


@settings(max_examples=300)
@given(
    st.lists(st.tuples(st.integers(0, len(FRAMES) - 1), garbage), max_size=6),
    st.lists(st.integers(0, 10_000), max_size=20),
    st.booleans(),
)
def test_garbage_between_frames_is_skipped_and_counted(
    inserts: list[tuple[int, bytes]], cuts: list[int], no_sync_in_garbage: bool
) -> None:
    segments: dict[int, bytes] = {}
    for at, junk in inserts:
        if no_sync_in_garbage:
            junk = junk.replace(b"\xaa", b"\x55")
        segments[at] = segments.get(at, b"") + junk
    stream = b"".join(segments.get(k, b"") + f for k, f in enumerate(FRAMES))
    r = FrameReassembler()
    out = []
    for piece in split(stream, cuts):
        out += r.feed(piece)
    assert out == FRAMES  # every real frame recovered, nothing invented
    c = r.counters
    assert c.bytes_discarded == sum(len(j) for j in segments.values())
    assert c.frames_rejected == len(segments)  # one rejection per run of garbage
    if no_sync_in_garbage:
        assert set(c.rejected) <= {"bad_sync"}


def test_corrupted_frames_are_dropped_with_a_reason() -> None:
    bad_crc = bytearray(FRAMES[3])
    bad_crc[20] ^= 0xFF
    bad_size = bytearray(FRAMES[5])
    bad_size[2:4] = (0xFFF0).to_bytes(2, "big")  # huge FRAMESIZE: the next frames rescue
    stream = b"".join([*FRAMES[:3], bytes(bad_crc), FRAMES[4], bytes(bad_size), *FRAMES[6:]])
    r = FrameReassembler()
    out = []
    for k in range(0, len(stream), 7):
        out += r.feed(stream[k : k + 7])
    assert out == [*FRAMES[:3], FRAMES[4], *FRAMES[6:]]
    c = r.counters
    assert c.rejected == {"bad_crc": 1, "bad_size": 1}
    assert c.bytes_discarded == len(bad_crc) + len(bad_size)


def test_a_smaller_size_limit_rejects_at_once() -> None:
    fake = b"\xaa\x02\x10\x00" + b"\x00" * 40  # FRAMESIZE 4096 in a 1-kB limit
    r = FrameReassembler(max_frame_size=1024)
    assert r.feed(fake + FRAMES[2]) == [FRAMES[2]]
    assert r.counters.rejected == {"bad_size": 1}


def test_unknown_type_and_version_are_skipped() -> None:
    junk = b"\xaa\x62\x00\x10" + b"\xaa\x0f\x00\x10"
    r = FrameReassembler()
    assert r.feed(junk + FRAMES[2]) == [FRAMES[2]]
    assert r.counters.rejected == {"unknown_frame_type": 1}
    assert r.counters.bytes_discarded == len(junk)


def test_reset_counts_a_partial_frame_as_truncated() -> None:
    r = FrameReassembler()
    assert r.feed(FRAMES[2][:30]) == []
    assert r.pending == 30
    r.reset()
    assert r.pending == 0 and r.counters.rejected == {"truncated": 1}
    assert r.feed(FRAMES[2]) == [FRAMES[2]]


def test_bad_limit_is_refused() -> None:
    with pytest.raises(ValueError, match="max_frame_size"):
        FrameReassembler(max_frame_size=10)
