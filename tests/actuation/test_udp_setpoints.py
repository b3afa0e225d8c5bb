"""UDP setpoint receiver and sender: acceptance, every rejection reason, acks, retries."""

from __future__ import annotations

import asyncio
import socket
import time
from collections.abc import Callable, Coroutine
from typing import Any, cast

import pytest

from voltsense.actuation.base import Actuator, Setpoint
from voltsense.actuation.messages import SetpointMessage, decode_message, encode_message
from voltsense.actuation.udp import SequenceCounter, SetpointReceiver, UdpSetpointSender
from voltsense.errors import ConfigError

KEY = b"0123456789abcdef0123456789abcdef"
T0 = 1_658_138_400_000_000_000  # 2022-07-18 10:00:00 UTC [ns]


class FakeClock:
    def __init__(self, t: int = T0) -> None:
        self.t = t

    def __call__(self) -> int:
        return self.t


def _msg(
    seq: int,
    *,
    ts: int = T0,
    valid: int = 0,
    plant: str = "PV1",
    sender: int = 1,
    p: float = 10.0,
    q: float = 0.0,
    ack: bool = True,
) -> SetpointMessage:
    return SetpointMessage("setpoint", sender, seq, ts, valid, plant, p, q, ack)


def _receiver(clock: Callable[[], int] | None = None) -> tuple[SetpointReceiver, list[Setpoint]]:
    got: list[Setpoint] = []
    r = SetpointReceiver(
        key=KEY,
        plants={"PV1", "PV2"},
        on_setpoint=got.append,
        max_age_s=5.0,
        max_future_s=1.0,
        clock=clock or FakeClock(),
    )
    return r, got


def run(coro: Coroutine[Any, Any, Any]) -> Any:
    return asyncio.run(asyncio.wait_for(coro, 20))


# -- receiver logic, no sockets -----------------------------------------------------------
def test_accepted_setpoint_reaches_callback_and_is_acked() -> None:
    r, got = _receiver()
    ack = r.handle_datagram(encode_message(_msg(5, valid=T0 + 90 * 10**9, p=7.5, q=-2.0), KEY))
    assert got == [Setpoint("PV1", 7.5, -2.0, valid_until=(T0 + 90 * 10**9) / 1e9)]
    assert ack is not None
    assert r.counters["setpoints_accepted"] == 1
    assert r.counters["setpoints_rejected"] == 0


def test_no_ack_unless_requested() -> None:
    r, got = _receiver()
    assert r.handle_datagram(encode_message(_msg(5, ack=False), KEY)) is None
    assert len(got) == 1


@pytest.mark.parametrize(
    ("datagram", "reason"),
    [
        (b"", "malformed"),
        (b"\xde\xad\xbe\xef" * 40, "malformed"),
        (encode_message(_msg(5), KEY)[:72], "unsigned"),
        (encode_message(_msg(5), b"another key that is long enough!"), "forged"),
        (encode_message(_msg(5, plant="PV9"), KEY), "unknown_plant"),
        (encode_message(_msg(5, ts=T0 - 6 * 10**9), KEY), "stale"),  # signed 6 s ago
        (encode_message(_msg(5, ts=T0 + 2 * 10**9), KEY), "stale"),  # 2 s in the future
        (encode_message(_msg(5, valid=T0 - 1), KEY), "stale"),  # already expired
        (encode_message(SetpointMessage("ack", 1, 5, T0, 0, "PV1", 1.0, 0.0), KEY), "invalid"),
    ],
)
def test_rejections_are_counted_and_never_applied(datagram: bytes, reason: str) -> None:
    r, got = _receiver()
    reply = r.handle_datagram(datagram)
    if reason in ("unknown_plant", "stale"):  # signed, refused: a signed NACK says why
        assert reply is not None
        nack = decode_message(reply, KEY)
        assert (nack.kind, nack.reason, nack.sequence) == ("nack", reason, 5)
    else:  # unverified datagrams (and a signed ack sent to a receiver) get no answer
        assert reply is None
    assert got == []
    counters = r.counters
    assert counters[f"rejected_{reason}"] == 1
    assert counters["setpoints_rejected"] == 1
    assert counters["setpoints_accepted"] == 0


def test_replay_and_old_sequence_numbers_are_rejected_per_sender_and_plant() -> None:
    r, got = _receiver()
    first = encode_message(_msg(100), KEY)
    assert _kind(r.handle_datagram(first)) == ("ack", "")
    # refused with a signed NACK that names the reason and the last accepted number
    assert _kind(r.handle_datagram(first)) == ("nack", "replayed")  # exact replay
    assert _kind(r.handle_datagram(encode_message(_msg(99), KEY))) == ("nack", "replayed")
    reply = r.handle_datagram(encode_message(_msg(100, p=1.0), KEY))  # same seq
    assert reply is not None and decode_message(reply, KEY).valid_until_ns == 100
    assert r.counters["rejected_replayed"] == 3
    # other plant and other sender have their own sequence streams
    assert r.handle_datagram(encode_message(_msg(50, plant="PV2"), KEY)) is not None
    assert r.handle_datagram(encode_message(_msg(50, sender=2), KEY)) is not None
    assert r.handle_datagram(encode_message(_msg(101), KEY)) is not None
    assert [sp.plant for sp in got] == ["PV1", "PV2", "PV1", "PV1"]
    assert r.counters["setpoints_accepted"] == 4


def test_callback_failure_is_counted_not_acked_not_raised() -> None:
    def boom(sp: Setpoint) -> None:
        raise RuntimeError("twin not ready")

    r = SetpointReceiver(key=KEY, plants={"PV1"}, on_setpoint=boom, clock=FakeClock())
    assert _kind(r.handle_datagram(encode_message(_msg(1), KEY))) == ("nack", "apply_failed")
    assert r.counters["rejected_apply_failed"] == 1


def _kind(reply: bytes | None) -> tuple[str, str] | None:
    if reply is None:
        return None
    msg = decode_message(reply, KEY)
    return msg.kind, msg.reason


def test_receiver_options_are_checked() -> None:
    with pytest.raises(ConfigError, match="at least 16 bytes"):
        SetpointReceiver(key=b"short", plants={"PV1"}, on_setpoint=print)
    with pytest.raises(ConfigError, match="at least one plant"):
        SetpointReceiver(key=KEY, plants=set(), on_setpoint=print)
    with pytest.raises(TypeError):
        SetpointReceiver(key=KEY, plants={"PV1"}, on_setpoint=print, max_age=3)  # type: ignore[call-arg]


def test_sender_options_are_checked() -> None:
    with pytest.raises(ConfigError) as info:
        UdpSetpointSender({}, key=KEY, timeout_s=0, retries=-1, sender_id=2**32)
    assert len(info.value.problems) == 4
    with pytest.raises(TypeError):
        UdpSetpointSender({"PV1": ("127.0.0.1", 1)}, key=KEY, timeout=1)  # type: ignore[call-arg]


# -- sequence numbers ----------------------------------------------------------------------
def test_sequence_numbers_increase_and_survive_restart_with_clock_going_back(tmp_path) -> None:
    path = tmp_path / "sender.seq"
    clock = FakeClock(T0)
    seq = SequenceCounter(path, reserve_s=60.0, clock=clock)
    values = [seq.next() for _ in range(5)]
    assert values == [T0, T0 + 1, T0 + 2, T0 + 3, T0 + 4]  # clock frozen: +1 each
    clock.t = T0 + 10**9
    assert seq.next() == T0 + 10**9
    last = seq.last
    # restart with the clock stepped back by an hour: still above every number handed out
    restarted = SequenceCounter(path, reserve_s=60.0, clock=FakeClock(T0 - 3600 * 10**9))
    assert restarted.next() > last
    # the mark is written rarely: not at every number
    mtime = path.stat().st_mtime_ns
    for _ in range(100):
        restarted.next()
    assert path.stat().st_mtime_ns == mtime


def test_sequence_state_file_corrupt_falls_back_to_time(tmp_path, caplog) -> None:
    path = tmp_path / "sender.seq"
    path.write_text("not a number")
    seq = SequenceCounter(path, clock=FakeClock(T0))
    assert seq.next() == T0
    assert "unreadable" in caplog.text


# -- sockets on loopback ------------------------------------------------------------------
class _FlakyEndpoint(asyncio.DatagramProtocol):
    """A receiver endpoint that loses the first ``drop_in`` datagrams and ``drop_acks`` acks."""

    def __init__(self, receiver: SetpointReceiver, *, drop_in: int = 0, drop_acks: int = 0) -> None:
        self.receiver, self.drop_in, self.drop_acks = receiver, drop_in, drop_acks
        self.transport: asyncio.DatagramTransport | None = None

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self.transport = cast(asyncio.DatagramTransport, transport)

    def datagram_received(self, data: bytes, addr: Any) -> None:
        if self.drop_in > 0:
            self.drop_in -= 1
            return
        ack = self.receiver.handle_datagram(data)
        if ack is None:
            return
        if self.drop_acks > 0:
            self.drop_acks -= 1
            return
        assert self.transport is not None
        self.transport.sendto(ack, addr)


async def _flaky(
    receiver: SetpointReceiver, **drops: int
) -> tuple[asyncio.DatagramTransport, tuple[str, int]]:
    loop = asyncio.get_running_loop()
    transport, _ = await loop.create_datagram_endpoint(
        lambda: _FlakyEndpoint(receiver, **drops), local_addr=("127.0.0.1", 0)
    )
    return transport, transport.get_extra_info("sockname")[:2]


@pytest.mark.live
@pytest.mark.timeout(30)
def test_round_trip_on_loopback_with_garbage_forged_and_replayed_traffic() -> None:
    async def main() -> None:
        got: list[Setpoint] = []
        receiver = SetpointReceiver(key=KEY, plants={"PV1"}, on_setpoint=got.append)
        addr = await receiver.start("127.0.0.1", 0)
        sender = UdpSetpointSender({"PV1": addr}, key=KEY, timeout_s=0.5, retries=1)
        assert isinstance(sender, Actuator)
        await sender.start()
        deliveries = await sender.send_and_wait([Setpoint("PV1", 8.0, 0.0)])
        assert [d.status for d in deliveries] == ["acked"]
        assert deliveries[0].rtt_s is not None and deliveries[0].rtt_s < 0.5

        # an attacker on the wire: garbage, an unsigned body, a forgery, a replay
        raw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        now = time.time_ns()
        genuine = encode_message(_msg(now, ts=now, p=3.0), KEY)
        for data in (
            b"garbage",
            bytes(104),
            genuine[:72],
            encode_message(_msg(now + 1, ts=now, p=0.0), b"guessed key guessed key guessed!"),
            genuine,
            genuine,  # replay of the genuine one
        ):
            raw.sendto(data, addr)
        raw.close()
        for _ in range(100):
            if sum(receiver.counters[k] for k in ("setpoints_accepted", "setpoints_rejected")) >= 7:
                break
            await asyncio.sleep(0.01)
        c = receiver.counters
        assert c["setpoints_accepted"] == 2  # the sender's and the genuine datagram once
        assert c["rejected_malformed"] == 2
        assert c["rejected_unsigned"] == 1
        assert c["rejected_forged"] == 1
        assert c["rejected_replayed"] == 1
        assert [sp.p_kw for sp in got] == [8.0, 3.0]
        await sender.close()
        await receiver.close()

    run(main())


@pytest.mark.live
@pytest.mark.timeout(30)
def test_lost_datagram_is_retried_with_a_fresh_sequence_number() -> None:
    async def main() -> None:
        got: list[Setpoint] = []
        receiver = SetpointReceiver(key=KEY, plants={"PV1"}, on_setpoint=got.append)
        transport, addr = await _flaky(receiver, drop_in=1)
        sender = UdpSetpointSender({"PV1": addr}, key=KEY, timeout_s=0.1, retries=2)
        await sender.start()
        [d] = await sender.send_and_wait([Setpoint("PV1", 4.0)])
        assert d.status == "acked" and d.attempts == 2
        c = sender.counters
        assert (c["timeouts"], c["retries"], c["setpoints_acked"], c["datagrams_sent"]) == (
            1,
            1,
            1,
            2,
        )
        assert len(got) == 1
        await sender.close()
        transport.close()

    run(main())


@pytest.mark.live
@pytest.mark.timeout(30)
def test_lost_ack_is_retried_and_the_retry_is_not_a_replay() -> None:
    async def main() -> None:
        got: list[Setpoint] = []
        receiver = SetpointReceiver(key=KEY, plants={"PV1"}, on_setpoint=got.append)
        transport, addr = await _flaky(receiver, drop_acks=1)
        sender = UdpSetpointSender({"PV1": addr}, key=KEY, timeout_s=0.1, retries=2)
        await sender.start()
        [d] = await sender.send_and_wait([Setpoint("PV1", 4.0)])
        assert d.status == "acked" and d.attempts == 2
        assert receiver.counters["setpoints_accepted"] == 2  # applied twice, idempotent
        assert receiver.counters["rejected_replayed"] == 0
        await sender.close()
        transport.close()

    run(main())


@pytest.mark.live
@pytest.mark.timeout(30)
def test_silent_inverter_times_out_after_every_retry() -> None:
    async def main() -> None:
        silent = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        silent.bind(("127.0.0.1", 0))
        outcomes = []
        sender = UdpSetpointSender(
            {"PV1": silent.getsockname()},
            key=KEY,
            timeout_s=0.05,
            retries=3,
            on_delivery=outcomes.append,
        )
        await sender.start()
        [d] = await sender.send_and_wait([Setpoint("PV1", 4.0)])
        assert d.status == "failed" and d.attempts == 4 and "no acknowledgement" in (d.error or "")
        c = sender.counters
        assert (c["timeouts"], c["retries"], c["setpoints_failed"], c["datagrams_sent"]) == (
            4,
            3,
            1,
            4,
        )
        # four distinct datagrams, four distinct sequence numbers, all signed correctly
        received, seqs = 0, set()
        silent.setblocking(False)
        while True:
            try:
                data = silent.recv(200)
            except BlockingIOError:
                break
            received += 1
            seqs.add(int.from_bytes(data[16:24], "big"))
        assert received == 4 and len(seqs) == 4
        assert outcomes == [d]
        silent.close()
        await sender.close()

    run(main())


@pytest.mark.live
@pytest.mark.timeout(30)
def test_newer_setpoint_supersedes_unconfirmed_one_and_unknown_plants_are_dropped() -> None:
    async def main() -> None:
        silent = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        silent.bind(("127.0.0.1", 0))
        outcomes = []
        sender = UdpSetpointSender(
            {"PV1": silent.getsockname()},
            key=KEY,
            timeout_s=0.05,
            retries=0,
            on_delivery=outcomes.append,
        )
        await sender.start()
        sender.send([Setpoint("PV1", 1.0), Setpoint("PV7", 1.0)])
        sender.send([Setpoint("PV1", 2.0)])
        await sender.drain()
        assert [(o.setpoint.p_kw, o.status) for o in outcomes] == [
            (1.0, "superseded"),
            (2.0, "failed"),
        ]
        assert sender.counters["unknown_plant"] == 1
        assert sender.counters["setpoints_superseded"] == 1
        silent.close()
        await sender.close()

    run(main())


@pytest.mark.live
@pytest.mark.timeout(30)
def test_fire_and_forget_mode_and_validity_default() -> None:
    async def main() -> None:
        got: list[Setpoint] = []
        receiver = SetpointReceiver(key=KEY, plants={"PV1"}, on_setpoint=got.append)
        addr = await receiver.start()
        sender = UdpSetpointSender({"PV1": addr}, key=KEY, ack=False, validity_s=90.0)
        await sender.start()
        [d] = await sender.send_and_wait([Setpoint("PV1", 5.0)])
        assert d.status == "sent"
        for _ in range(100):
            if got:
                break
            await asyncio.sleep(0.01)
        assert got and got[0].valid_until is not None
        assert 80 < got[0].valid_until - time.time() <= 90
        assert receiver.counters["acks_sent"] == 0
        await sender.close()
        await receiver.close()

    run(main())


@pytest.mark.live
def test_non_loopback_bind_needs_explicit_permission() -> None:
    async def main() -> None:
        r, _ = _receiver()
        with pytest.raises(ConfigError, match="non-loopback"):
            await r.start("0.0.0.0", 0)

    run(main())
