"""Hostile devices for the hardening tests: a tampering PMU proxy and an emulator harness.

:class:`TamperProxy` sits between ``run`` and one of the emulator's PMUs on loopback. It
passes commands up unchanged and hands every frame coming down (reassembled, decoded with
the upstream CFG-2) to callbacks that may replace it: a CFG-2 with foreign blocks, a data
frame with an infinite angle, absurd magnitudes... Everything is bounded: the proxy serves
a handful of connections and stops with the test.
"""

from __future__ import annotations

import asyncio
import contextlib
import struct
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

from voltsense.live.c37118 import (
    ConfigFrame,
    DataFrame,
    FrameReassembler,
    FrameType,
    crc_ccitt,
    decode_config,
    decode_data,
    encode_config,
)
from voltsense.live.emulator import Emulator
from voltsense.live.runner import Runner
from voltsense.live.site import SiteConfig, load_site
from voltsense.simulation.engine import Prepared

from .conftest import setup_with_twin_seed
from .test_live_inprocess import free_ports, site_text

#: ``on_config(cfg) -> cfg to send`` and ``on_data(frame, raw, cfg) -> frames to send``.
ConfigHook = Callable[[ConfigFrame], ConfigFrame]
DataHook = Callable[[DataFrame, bytes, ConfigFrame], list[bytes]]


class TamperProxy:
    """A TCP proxy for one PMU that lets a test rewrite what the PMU sends."""

    def __init__(
        self,
        upstream_port: int,
        *,
        port: int = 0,
        on_config: ConfigHook | None = None,
        on_data: DataHook | None = None,
        max_connections: int = 20,
    ) -> None:
        self.upstream_port = upstream_port
        self.port = port
        self.on_config = on_config
        self.on_data = on_data
        self.max_connections = max_connections
        self.connections = 0
        self.frames_down = 0
        self.frames_tampered = 0
        self._server: asyncio.Server | None = None
        self._tasks: set[asyncio.Task[None]] = set()

    async def start(self) -> int:
        self._server = await asyncio.start_server(self._handle, "127.0.0.1", self.port)
        self.port = self._server.sockets[0].getsockname()[1]
        return self.port

    async def stop(self) -> None:
        if self._server is not None:
            self._server.close()
        for task in list(self._tasks):
            task.cancel()
        for task in list(self._tasks):
            with contextlib.suppress(BaseException):
                await task
        if self._server is not None:
            with contextlib.suppress(Exception):
                await asyncio.wait_for(self._server.wait_closed(), 2.0)

    async def __aenter__(self) -> TamperProxy:
        await self.start()
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.stop()

    async def _handle(self, cr: asyncio.StreamReader, cw: asyncio.StreamWriter) -> None:
        self.connections += 1
        if self.connections > self.max_connections:
            cw.close()
            return
        try:
            ur, uw = await asyncio.open_connection("127.0.0.1", self.upstream_port)
        except OSError:
            cw.close()
            return
        cfg: list[ConfigFrame] = []

        async def up() -> None:
            while chunk := await cr.read(4096):
                uw.write(chunk)
                await uw.drain()

        async def down() -> None:
            reassembler = FrameReassembler()
            while chunk := await ur.read(65536):
                for raw in reassembler.feed(chunk):
                    for out in self._rewrite(bytes(raw), cfg):
                        cw.write(out)
                await cw.drain()

        tasks = [asyncio.create_task(up()), asyncio.create_task(down())]
        self._tasks.update(tasks)
        try:
            await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
        finally:
            for task in tasks:
                task.cancel()
                self._tasks.discard(task)
            for w in (cw, uw):
                w.close()

    def _rewrite(self, raw: bytes, cfg: list[ConfigFrame]) -> list[bytes]:
        self.frames_down += 1
        ftype = (raw[1] >> 4) & 0x7
        if ftype == FrameType.CFG2:
            upstream = decode_config(raw)
            cfg[:] = [upstream]
            if self.on_config is None:
                return [raw]
            self.frames_tampered += 1
            return [encode_config(self.on_config(upstream))]
        if ftype == FrameType.DATA and cfg and self.on_data is not None:
            out = self.on_data(decode_data(raw, cfg[0]), raw, cfg[0])
            if out != [raw]:
                self.frames_tampered += 1
            return out
        return [raw]


def patch_float(raw: bytes, offset: int, value: float) -> bytes:
    """``raw`` with the 32-bit float at ``offset`` replaced by ``value`` and a fresh CRC."""
    body = bytearray(raw[:-2])
    body[offset : offset + 4] = struct.pack(">f", value)
    return bytes(body) + crc_ccitt(bytes(body)).to_bytes(2, "big")


#: Offsets in a one-block data frame of float polar phasors: the first phasor's magnitude
#: and angle (after SYNC, FRAMESIZE, IDCODE, SOC, FRACSEC and STAT).
FIRST_MAGNITUDE = 16
FIRST_ANGLE = 20

#: A short window around noon keeps preparation fast; sensor errors off so that values
#: can be compared with the twin exactly.
HARDENING_SET: dict[str, Any] = {
    "time.start_s": 43200,
    "time.duration_s": 1800,
    "control.period_s": 2,
    "control.deadline_s": 1.5,
    "measurement.errors": False,
}


def two_sites(
    tmp: Path, *, proxied: tuple[str, ...] = (), extra: str = ""
) -> tuple[SiteConfig, SiteConfig, dict[str, int]]:
    """The emulator's site and ``run``'s site: the same, except that ``run`` reaches the
    PMUs of the buses in ``proxied`` on other free ports (returned by bus), for proxies."""
    ports = free_ports(9 + len(proxied))
    proxy_ports = dict(zip(proxied, ports[9:], strict=True))
    emu = tmp / "emulator.toml"
    emu.write_text(site_text(ports, tmp / "emulator.sqlite", HARDENING_SET) + extra)
    run = tmp / "run.toml"
    run.write_text(
        site_text(ports, tmp / "run.sqlite", HARDENING_SET, pmu_ports=proxy_ports) + extra
    )
    return load_site(emu), load_site(run), proxy_ports


async def emulate_and_run(
    prep: Prepared,
    emu_site: SiteConfig,
    run_site: SiteConfig,
    seconds: float,
    *,
    proxies: tuple[TamperProxy, ...] = (),
    runner_options: Mapping[str, Any] | None = None,
    during: Callable[[Emulator, Runner], Any] | None = None,
) -> tuple[dict[str, Any], Emulator, Runner]:
    """Emulator, proxies and runner in one event loop for ``seconds``; the run's counters."""
    emulator = Emulator(prep, emu_site, start_s=43200 + 60)
    async with emulator, contextlib.AsyncExitStack() as stack:
        for proxy in proxies:
            await stack.enter_async_context(proxy)
        options: dict[str, Any] = {"stale_after_s": 3.0, "sun_clock": emulator.sun_time}
        runner = Runner(
            setup_with_twin_seed(prep, run_site),
            run_site,
            **{**options, **(runner_options or {})},
        )
        side = None
        if during is not None:
            side = asyncio.create_task(during(emulator, runner))
        try:
            counters = await runner.run(duration_s=seconds)
        finally:
            if side is not None:
                side.cancel()
                with contextlib.suppress(BaseException):
                    await side
        return counters, emulator, runner
