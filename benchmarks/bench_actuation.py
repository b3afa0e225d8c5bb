"""Setpoint actuation round trips on loopback, each next to its plain peer.

* authenticated UDP setpoint: sign → send → receiver verifies, checks, applies (callback),
  signs an acknowledgement → sender verifies it; against a plain unauthenticated UDP echo
  of a datagram of the same size through the same asyncio machinery;
* SunSpec write: ``SunSpecInverterClient.write_setpoint`` (encode P/Q to model-123
  registers, one Modbus "write multiple registers", server validates and decodes, callback)
  against a bare pymodbus ``write_registers`` of the same 18 registers to a pymodbus server
  without SunSpec logic.

The inverter side runs in a separate (forked) process, as it would on the real site.
``python benchmarks/run_all.py actuation``.
"""

from __future__ import annotations

import asyncio
import multiprocessing
import os
import time
from typing import Any

import numpy as np

KEY = b"benchmark key benchmark key 0123"
N_UDP = 3000
N_MODBUS = 1000
WARMUP = 100


class _Echo(asyncio.DatagramProtocol):
    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self.transport: Any = transport

    def datagram_received(self, data: bytes, addr: Any) -> None:
        self.transport.sendto(data, addr)


async def _peer_main(conn: Any) -> None:
    from pymodbus.server import ModbusTcpServer
    from pymodbus.simulator import DataType, SimData, SimDevice

    from voltsense.actuation.sunspec import InverterRating, SunSpecServer
    from voltsense.actuation.udp import SetpointReceiver

    loop = asyncio.get_running_loop()
    applied: list[Any] = []
    receiver = SetpointReceiver(key=KEY, plants={"PV1"}, on_setpoint=applied.append)
    udp_addr = await receiver.start("127.0.0.1", 0)
    echo, _ = await loop.create_datagram_endpoint(_Echo, local_addr=("127.0.0.1", 0))
    sunspec = SunSpecServer(
        plant="PV2", rating=InverterRating(s_kva=27.0, pf_min=0.85), on_setpoint=applied.append
    )
    ss_addr = await sunspec.start("127.0.0.1", 0)
    plain = ModbusTcpServer(
        SimDevice(id=1, simdata=[SimData(40000, values=0, count=300, datatype=DataType.REGISTERS)]),
        address=("127.0.0.1", 0),
    )
    await plain.serve_forever(background=True)
    plain_addr = plain.transport.sockets[0].getsockname()[:2]
    conn.send((udp_addr, echo.get_extra_info("sockname")[:2], ss_addr, plain_addr))
    await loop.run_in_executor(None, conn.recv)  # parent says stop
    await receiver.close()
    await sunspec.close()
    await plain.shutdown()


def _peer(conn: Any) -> None:
    asyncio.run(_peer_main(conn))


def _stats(samples: list[float]) -> tuple[float, float]:
    a = np.asarray(samples) * 1e6
    return float(np.percentile(a, 50)), float(np.percentile(a, 99))


async def _measure(addrs: tuple[Any, ...]) -> dict[str, tuple[float, float]]:
    """Interleave each figure with its peer so that machine noise hits both alike."""
    from pymodbus.client import AsyncModbusTcpClient

    from voltsense.actuation.base import Setpoint
    from voltsense.actuation.sunspec import SunSpecInverterClient
    from voltsense.actuation.udp import UdpSetpointSender

    udp_addr, echo_addr, ss_addr, plain_addr = addrs
    loop = asyncio.get_running_loop()
    samples: dict[str, list[float]] = {k: [] for k in ("udp_auth", "udp_echo", "sunspec", "plain")}

    sender = UdpSetpointSender({"PV1": tuple(udp_addr)}, key=KEY, timeout_s=1.0, retries=0)
    await sender.start()
    waiter: dict[str, asyncio.Future[bytes]] = {}

    class Client(asyncio.DatagramProtocol):
        def datagram_received(self, data: bytes, addr: Any) -> None:
            fut = waiter.pop("f", None)
            if fut is not None and not fut.done():
                fut.set_result(data)

    transport, _ = await loop.create_datagram_endpoint(Client, local_addr=("127.0.0.1", 0))
    payload = os.urandom(104)
    for i in range(N_UDP + WARMUP):
        t0 = time.perf_counter()
        [d] = await sender.send_and_wait([Setpoint("PV1", 10.0 + (i % 7), 0.0)])
        t1 = time.perf_counter()
        if d.status != "acked":
            raise RuntimeError(f"UDP setpoint not acknowledged: {d}")
        fut = loop.create_future()
        waiter["f"] = fut
        t2 = time.perf_counter()
        transport.sendto(payload, tuple(echo_addr))
        await asyncio.wait_for(fut, 1.0)
        t3 = time.perf_counter()
        if i >= WARMUP:
            samples["udp_auth"].append(t1 - t0)
            samples["udp_echo"].append(t3 - t2)
    await sender.close()
    transport.close()

    client = SunSpecInverterClient(*ss_addr, plant="PV2", timeout_s=1.0, retries=0)
    await client.connect()
    address, regs = client.encode(Setpoint("PV2", 5.0, 1.0))
    raw = AsyncModbusTcpClient(plain_addr[0], port=plain_addr[1], timeout=1.0, retries=0)
    await raw.connect()
    for i in range(N_MODBUS + WARMUP):
        t0 = time.perf_counter()
        d = await client.write_setpoint(Setpoint("PV2", 5.0 + (i % 5), 1.0))
        t1 = time.perf_counter()
        if d.status != "acked":
            raise RuntimeError(f"SunSpec write failed: {d}")
        r = await raw.write_registers(address, regs, device_id=1)
        t2 = time.perf_counter()
        if r.isError():
            raise RuntimeError(f"plain Modbus write failed: {r}")
        if i >= WARMUP:
            samples["sunspec"].append(t1 - t0)
            samples["plain"].append(t2 - t1)
    await client.close()
    raw.close()
    return {k: _stats(v) for k, v in samples.items()}


def _codec_us() -> float:
    from voltsense.actuation.messages import SetpointMessage, decode_message, encode_message

    msg = SetpointMessage("setpoint", 1, 1, time.time_ns(), 0, "PV1", 10.0, 0.0, True)
    n = 20000
    t0 = time.perf_counter()
    for _ in range(n):
        decode_message(encode_message(msg, KEY), KEY)
    return (time.perf_counter() - t0) / n * 1e6


def run() -> None:
    """Measure and print the round trips and their peers."""
    ctx = multiprocessing.get_context("fork")
    parent, child = ctx.Pipe()
    proc = ctx.Process(target=_peer, args=(child,), daemon=True)
    proc.start()
    try:
        if not parent.poll(60):
            raise RuntimeError("the inverter-side process did not start")
        addrs = parent.recv()
        res = asyncio.run(_measure(addrs))
    finally:
        parent.send("stop")
        proc.join(10)
        if proc.is_alive():
            proc.kill()
    a50, a99 = res["udp_auth"]
    e50, e99 = res["udp_echo"]
    s50, s99 = res["sunspec"]
    m50, m99 = res["plain"]
    print(f"UDP setpoint round trip (HMAC-SHA256, ack)  p50 {a50:8.1f} us   p99 {a99:8.1f} us")
    print(f"plain UDP echo (104 bytes, same asyncio)    p50 {e50:8.1f} us   p99 {e99:8.1f} us")
    print(
        f"  ratio authenticated / plain               p50 {a50 / e50:8.2f}"
        f"      p99 {a99 / e99:8.2f}"
    )
    print(f"SunSpec setpoint write (model 123)          p50 {s50:8.1f} us   p99 {s99:8.1f} us")
    print(f"plain pymodbus write_registers (18 regs)    p50 {m50:8.1f} us   p99 {m99:8.1f} us")
    print(
        f"  ratio SunSpec / plain                     p50 {s50 / m50:8.2f}"
        f"      p99 {s99 / m99:8.2f}"
    )
    print(f"datagram encode + verify/decode (in process)    {_codec_us():8.1f} us")
    print(f"(UDP n={N_UDP}, Modbus n={N_MODBUS}, after {WARMUP} warm-up round trips each)")


if __name__ == "__main__":
    run()
