"""The UDP setpoint datagram: byte layout, HMAC tag, and rejection of everything else."""

from __future__ import annotations

import hashlib
import hmac
import math
import struct

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from voltsense.actuation.messages import (
    BODY_SIZE,
    MESSAGE_SIZE,
    MessageRejected,
    SetpointMessage,
    check_key,
    decode_message,
    encode_message,
)
from voltsense.errors import ConfigError

KEY = bytes(range(32))
OTHER_KEY = bytes(range(1, 33))


def _message(**changes: object) -> SetpointMessage:
    fields: dict[str, object] = {
        "kind": "setpoint",
        "sender_id": 7,
        "sequence": 1_658_138_400_123_456_789,
        "timestamp_ns": 1_658_138_400_000_000_000,
        "valid_until_ns": 1_658_138_490_000_000_000,
        "plant": "PV1",
        "p_kw": 12.5,
        "q_kvar": -3.25,
        "ack_requested": True,
    }
    fields.update(changes)
    return SetpointMessage(**fields)  # type: ignore[arg-type]


def _resign(body: bytes, key: bytes = KEY) -> bytes:
    """A datagram with an arbitrary body and a valid tag (what a key holder could send)."""
    return body + hmac.new(key, body, hashlib.sha256).digest()


def test_byte_layout_is_as_documented() -> None:
    msg = _message()
    data = encode_message(msg, KEY)
    assert len(data) == MESSAGE_SIZE == 104
    assert BODY_SIZE == 72
    # Every field at its documented offset, decoded independently with struct/int.
    assert data[0:4] == b"VSSP"
    assert data[4] == 1  # version
    assert data[5] == 1  # kind: setpoint
    assert int.from_bytes(data[6:8], "big") == 0x0001  # ack requested
    assert int.from_bytes(data[8:12], "big") == 7
    assert data[12:16] == b"\x00\x00\x00\x00"
    assert int.from_bytes(data[16:24], "big") == msg.sequence
    assert int.from_bytes(data[24:32], "big") == msg.timestamp_ns
    assert int.from_bytes(data[32:40], "big") == msg.valid_until_ns
    assert data[40:56] == b"PV1" + b"\x00" * 13
    assert struct.unpack(">d", data[56:64])[0] == 12.5
    assert struct.unpack(">d", data[64:72])[0] == -3.25
    assert data[72:] == hmac.new(KEY, data[:72], hashlib.sha256).digest()


def test_ack_kind_and_no_flags() -> None:
    data = encode_message(_message(kind="ack", ack_requested=False, valid_until_ns=0), KEY)
    assert data[5] == 2
    assert data[6:8] == b"\x00\x00"
    assert decode_message(data, KEY).kind == "ack"


plants = st.text(
    alphabet=st.characters(min_codepoint=33, max_codepoint=126), min_size=1, max_size=16
)


@settings(max_examples=200, deadline=None)
@given(
    sender=st.integers(0, 2**32 - 1),
    seq=st.integers(0, 2**64 - 1),
    ts=st.integers(0, 2**64 - 1),
    valid=st.integers(0, 2**64 - 1),
    plant=plants,
    p=st.one_of(st.floats(0, 1e6), st.just(math.inf)),
    q=st.floats(-1e6, 1e6),
    ack=st.booleans(),
)
def test_round_trip(
    sender: int, seq: int, ts: int, valid: int, plant: str, p: float, q: float, ack: bool
) -> None:
    msg = SetpointMessage("setpoint", sender, seq, ts, valid, plant, p, q, ack)
    assert decode_message(encode_message(msg, KEY), KEY) == msg


def test_every_single_bit_flip_is_rejected() -> None:
    data = encode_message(_message(), KEY)
    reasons = set()
    for i in range(len(data)):
        for bit in range(8):
            tampered = bytearray(data)
            tampered[i] ^= 1 << bit
            with pytest.raises(MessageRejected) as info:
                decode_message(bytes(tampered), KEY)
            reasons.add(info.value.reason)
    # flips in magic/version are malformed, everything else fails the tag
    assert reasons == {"malformed", "forged"}


def test_wrong_key_is_forged() -> None:
    with pytest.raises(MessageRejected) as info:
        decode_message(encode_message(_message(), OTHER_KEY), KEY)
    assert info.value.reason == "forged"


@pytest.mark.parametrize(
    ("data", "reason"),
    [
        (b"", "malformed"),
        (b"VSSP", "malformed"),
        (b"\x00" * MESSAGE_SIZE, "malformed"),
        (b"hello world", "malformed"),
        (encode_message(_message(), KEY)[:-1], "malformed"),
        (encode_message(_message(), KEY) + b"\x00", "malformed"),
        (encode_message(_message(), KEY)[:BODY_SIZE], "unsigned"),
        (encode_message(_message(), KEY)[:BODY_SIZE] + bytes(32), "unsigned"),
        (b"XXXX" + encode_message(_message(), KEY)[4:], "malformed"),
    ],
)
def test_structural_rejections(data: bytes, reason: str) -> None:
    with pytest.raises(MessageRejected) as info:
        decode_message(data, KEY)
    assert info.value.reason == reason


def _body() -> bytearray:
    return bytearray(encode_message(_message(), KEY)[:BODY_SIZE])


@pytest.mark.parametrize(
    ("offset", "payload"),
    [
        (5, b"\x07"),  # unknown kind
        (12, b"\x00\x00\x00\x01"),  # reserved field set
        (6, b"\x80\x00"),  # unknown flag bit
        (40, b"\x00" * 16),  # empty plant
        (40, b"P\x00V1" + b"\x00" * 12),  # NUL inside the plant name
        (40, b"\xffV1" + b"\x00" * 13),  # not ASCII
        (56, struct.pack(">d", math.nan)),
        (56, struct.pack(">d", -1.0)),
        (64, struct.pack(">d", math.inf)),
        (64, struct.pack(">d", math.nan)),
    ],
)
def test_correctly_signed_but_invalid(offset: int, payload: bytes) -> None:
    body = _body()
    body[offset : offset + len(payload)] = payload
    with pytest.raises(MessageRejected) as info:
        decode_message(_resign(bytes(body)), KEY)
    assert info.value.reason == "invalid"


@settings(max_examples=300, deadline=None)
@given(st.binary(min_size=0, max_size=200))
def test_garbage_never_decodes(data: bytes) -> None:
    with pytest.raises(MessageRejected):
        decode_message(data, KEY)


@settings(max_examples=200, deadline=None)
@given(st.binary(min_size=MESSAGE_SIZE - 4, max_size=MESSAGE_SIZE - 4))
def test_garbage_with_magic_never_decodes(rest: bytes) -> None:
    data = b"VSSP" + rest
    with pytest.raises(MessageRejected) as info:
        decode_message(data, KEY)
    assert info.value.reason in {"malformed", "forged", "unsigned"}


def test_key_checks() -> None:
    assert check_key(b"k" * 16) == b"k" * 16
    with pytest.raises(ConfigError, match="at least 16 bytes"):
        check_key(b"short")
    with pytest.raises(ConfigError, match="must be bytes"):
        check_key("a string key" * 4)  # type: ignore[arg-type]


@pytest.mark.parametrize(
    "changes",
    [
        {"kind": "order"},
        {"sender_id": -1},
        {"sender_id": 2**32},
        {"sequence": 2**64},
        {"plant": ""},
        {"plant": "X" * 17},
        {"plant": "PV\u00e91"},
        {"p_kw": -0.5},
        {"p_kw": math.nan},
        {"q_kvar": math.inf},
    ],
)
def test_message_fields_are_validated(changes: dict[str, object]) -> None:
    with pytest.raises(ValueError, match="invalid setpoint message"):
        _message(**changes)
