"""The authenticated UDP setpoint datagram: encoding, decoding and verification.

One datagram carries one plant's setpoint (an active-power cap and a reactive-power
target), or the acknowledgement of one. It is 104 bytes, big-endian (network order):

======  ====  =================  ==========================================================
offset  size  field              meaning
======  ====  =================  ==========================================================
0       4     ``magic``          ASCII ``VSSP`` (voltsense setpoint)
4       1     ``version``        format version, ``1``
5       1     ``kind``           ``1`` setpoint, ``2`` acknowledgement, ``3`` refusal (NACK)
6       2     ``flags``          bit 0: acknowledgement requested; other bits 0
8       4     ``sender_id``      uint32, identifies the controller (unique per controller)
12      4     ``reserved``       0; in a NACK the code of the reason (see below)
16      8     ``sequence``       uint64, strictly increasing per sender (time-based, ns)
24      8     ``timestamp_ns``   uint64, sender's clock when signed [ns since Unix epoch, UTC]
32      8     ``valid_until_ns`` uint64, the setpoint expires then [ns, Unix, UTC]; 0 = never
40      16    ``plant``          ASCII plant name, NUL-padded on the right
56      8     ``p_kw``           IEEE 754 binary64, active-power cap [kW], ``>= 0``, ``+inf``
                                 means "no cap"
64      8     ``q_kvar``         IEEE 754 binary64, reactive power [kvar], generator sign,
                                 finite
72      32    ``tag``            HMAC-SHA256 under the shared key of bytes 0-71
======  ====  =================  ==========================================================

An acknowledgement has the same layout: ``kind = 2``, the ``sender_id``, ``sequence`` and
``plant`` of the setpoint it acknowledges, the values the receiver accepted, its own clock
in ``timestamp_ns``, ``valid_until_ns = 0``, and a tag under the same key (so that an
acknowledgement cannot be forged either).

A NACK (``kind = 3``) answers a setpoint that was correctly signed but refused, when the
sender asked for an acknowledgement: same fields as an acknowledgement, the reason's code
in ``reserved`` (:data:`NACK_REASONS`: 1 ``stale``, 2 ``replayed``, 3 ``unknown_plant``,
4 ``apply_failed``, 5 ``invalid``, 6 ``sequence_ahead``) and, in ``valid_until_ns``, the
last sequence number the receiver accepted from this sender for this plant (0: none), so
that a sender whose numbers were refused as replayed can resynchronise. Datagrams that do
not verify (malformed, unsigned, forged) are never answered.

:func:`decode_message` checks, in this order, and raises :class:`MessageRejected` with the
first reason that applies: ``"unsigned"`` (exactly the 72-byte body with no tag, or an
all-zero tag), ``"malformed"`` (any other length, wrong magic or version), ``"forged"``
(the tag does not verify; compared with :func:`hmac.compare_digest`), ``"invalid"`` (a
correctly signed message with an unknown kind, reserved bits set, a plant name that is not
NUL-padded ASCII, or a NaN / negative / infinite value where not allowed). Nothing after the
tag check is looked at before the tag verifies. The receiver adds the checks that need
state: unknown plant, stale, replayed (:mod:`voltsense.actuation.udp`).
"""

from __future__ import annotations

import hashlib
import hmac
import math
import struct
from dataclasses import dataclass
from typing import Literal

from voltsense.errors import ConfigError, InputDataError, ProtocolError

__all__ = [
    "BODY_SIZE",
    "MAGIC",
    "MESSAGE_SIZE",
    "MIN_KEY_BYTES",
    "NACK_REASONS",
    "PLANT_NAME_BYTES",
    "TAG_SIZE",
    "VERSION",
    "MessageKind",
    "MessageRejected",
    "RejectReason",
    "SetpointMessage",
    "check_key",
    "decode_message",
    "encode_message",
]

MAGIC = b"VSSP"
VERSION = 1
PLANT_NAME_BYTES = 16
TAG_SIZE = 32
MIN_KEY_BYTES = 16

_BODY = struct.Struct(">4sBBHIIQQQ16sdd")
BODY_SIZE = _BODY.size  # 72
MESSAGE_SIZE = BODY_SIZE + TAG_SIZE  # 104

_FLAG_ACK_REQUESTED = 0x0001
_UINT32_MAX = 2**32 - 1
_UINT64_MAX = 2**64 - 1
_ZERO_TAG = bytes(TAG_SIZE)

MessageKind = Literal["setpoint", "ack", "nack"]
RejectReason = Literal["malformed", "unsigned", "forged", "invalid"]
#: Reasons a NACK can carry, by code (index + 1).
NACK_REASONS: tuple[str, ...] = (
    "stale",
    "replayed",
    "unknown_plant",
    "apply_failed",
    "invalid",
    "sequence_ahead",
)

_KIND_NAMES: dict[int, MessageKind] = {1: "setpoint", 2: "ack", 3: "nack"}
_KIND_CODES: dict[str, int] = {v: k for k, v in _KIND_NAMES.items()}


class MessageRejected(ProtocolError):
    """A datagram that must not be applied, with the reason it was rejected.

    Parameters
    ----------
    reason : {"malformed", "unsigned", "forged", "invalid"}
        Why the datagram was rejected (see the module docstring).
    detail : str
        Human-readable detail.
    """

    def __init__(self, reason: RejectReason, detail: str) -> None:
        self.reason: RejectReason = reason
        self.detail = detail
        super().__init__(f"setpoint datagram rejected ({reason}): {detail}")


@dataclass(frozen=True, slots=True)
class SetpointMessage:
    """The decoded fields of one setpoint datagram or acknowledgement.

    Attributes
    ----------
    kind : {"setpoint", "ack"}
        Setpoint or acknowledgement.
    sender_id : int
        The controller's identifier, ``0 .. 2**32-1``.
    sequence : int
        Sequence number, ``0 .. 2**64-1``, strictly increasing per sender.
    timestamp_ns : int
        Signing time [ns since Unix epoch, UTC].
    valid_until_ns : int
        Expiry [ns since Unix epoch, UTC]; ``0`` = no expiry.
    plant : str
        Plant name, 1 to 16 ASCII characters without NUL.
    p_kw : float
        Active-power cap [kW], ``>= 0``; ``inf`` = no cap.
    q_kvar : float
        Reactive power [kvar], generator sign, finite.
    ack_requested : bool
        Whether the sender asks for an acknowledgement.
    reason : str
        Why a NACK refused the setpoint (one of :data:`NACK_REASONS`); ``""`` otherwise.
    """

    kind: MessageKind
    sender_id: int
    sequence: int
    timestamp_ns: int
    valid_until_ns: int
    plant: str
    p_kw: float
    q_kvar: float
    ack_requested: bool = False
    reason: str = ""

    def __post_init__(self) -> None:
        problems = []
        if self.kind not in _KIND_CODES:
            problems.append(f"kind={self.kind!r}; allowed: 'setpoint', 'ack', 'nack'")
        if (self.kind == "nack") != (self.reason != ""):
            problems.append(f"reason={self.reason!r}: a NACK needs one, other kinds none")
        elif self.reason and self.reason not in NACK_REASONS:
            problems.append(f"reason={self.reason!r}; allowed: {', '.join(NACK_REASONS)}")
        for name, upper in (
            ("sender_id", _UINT32_MAX),
            ("sequence", _UINT64_MAX),
            ("timestamp_ns", _UINT64_MAX),
            ("valid_until_ns", _UINT64_MAX),
        ):
            value = getattr(self, name)
            if not isinstance(value, int) or not 0 <= value <= upper:
                problems.append(f"{name}={value!r}; allowed: integer 0..{upper}")
        problem = _plant_problem(self.plant)
        if problem:
            problems.append(problem)
        if math.isnan(self.p_kw) or self.p_kw < 0.0:
            problems.append(f"p_kw={self.p_kw!r}; allowed: >= 0 or inf")
        if not math.isfinite(self.q_kvar):
            problems.append(f"q_kvar={self.q_kvar!r}; allowed: a finite number")
        if problems:
            raise InputDataError("invalid setpoint message: " + "; ".join(problems))


def check_key(key: bytes, *, where: str = "setpoint key") -> bytes:
    """Return ``key`` if it is usable as an HMAC-SHA256 key, else raise :class:`ConfigError`.

    Parameters
    ----------
    key : bytes
        The shared secret, at least :data:`MIN_KEY_BYTES` (16) bytes.
    where : str
        Named in the error message.
    """
    if not isinstance(key, bytes | bytearray):
        raise ConfigError(f"{where}: must be bytes, got {type(key).__name__}")
    if len(key) < MIN_KEY_BYTES:
        raise ConfigError(
            f"{where}: {len(key)} bytes is too short; allowed: at least {MIN_KEY_BYTES} bytes"
        )
    return bytes(key)


def _plant_problem(plant: object) -> str | None:
    if not isinstance(plant, str) or not plant:
        return f"plant={plant!r}; allowed: 1 to {PLANT_NAME_BYTES} ASCII characters"
    if not plant.isascii() or "\x00" in plant or len(plant) > PLANT_NAME_BYTES:
        return f"plant={plant!r}; allowed: 1 to {PLANT_NAME_BYTES} ASCII characters, no NUL"
    return None


def _tag(key: bytes, body: bytes) -> bytes:
    return hmac.new(key, body, hashlib.sha256).digest()


def encode_message(message: SetpointMessage, key: bytes) -> bytes:
    """Encode and sign one message.

    Parameters
    ----------
    message : SetpointMessage
        The fields to send.
    key : bytes
        Shared HMAC-SHA256 key (at least 16 bytes).

    Returns
    -------
    bytes
        The :data:`MESSAGE_SIZE` (104) byte datagram.
    """
    flags = _FLAG_ACK_REQUESTED if message.ack_requested else 0
    body = _BODY.pack(
        MAGIC,
        VERSION,
        _KIND_CODES[message.kind],
        flags,
        message.sender_id,
        NACK_REASONS.index(message.reason) + 1 if message.reason else 0,
        message.sequence,
        message.timestamp_ns,
        message.valid_until_ns,
        message.plant.encode("ascii"),
        message.p_kw,
        message.q_kvar,
    )
    return body + _tag(key, body)


def decode_message(data: bytes, key: bytes) -> SetpointMessage:
    """Verify and decode one datagram.

    Parameters
    ----------
    data : bytes
        The datagram as received.
    key : bytes
        Shared HMAC-SHA256 key.

    Returns
    -------
    SetpointMessage

    Raises
    ------
    MessageRejected
        With ``reason`` ``"unsigned"``, ``"malformed"``, ``"forged"`` or ``"invalid"``.
    """
    n = len(data)
    if n == BODY_SIZE and data[:4] == MAGIC:
        raise MessageRejected("unsigned", f"{n}-byte body without HMAC tag")
    if n != MESSAGE_SIZE:
        raise MessageRejected("malformed", f"length {n} bytes; expected {MESSAGE_SIZE}")
    if data[:4] != MAGIC:
        raise MessageRejected("malformed", f"magic {bytes(data[:4])!r}; expected {MAGIC!r}")
    if data[4] != VERSION:
        raise MessageRejected("malformed", f"version {data[4]}; supported: {VERSION}")
    body, tag = bytes(data[:BODY_SIZE]), bytes(data[BODY_SIZE:])
    if tag == _ZERO_TAG:
        raise MessageRejected("unsigned", "all-zero HMAC tag")
    if not hmac.compare_digest(_tag(key, body), tag):
        raise MessageRejected("forged", "HMAC-SHA256 tag does not verify")
    (_, _, kind, flags, sender, reserved, seq, ts, valid, plant_raw, p_kw, q_kvar) = _BODY.unpack(
        body
    )
    if kind not in _KIND_NAMES:
        raise MessageRejected("invalid", f"kind {kind}; allowed: 1 (setpoint), 2 (ack), 3 (nack)")
    reason = ""
    if _KIND_NAMES[kind] == "nack":
        if not 1 <= reserved <= len(NACK_REASONS):
            raise MessageRejected("invalid", f"NACK reason code {reserved} is unknown")
        reason = NACK_REASONS[reserved - 1]
    elif reserved != 0:
        raise MessageRejected("invalid", "reserved field set")
    if flags & ~_FLAG_ACK_REQUESTED:
        raise MessageRejected("invalid", "reserved flag bits set")
    stripped = plant_raw.rstrip(b"\x00")
    if not stripped or b"\x00" in stripped or not stripped.isascii():
        raise MessageRejected("invalid", f"plant field {plant_raw!r} is not NUL-padded ASCII")
    plant = stripped.decode("ascii")
    if math.isnan(p_kw) or p_kw < 0.0:
        raise MessageRejected("invalid", f"p_kw={p_kw!r}; allowed: >= 0 or inf")
    if not math.isfinite(q_kvar):
        raise MessageRejected("invalid", f"q_kvar={q_kvar!r}; allowed: finite")
    return SetpointMessage(
        kind=_KIND_NAMES[kind],
        sender_id=sender,
        sequence=seq,
        timestamp_ns=ts,
        valid_until_ns=valid,
        plant=plant,
        p_kw=p_kw,
        q_kvar=q_kvar,
        ack_requested=bool(flags & _FLAG_ACK_REQUESTED),
        reason=reason,
    )
