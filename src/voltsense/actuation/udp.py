"""Asyncio endpoints for authenticated UDP setpoints: the inverter-side receiver and the sender.

The datagram format is in :mod:`voltsense.actuation.messages`.

Receiver (:class:`SetpointReceiver`): verifies each datagram and rejects, counts and logs it
with one reason, never applying it, when it is malformed or short, unsigned, forged (the
HMAC-SHA256 tag does not verify), invalid, for an unknown plant, stale (signed more than
``max_age_s`` ago or more than ``max_future_s`` ahead of the receiver's clock, or past its
validity time), replayed (sequence number not above the last accepted one of the same
sender and plant) or ``sequence_ahead`` (a sequence number more than ``max_future_s``
ahead of the receiver's clock: sequence numbers are nanosecond times, and accepting one far
ahead would lock out every restarted sender until the clock caught up). Accepted setpoints
go to the ``on_setpoint`` callback; if the sender asked for it, a signed acknowledgement
goes back to the datagram's source address, and a refused but correctly signed setpoint
gets a signed NACK with the reason (and the last accepted sequence number), so that the
sender can tell a replay from a lost datagram and resynchronise.

Sender (:class:`UdpSetpointSender`): an :class:`~voltsense.actuation.base.Actuator`.
``send`` signs and transmits at once; with acknowledgements on, each transmission waits
``timeout_s`` for the acknowledgement and is retried up to ``retries`` times, every retry a
fresh datagram with a new sequence number (so that it is not rejected as a replay), before
the delivery is declared failed. Sequence numbers come from a :class:`SequenceCounter`:
``max(last + 1, time.time_ns())`` with a persisted high-water mark a quarter of a second
ahead, so a restarted sender never reuses one, even if the wall clock stepped back, and
never runs ahead of the clock by more than that either (a mark far ahead used to move
every restart further ahead, and a sender with a fresh state file was then refused as
``replayed``). A NACK ``replayed`` makes the sender jump past the receiver's last accepted
number (if that lies within ``resync_max_s`` of its clock) and send again at once; other
NACKs end the delivery as failed with the reason, counted as ``nacked_<reason>``.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import os
import time
from collections.abc import Callable, Collection, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from voltsense.actuation.base import (
    ActuationError,
    Delivery,
    DeliveryStatus,
    RateLimitedLog,
    Setpoint,
    check_bind_host,
)
from voltsense.actuation.messages import (
    NACK_REASONS,
    MessageRejected,
    SetpointMessage,
    check_key,
    decode_message,
    encode_message,
)
from voltsense.errors import ConfigError

__all__ = [
    "RECEIVER_REJECT_REASONS",
    "SequenceCounter",
    "SetpointReceiver",
    "UdpSetpointSender",
]

_log = logging.getLogger(__name__)

RECEIVER_REJECT_REASONS: tuple[str, ...] = (
    "malformed",
    "unsigned",
    "forged",
    "invalid",
    "unknown_plant",
    "stale",
    "replayed",
    "sequence_ahead",
    "apply_failed",
)
#: Rejections that come after the tag verified: these are answered with a signed NACK.
_NACKED = frozenset(NACK_REASONS)

_UINT32_MAX = 2**32 - 1


class _Rejected(Exception):
    def __init__(self, reason: str, detail: str, msg: SetpointMessage | None = None) -> None:
        super().__init__(reason, detail)
        self.reason = reason
        self.detail = detail
        self.msg = msg


class SequenceCounter:
    """Strictly increasing sequence numbers that survive a restart.

    ``next()`` returns ``max(last + 1, clock())`` with ``clock`` in nanoseconds, so numbers
    track wall time. With a ``path``, a high-water mark ``reserve_s`` ahead of the last
    number is written (atomically, fsynced) before any number beyond the previous mark is
    handed out, and a new counter starts above the stored mark: a restart never reuses a
    number even if the clock went backwards. Keep ``reserve_s`` below the receivers'
    ``max_future_s``: a restarted counter starts at most that far ahead of the clock, so
    restarts do not push the numbers ahead of time (the file is written at most about
    once per ``reserve_s``).

    A mark that cannot be written (a full disk) is logged and counted
    (:attr:`persist_errors`); numbers are handed out all the same, time-based: the
    receivers' replay check does not depend on this file, and a setpoint must not wait
    for a disk.

    Parameters
    ----------
    path : path-like, optional
        State file; ``None`` for a purely time-based counter.
    reserve_s : float
        How far ahead [s] of the last number the stored mark reaches.
    clock : callable returning int
        Nanosecond clock (default :func:`time.time_ns`).
    """

    def __init__(
        self,
        path: str | os.PathLike[str] | None = None,
        *,
        reserve_s: float = 0.25,
        clock: Callable[[], int] = time.time_ns,
    ) -> None:
        if not reserve_s > 0:
            raise ConfigError(f"SequenceCounter: reserve_s={reserve_s!r}; allowed: > 0")
        self._path = Path(path) if path is not None else None
        self._reserve_ns = int(reserve_s * 1e9)
        self._clock = clock
        self._last = 0
        self._mark = 0
        #: Marks that could not be written.
        self.persist_errors = 0
        self._warn = RateLimitedLog(_log, burst=3, interval_s=60.0)
        if self._path is not None and self._path.exists():
            try:
                text = self._path.read_text(encoding="ascii", errors="replace").strip()
            except OSError as exc:
                text = f"<{exc.strerror}>"
            try:
                stored = int(text)
            except ValueError:
                stored = -1
            if stored < 0:
                _log.warning(
                    "sequence state %s is unreadable (%r); continuing with time-based "
                    "sequence numbers",
                    self._path,
                    text[:40],
                )
            else:
                self._last = stored
                self._mark = stored

    @property
    def last(self) -> int:
        """The last number handed out (or the stored mark after a restart)."""
        return self._last

    def advance_past(self, value: int) -> None:
        """Make every later number larger than ``value`` (a receiver's resynchronisation)."""
        self._last = max(self._last, int(value))

    def rewind_to_clock(self) -> None:
        """Go back to time-based numbers after a receiver refused ours as too far ahead of
        its clock (``sequence_ahead``): it never accepted such numbers, so none is reused
        that it holds; the stored mark is rewritten at the next number."""
        self._last = min(self._last, self._clock())
        self._mark = 0

    def next(self) -> int:
        """Return the next sequence number."""
        value = max(self._last + 1, self._clock())
        if self._path is not None and value > self._mark:
            mark = value + self._reserve_ns
            try:
                _write_atomically(self._path, f"{mark}\n")
            except OSError as exc:
                self.persist_errors += 1
                self._warn.log(
                    logging.ERROR,
                    "persist",
                    "cannot write the sequence state %s (%s); sequence numbers stay "
                    "time-based until it can be written again",
                    self._path,
                    exc.strerror or exc,
                )
            else:
                self._mark = mark
        self._last = value
        return value


def _write_atomically(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + ".tmp")
    try:
        with open(tmp, "w", encoding="ascii") as fh:
            fh.write(text)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except OSError:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise
    try:
        fd = os.open(path.parent, os.O_RDONLY)
    except OSError:  # pragma: no cover - platforms without directory fds
        return
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


class _Datagrams(asyncio.DatagramProtocol):
    """Forward datagrams and errors of one socket to its owner."""

    def __init__(
        self,
        on_datagram: Callable[[bytes, Any], None],
        on_error: Callable[[Exception], None],
    ) -> None:
        self._on_datagram = on_datagram
        self._on_error = on_error

    def datagram_received(self, data: bytes, addr: Any) -> None:
        self._on_datagram(data, addr)

    def error_received(self, exc: Exception) -> None:
        self._on_error(exc)


class SetpointReceiver:
    """Inverter-side UDP endpoint: verify, count, apply and acknowledge setpoints.

    Parameters
    ----------
    key : bytes
        Shared HMAC-SHA256 key (at least 16 bytes).
    plants : collection of str
        Plants this endpoint serves; setpoints for others are rejected (``unknown_plant``).
    on_setpoint : callable
        Called with each accepted :class:`~voltsense.actuation.base.Setpoint`. If it
        raises, the setpoint counts as ``apply_failed`` and is not acknowledged.
    max_age_s : float
        Oldest acceptable signing time relative to the receiver's clock [s].
    max_future_s : float
        Largest acceptable clock lead of the sender [s].
    clock : callable returning int
        Nanosecond wall clock (default :func:`time.time_ns`).

    Notes
    -----
    The last accepted sequence number per (sender, plant) is kept in memory. After a
    receiver restart, a replay is still bounded by ``max_age_s`` and the validity time:
    only a datagram signed within the last ``max_age_s`` could be accepted once more.
    """

    def __init__(
        self,
        *,
        key: bytes,
        plants: Collection[str],
        on_setpoint: Callable[[Setpoint], None],
        max_age_s: float = 5.0,
        max_future_s: float = 1.0,
        clock: Callable[[], int] = time.time_ns,
    ) -> None:
        self._key = check_key(key, where="SetpointReceiver key")
        if not plants:
            raise ConfigError("SetpointReceiver: plants must name at least one plant")
        if not max_age_s > 0 or not max_future_s >= 0:
            raise ConfigError(
                f"SetpointReceiver: max_age_s={max_age_s!r}, max_future_s={max_future_s!r}; "
                "allowed: max_age_s > 0, max_future_s >= 0"
            )
        self._plants = frozenset(plants)
        self._on_setpoint = on_setpoint
        self._max_age_ns = int(max_age_s * 1e9)
        self._max_future_ns = int(max_future_s * 1e9)
        self._clock = clock
        self._last_seq: dict[tuple[int, str], int] = {}
        self._warn = RateLimitedLog(_log)
        self._counts: dict[str, int] = dict.fromkeys(
            (
                "setpoints_accepted",
                "acks_sent",
                "nacks_sent",
                "ack_errors",
                *(f"rejected_{r}" for r in RECEIVER_REJECT_REASONS),
            ),
            0,
        )
        self._transport: asyncio.DatagramTransport | None = None

    # -- socket --------------------------------------------------------------------
    async def start(
        self, host: str = "127.0.0.1", port: int = 0, *, allow_non_loopback: bool = False
    ) -> tuple[str, int]:
        """Bind the UDP socket and start serving; return the bound (host, port).

        ``port=0`` picks a free port. Non-loopback ``host`` needs ``allow_non_loopback``.
        """
        check_bind_host(host, allow_non_loopback=allow_non_loopback, where="SetpointReceiver")
        loop = asyncio.get_running_loop()
        transport, _ = await loop.create_datagram_endpoint(
            lambda: _Datagrams(self._on_datagram, self._on_socket_error),
            local_addr=(host, port),
        )
        self._transport = transport
        return self.address

    @property
    def address(self) -> tuple[str, int]:
        """The bound (host, port)."""
        if self._transport is None:
            raise ActuationError("SetpointReceiver is not started")
        sockname = self._transport.get_extra_info("sockname")
        return str(sockname[0]), int(sockname[1])

    async def close(self) -> None:
        """Close the socket."""
        if self._transport is not None:
            self._transport.close()
            self._transport = None

    def _on_socket_error(self, exc: Exception) -> None:
        _log.debug("setpoint receiver socket error: %s", exc)

    def _on_datagram(self, data: bytes, addr: Any) -> None:
        ack = self.handle_datagram(data)
        if ack is not None and self._transport is not None:
            try:
                self._transport.sendto(ack, addr)
                self._counts["acks_sent" if ack[5] == 2 else "nacks_sent"] += 1  # kind byte
            except OSError as exc:  # pragma: no cover - depends on the OS
                self._counts["ack_errors"] += 1
                _log.warning("could not send acknowledgement to %s: %s", addr, exc)

    # -- logic (no socket, testable directly) ---------------------------------------
    def handle_datagram(self, data: bytes) -> bytes | None:
        """Process one datagram; return the reply to send back, if any.

        The reply is a signed acknowledgement of an accepted setpoint, or a signed NACK
        with the reason of a refused one, when the sender asked for it. Datagrams whose
        tag does not verify get no reply. Never raises on bad input: every rejection is
        counted and logged (rate-limited).
        """
        try:
            msg = self._verify(data)
        except _Rejected as exc:
            self._counts[f"rejected_{exc.reason}"] += 1
            self._warn.log(
                logging.WARNING, exc.reason, "setpoint rejected (%s): %s", exc.reason, exc.detail
            )
            if exc.msg is not None and exc.msg.ack_requested and exc.reason in _NACKED:
                return self._reply(exc.msg, "nack", exc.reason)
            return None
        setpoint = Setpoint(
            plant=msg.plant,
            p_kw=msg.p_kw,
            q_kvar=msg.q_kvar,
            valid_until=msg.valid_until_ns / 1e9 if msg.valid_until_ns else None,
        )
        self._last_seq[(msg.sender_id, msg.plant)] = msg.sequence
        try:
            self._on_setpoint(setpoint)
        except Exception:  # the callback is the owner's code: count, never crash
            self._counts["rejected_apply_failed"] += 1
            _log.exception("on_setpoint failed for %s; not acknowledged", setpoint)
            return self._reply(msg, "nack", "apply_failed") if msg.ack_requested else None
        self._counts["setpoints_accepted"] += 1
        if not msg.ack_requested:
            return None
        return self._reply(msg, "ack", "")

    def _reply(self, msg: SetpointMessage, kind: str, reason: str) -> bytes:
        last = self._last_seq.get((msg.sender_id, msg.plant), 0)
        reply = SetpointMessage(
            kind="ack" if kind == "ack" else "nack",
            sender_id=msg.sender_id,
            sequence=msg.sequence,
            timestamp_ns=self._clock(),
            valid_until_ns=0 if kind == "ack" else last,
            plant=msg.plant,
            p_kw=msg.p_kw,
            q_kvar=msg.q_kvar,
            reason=reason,
        )
        return encode_message(reply, self._key)

    def _verify(self, data: bytes) -> SetpointMessage:
        try:
            msg = decode_message(data, self._key)
        except MessageRejected as exc:
            raise _Rejected(exc.reason, exc.detail) from None
        if msg.kind != "setpoint":
            raise _Rejected("invalid", f"kind {msg.kind!r} sent to a receiver")
        if msg.plant not in self._plants:
            served = ", ".join(sorted(self._plants))
            raise _Rejected("unknown_plant", f"plant {msg.plant!r}; served: {served}", msg)
        now = self._clock()
        if msg.timestamp_ns < now - self._max_age_ns:
            raise _Rejected("stale", f"signed {(now - msg.timestamp_ns) / 1e9:.3f} s ago", msg)
        if msg.timestamp_ns > now + self._max_future_ns:
            lead = (msg.timestamp_ns - now) / 1e9
            raise _Rejected("stale", f"signed {lead:.3f} s in the future", msg)
        if msg.valid_until_ns and msg.valid_until_ns < now:
            raise _Rejected("stale", f"expired {(now - msg.valid_until_ns) / 1e9:.3f} s ago", msg)
        stream = (msg.sender_id, msg.plant)
        last = self._last_seq.get(stream)
        if last is not None and msg.sequence <= last:
            raise _Rejected(
                "replayed", f"sequence {msg.sequence} <= last accepted {last} for {stream}", msg
            )
        if msg.sequence > now + self._max_future_ns:
            lead = (msg.sequence - now) / 1e9
            raise _Rejected(
                "sequence_ahead",
                f"sequence {msg.sequence} is {lead:.3f} s ahead of this clock (sequence "
                "numbers are nanosecond times)",
                msg,
            )
        return msg

    @property
    def counters(self) -> dict[str, int]:
        """``setpoints_accepted``, ``setpoints_rejected`` (total), ``rejected_<reason>``..."""
        out = dict(self._counts)
        out["setpoints_rejected"] = sum(
            self._counts[f"rejected_{r}"] for r in RECEIVER_REJECT_REASONS
        )
        return out


@dataclass
class _Pending:
    setpoint: Setpoint
    future: asyncio.Future[Delivery]
    attempts: int = 0
    sent_at: dict[int, float] = field(default_factory=dict)  # sequence -> perf_counter
    timer: asyncio.TimerHandle | None = None


class UdpSetpointSender:
    """Controller-side UDP actuator: sign, send, await acknowledgement, retry, count.

    Parameters
    ----------
    targets : mapping of str to (host, port)
        Plant name to the address of its receiver.
    key : bytes
        Shared HMAC-SHA256 key (at least 16 bytes).
    sender_id : int
        This controller's identifier (unique among the controllers of a site).
    ack : bool
        Ask for acknowledgements and retry without one. Without, a delivery is ``sent``.
    timeout_s : float
        Wait for an acknowledgement per attempt [s].
    retries : int
        Retransmissions after the first attempt before declaring a delivery failed.
    validity_s : float, optional
        Validity given to setpoints that carry none (``valid_until = now + validity_s``);
        ``None``: such setpoints never expire.
    sequence : SequenceCounter, optional
        Source of sequence numbers (default: time-based, not persisted).
    on_delivery : callable, optional
        Called with every :class:`~voltsense.actuation.base.Delivery` outcome.
    clock : callable returning int
        Nanosecond wall clock for timestamps (default :func:`time.time_ns`).
    resync_max_s : float
        A NACK ``replayed`` moves the sequence past the receiver's last accepted number
        only if that number is at most this far ahead of the clock [s].
    """

    def __init__(
        self,
        targets: Mapping[str, tuple[str, int]],
        *,
        key: bytes,
        sender_id: int = 1,
        ack: bool = True,
        timeout_s: float = 0.5,
        retries: int = 2,
        validity_s: float | None = None,
        sequence: SequenceCounter | None = None,
        on_delivery: Callable[[Delivery], None] | None = None,
        clock: Callable[[], int] = time.time_ns,
        resync_max_s: float = 5.0,
    ) -> None:
        problems = []
        if not targets:
            problems.append("targets must name at least one plant")
        if not isinstance(sender_id, int) or not 0 <= sender_id <= _UINT32_MAX:
            problems.append(f"sender_id={sender_id!r}; allowed: integer 0..{_UINT32_MAX}")
        if not timeout_s > 0:
            problems.append(f"timeout_s={timeout_s!r}; allowed: > 0")
        if not isinstance(retries, int) or retries < 0:
            problems.append(f"retries={retries!r}; allowed: integer >= 0")
        if validity_s is not None and not validity_s > 0:
            problems.append(f"validity_s={validity_s!r}; allowed: > 0 or None")
        if problems:
            raise ConfigError([f"UdpSetpointSender: {p}" for p in problems])
        self._key = check_key(key, where="UdpSetpointSender key")
        self._targets = {plant: (str(h), int(p)) for plant, (h, p) in targets.items()}
        self._sender_id = sender_id
        self._ack = ack
        self._timeout_s = float(timeout_s)
        self._retries = retries
        self._validity_ns = None if validity_s is None else int(validity_s * 1e9)
        self._sequence = sequence if sequence is not None else SequenceCounter(clock=clock)
        self._on_delivery = on_delivery
        self._clock = clock
        self._resync_max_ns = int(resync_max_s * 1e9)
        self._warn = RateLimitedLog(_log)
        self._transport: asyncio.DatagramTransport | None = None
        self._pending: dict[str, _Pending] = {}
        self._by_seq: dict[int, str] = {}
        self._counts: dict[str, int] = dict.fromkeys(
            (
                "setpoints_sent",
                "setpoints_acked",
                "setpoints_failed",
                "setpoints_superseded",
                "datagrams_sent",
                "retries",
                "timeouts",
                "send_errors",
                "acks_received",
                "acks_rejected",
                "acks_unmatched",
                "unknown_plant",
                "nacks_received",
                "resyncs",
                *(f"nacked_{r}" for r in NACK_REASONS),
            ),
            0,
        )

    async def start(self, local_host: str = "127.0.0.1") -> tuple[str, int]:
        """Open the socket (an ephemeral port on ``local_host``) that also receives acks."""
        loop = asyncio.get_running_loop()
        transport, _ = await loop.create_datagram_endpoint(
            lambda: _Datagrams(self._on_datagram, self._on_socket_error),
            local_addr=(local_host, 0),
        )
        self._transport = transport
        sockname = transport.get_extra_info("sockname")
        return str(sockname[0]), int(sockname[1])

    async def close(self) -> None:
        """Fail what is still pending and close the socket."""
        for plant in list(self._pending):
            self._finish(plant, "failed", error="sender closed")
        if self._transport is not None:
            self._transport.close()
            self._transport = None

    # -- Actuator ------------------------------------------------------------------
    def send(self, setpoints: Sequence[Setpoint]) -> None:
        """Sign and transmit each setpoint now; delivery completes in the background."""
        self._send(setpoints)

    def _send(self, setpoints: Sequence[Setpoint]) -> list[asyncio.Future[Delivery]]:
        if self._transport is None:
            raise ActuationError("UdpSetpointSender.send called before start()")
        loop = asyncio.get_running_loop()
        futures = []
        for sp in setpoints:
            if sp.plant not in self._targets:
                self._counts["unknown_plant"] += 1
                _log.warning("no UDP target for plant %r; setpoint dropped", sp.plant)
                continue
            if sp.plant in self._pending:
                self._finish(sp.plant, "superseded")
            self._counts["setpoints_sent"] += 1
            pending = _Pending(setpoint=sp, future=loop.create_future())
            self._pending[sp.plant] = pending
            futures.append(pending.future)
            self._transmit(sp.plant)
        return futures

    async def send_and_wait(self, setpoints: Sequence[Setpoint]) -> list[Delivery]:
        """Send and wait for every outcome (tests, benchmarks, shutdown)."""
        return list(await asyncio.gather(*self._send(setpoints)))

    async def drain(self) -> None:
        """Wait until no delivery is pending."""
        futures = [p.future for p in self._pending.values()]
        if futures:
            await asyncio.gather(*futures)

    @property
    def counters(self) -> dict[str, int]:
        """``setpoints_sent``, ``setpoints_acked``, ``setpoints_failed``, ``retries``,
        ``nacks_received`` and ``nacked_<reason>``, ``resyncs``, ``sequence_persist_errors``..."""
        out = dict(self._counts)
        out["sequence_persist_errors"] = self._sequence.persist_errors
        return out

    # -- internals -----------------------------------------------------------------
    def _transmit(self, plant: str) -> None:
        pending = self._pending[plant]
        sp = pending.setpoint
        now = self._clock()
        if sp.valid_until is not None:
            valid_until = max(int(sp.valid_until * 1e9), 1)
        elif self._validity_ns is not None:
            valid_until = now + self._validity_ns
        else:
            valid_until = 0
        seq = self._sequence.next()
        msg = SetpointMessage(
            kind="setpoint",
            sender_id=self._sender_id,
            sequence=seq,
            timestamp_ns=now,
            valid_until_ns=valid_until,
            plant=plant,
            p_kw=float(sp.p_kw),
            q_kvar=float(sp.q_kvar),
            ack_requested=self._ack,
        )
        data = encode_message(msg, self._key)
        pending.attempts += 1
        assert self._transport is not None
        try:
            self._transport.sendto(data, self._targets[plant])
        except OSError as exc:
            self._counts["send_errors"] += 1
            self._warn.log(
                logging.WARNING, "send", "sending setpoint for %s failed: %s", plant, exc
            )
        self._counts["datagrams_sent"] += 1
        if not self._ack:
            self._finish(plant, "sent")
            return
        pending.sent_at[seq] = time.perf_counter()
        self._by_seq[seq] = plant
        loop = asyncio.get_running_loop()
        pending.timer = loop.call_later(self._timeout_s, self._on_timeout, plant, pending)

    def _on_timeout(self, plant: str, pending: _Pending) -> None:
        if self._pending.get(plant) is not pending:
            return
        self._counts["timeouts"] += 1
        if pending.attempts <= self._retries:
            self._counts["retries"] += 1
            self._transmit(plant)
            return
        _log.warning("no acknowledgement from plant %s after %d attempts", plant, pending.attempts)
        self._finish(plant, "failed", error=f"no acknowledgement after {pending.attempts} attempts")

    def _finish(
        self,
        plant: str,
        status: DeliveryStatus,
        *,
        rtt_s: float | None = None,
        error: str | None = None,
    ) -> None:
        pending = self._pending.pop(plant)
        if pending.timer is not None:
            pending.timer.cancel()
        for seq in pending.sent_at:
            self._by_seq.pop(seq, None)
        delivery = Delivery(
            setpoint=pending.setpoint,
            status=status,
            attempts=pending.attempts,
            rtt_s=rtt_s,
            error=error,
        )
        if status != "sent":
            self._counts[f"setpoints_{status}"] += 1
        if not pending.future.done():
            pending.future.set_result(delivery)
        if self._on_delivery is not None:
            try:
                self._on_delivery(delivery)
            except Exception:
                _log.exception("on_delivery callback failed")

    def _on_socket_error(self, exc: Exception) -> None:
        # e.g. ICMP port unreachable surfacing as ConnectionRefusedError: the retry
        # timer of the pending delivery takes care of it.
        self._counts["send_errors"] += 1
        _log.debug("setpoint sender socket error: %s", exc)

    def _on_datagram(self, data: bytes, addr: Any) -> None:
        try:
            msg = decode_message(data, self._key)
        except MessageRejected as exc:
            self._counts["acks_rejected"] += 1
            self._warn.log(
                logging.WARNING,
                "bad",
                "bad datagram on the setpoint sender socket from %s: %s",
                addr,
                exc,
            )
            return
        if msg.kind not in ("ack", "nack") or msg.sender_id != self._sender_id:
            self._counts["acks_rejected"] += 1
            self._warn.log(
                logging.WARNING,
                "unexpected",
                "unexpected %s datagram from %s ignored",
                msg.kind,
                addr,
            )
            return
        plant = self._by_seq.get(msg.sequence)
        if msg.kind == "nack":
            self._on_nack(msg, plant)
            return
        self._counts["acks_received"] += 1
        if plant is None or plant != msg.plant:
            self._counts["acks_unmatched"] += 1
            return
        pending = self._pending[plant]
        sent = pending.sent_at.get(msg.sequence)
        rtt = None if sent is None else time.perf_counter() - sent
        self._finish(plant, "acked", rtt_s=rtt)

    def _on_nack(self, msg: SetpointMessage, plant: str | None) -> None:
        """A signed refusal: resynchronise on ``replayed``, else fail the delivery now."""
        self._counts["nacks_received"] += 1
        self._counts[f"nacked_{msg.reason}"] += 1
        if plant is None or plant != msg.plant:
            self._counts["acks_unmatched"] += 1
            return
        self._warn.log(
            logging.WARNING,
            f"nack-{msg.reason}",
            "setpoint for %s (sequence %d) refused by the inverter: %s",
            plant,
            msg.sequence,
            msg.reason,
        )
        pending = self._pending[plant]
        now = self._clock()
        hint = msg.valid_until_ns  # the receiver's last accepted sequence number
        resync = False
        if pending.attempts <= self._retries:  # a resynchronisation spends a retry
            if msg.reason == "replayed" and hint - now <= self._resync_max_ns:
                self._sequence.advance_past(hint)
                resync = True
            elif msg.reason == "sequence_ahead" and msg.sequence > now:
                self._sequence.rewind_to_clock()  # our numbers ran ahead of our clock
                resync = True
        if resync:
            self._counts["resyncs"] += 1
            self._counts["retries"] += 1
            if pending.timer is not None:
                pending.timer.cancel()
            self._transmit(plant)
            return
        self._finish(plant, "failed", error=f"refused by the inverter ({msg.reason})")
