"""PDC client on loopback: our PMU, a misbehaving fake PMU, reconnection, silence, pyc37's PMU."""

from __future__ import annotations

import asyncio
import cmath
import os
import socket
import subprocess
import sys
import textwrap
from collections.abc import Callable, Coroutine
from typing import Any, TypeVar

import pandas as pd
import pytest

from voltsense.errors import ConfigError
from voltsense.live.aligner import Aligner, PmuLayout
from voltsense.live.c37118 import (
    Command,
    CommandFrame,
    ConfigFrame,
    DataFrame,
    FrameReassembler,
    PhasorSample,
    Timestamp,
    decode_frame,
    encode_command,
    encode_config,
    encode_data,
)
from voltsense.live.pdc_client import PdcClient, PdcEvent
from voltsense.live.pmu_server import PmuServer

from .test_c37118_codec import simple_config
from .test_pmu_server import source

pytestmark = [pytest.mark.live, pytest.mark.timeout(40)]

T = TypeVar("T")


def run(coro: Coroutine[Any, Any, T], timeout: float = 20.0) -> T:
    return asyncio.run(asyncio.wait_for(coro, timeout))


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


async def until(predicate: Callable[[], bool], timeout: float = 5.0) -> None:
    loop = asyncio.get_running_loop()
    end = loop.time() + timeout
    while not predicate():
        if loop.time() > end:
            raise AssertionError("condition not reached in time")
        await asyncio.sleep(0.02)


def make_client(port: int, **kw: Any) -> tuple[PdcClient, list[DataFrame], list[PdcEvent]]:
    frames: list[DataFrame] = []
    events: list[PdcEvent] = []
    options: dict[str, Any] = {
        "host": "127.0.0.1",
        "port": port,
        "idcode": 3,
        "on_frame": lambda f, c: frames.append(f),
        "on_event": events.append,
        "backoff_initial_s": 0.05,
        "backoff_max_s": 0.2,
        "stale_after_s": 1.0,
    }
    options.update(kw)
    return PdcClient(**options), frames, events


def pmu(port: int = 0, **kw: Any) -> PmuServer:
    options: dict[str, Any] = {
        "idcode": 3,
        "station_name": "B03",
        "voltage_channels": ["VA", "VB"],
        "current_channels": ["IA"],
        "source": source,
        "data_rate": 20,
        "port": port,
    }
    options.update(kw)
    return PmuServer(**options)


def test_options_are_checked() -> None:
    with pytest.raises(ConfigError) as info:
        PdcClient(host="h", port=0, idcode=0, stale_after_s=0, backoff_max_s=-1)
    assert len(info.value.problems) >= 4
    with pytest.raises(TypeError):
        PdcClient(host="h", port=1, idcode=1, stale_s=1)  # type: ignore[call-arg]


def test_reads_our_pmu_and_feeds_the_aligner() -> None:
    async def scenario() -> None:
        async with pmu() as server:
            client, frames, events = make_client(server.port)
            aligner: Aligner | None = None
            rows: list[Any] = []

            def on_frame(frame: DataFrame, cfg: ConfigFrame) -> None:
                nonlocal aligner
                frames.append(frame)
                if aligner is None:
                    aligner = Aligner([PmuLayout.from_config(cfg)], wait_s=0.2)
                rows.extend(aligner.add(frame, cfg))

            client.on_frame = on_frame
            async with client:
                cfg = await client.wait_config(5.0)
                assert cfg.with_timestamp(Timestamp()) == server.config
                await until(lambda: len(rows) >= 2, timeout=6.0)
            c = client.counters
            assert c.frames_received == len(frames) >= 10
            assert c.frames_rejected == 0 and c.reconnects == 0
            assert [e.kind for e in events][:2] == ["connected", "config"]
            for f in frames:
                t = f.timestamp.to_unix_ns(1_000_000)
                want = source(pd.Timestamp(t, unit="ns", tz="UTC"))
                assert all(
                    abs(a - b) < 1e-4 * abs(b)
                    for a, b in zip(f.pmus[0].phasors, want.phasors, strict=True)
                )
            assert rows[0].n_reports[0] <= 20  # the first second may have started midway
            row = rows[1]
            assert row.n_reports[0] == 20 or server.counters.ticks_missed > 0
            assert row.vm_v.shape == (2,) and row.n_used[0] == row.n_reports[0]
            assert row.soc == rows[0].soc + 1
            assert server.counters.frames_sent >= c.frames_received

    run(scenario())


def test_misbehaving_pmu_is_survived_and_counted() -> None:
    cfg = simple_config(idcode=3, n_v=2, n_i=1)
    bigger = simple_config(idcode=3, n_v=3, n_i=1)
    stranger = simple_config(idcode=9, n_v=2, n_i=1)

    def data(k: int, config: ConfigFrame = cfg) -> bytes:
        n = len(config.pmus[0].phasors)
        sample = PhasorSample(tuple(cmath.rect(230.0 + k, 0.1) for _ in range(n)), 50.0)
        return encode_data(DataFrame(config.idcode, Timestamp(1000 + k, 0), (sample,)), config)

    bad_crc = bytearray(data(2))
    bad_crc[-3] ^= 0x40
    script = [
        data(0),
        b"\x01\x02 line noise \x00\x00\x17" * 3,  # garbage run (no 0xAA in it)
        data(1),
        bytes(bad_crc),  # bad CRC
        data(3),
        data(4, stranger),  # unknown IDCODE
        data(5, bigger),  # does not match the CFG-2 (and makes the client re-ask)
        encode_config(stranger),  # a CFG-2 of another stream
        encode_command(CommandFrame(3, 2, Timestamp(1, 0))),  # a command, from a PMU?
        data(6)[:10],  # truncated, then the rest of the stream continues...
        data(7),
        data(8),
    ]
    commands: list[int] = []

    async def fake_pmu(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        r = FrameReassembler()
        try:
            while True:
                chunk = await reader.read(4096)
                if not chunk:
                    return
                for raw in r.feed(chunk):
                    frame = decode_frame(raw)
                    assert isinstance(frame, CommandFrame)
                    commands.append(frame.command)
                    if frame.command == Command.SEND_CFG2:
                        writer.write(encode_config(cfg))
                    if frame.command == Command.TURN_ON:
                        for piece in script:
                            writer.write(piece)
                            await writer.drain()
                            await asyncio.sleep(0.01)
        finally:
            writer.close()

    async def scenario() -> None:
        server = await asyncio.start_server(fake_pmu, "127.0.0.1", 0)
        port = server.sockets[0].getsockname()[1]
        client, frames, _ = make_client(port, stale_after_s=5.0, config_refresh_s=0.05)
        async with client:
            try:
                await until(lambda: client.counters.frames_received >= 5)
            except AssertionError:
                raise AssertionError(f"{client.counters} {commands}") from None
            await until(lambda: commands.count(Command.SEND_CFG2) >= 2)
        server.close()
        await server.wait_closed()
        c = client.counters
        assert [f.timestamp.soc - 1000 for f in frames] == [0, 1, 3, 7, 8]
        assert c.rejected == {
            "bad_sync": 1,
            # the corrupted frame, and the truncated one: its FRAMESIZE reaches into the
            # next frame, so it fails its CRC and the stream resynchronises on data(7)
            "bad_crc": 2,
            "unknown_idcode": 2,
            "config_mismatch": 1,
            "unexpected_frame": 1,
        }
        assert c.frames_rejected == 7 and c.bytes_discarded > 0
        assert commands[:2] == [Command.SEND_CFG2, Command.TURN_ON]
        assert client.config == cfg.with_timestamp(client.config.timestamp)  # not the stranger's

    run(scenario())


def test_reconnects_with_backoff() -> None:
    port = free_port()

    async def scenario() -> None:
        client, frames, events = make_client(port)
        async with client:
            await until(lambda: client.counters.connect_failures >= 2)
            assert not client.connected
            async with pmu(port):
                await until(lambda: len(frames) >= 3)
            await until(lambda: not client.connected)
            n = len(frames)
            async with pmu(port):
                await until(lambda: len(frames) >= n + 3)
        c = client.counters
        assert c.reconnects == 1 and c.connect_failures >= 2
        kinds = [e.kind for e in events]
        assert "connect_failed" in kinds and kinds.count("connected") == 2
        assert "disconnected" in kinds

    run(scenario())


def test_silent_pmu_goes_stale_then_is_reconnected() -> None:
    cfg = simple_config(idcode=3, n_v=1, n_i=0)
    sessions = {"n": 0}

    async def silent_pmu(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        sessions["n"] += 1
        r = FrameReassembler()
        try:
            while True:
                chunk = await reader.read(4096)
                if not chunk:
                    return
                for raw in r.feed(chunk):
                    frame = decode_frame(raw)
                    assert isinstance(frame, CommandFrame)
                    if frame.command == Command.SEND_CFG2:
                        writer.write(encode_config(cfg))
                    elif frame.command == Command.TURN_ON and sessions["n"] >= 2:
                        sample = PhasorSample((230.0 + 0j,), 50.0)
                        writer.write(encode_data(DataFrame(3, Timestamp(5, 0), (sample,)), cfg))
        finally:
            writer.close()

    async def scenario() -> None:
        server = await asyncio.start_server(silent_pmu, "127.0.0.1", 0)
        port = server.sockets[0].getsockname()[1]
        client, frames, events = make_client(port, stale_after_s=0.4, silence_reconnect_s=0.8)
        async with client:
            await until(lambda: client.stale, timeout=3.0)
            await until(lambda: len(frames) == 1, timeout=5.0)
            assert not client.stale
        server.close()
        await server.wait_closed()
        kinds = [e.kind for e in events]
        assert "stale" in kinds and "recovered" in kinds
        assert client.counters.stale_events >= 1 and client.counters.reconnects >= 1

    run(scenario())


def test_a_raising_callback_does_not_stop_the_stream() -> None:
    async def scenario() -> None:
        async with pmu() as server:

            def boom(frame: DataFrame, cfg: ConfigFrame) -> None:
                raise RuntimeError("consumer bug")

            client, _, _ = make_client(server.port, on_frame=boom)
            async with client:
                await until(lambda: client.counters.callback_errors >= 3)
            assert client.counters.frames_received >= 3

    run(scenario())


# ----------------------------------------------------------------------------- pyc37 PMU

PYC37_PMU = textwrap.dedent(
    """
    import logging, os, select, sys, time
    from pyc37.pmu import Pmu
    from pyc37.frame import ConfigFrame2, DataFrame
    Pmu.logger.setLevel(logging.WARNING)
    port = int(sys.argv[1])
    pmu = Pmu(pmu_id=1410, data_rate=20, port=port, ip="127.0.0.1", set_timestamp=True)
    cfg = ConfigFrame2(
        1410, 1000000, 1, "PYC37 PMU", 1410, (True, True, True, False), 3, 1, 1,
        ["VA", "VB", "IA", "P"] + ["D%d" % k for k in range(16)],
        [(0, "v"), (0, "v"), (0, "i")], [(1, "rms")], [(0x0000, 0xFFFF)], 50, 1, 20)
    pmu.set_configuration(cfg)
    pmu.set_header("pyc37 test PMU")
    pmu.run()
    print("READY", flush=True)
    # the parent closes our stdin to stop us; poll it with select, never block a thread in
    # sys.stdin.read(): multiprocessing's forked children close sys.stdin and would hang
    # on its lock
    def stdin_closed():
        readable, _, _ = select.select([0], [], [], 0)
        return bool(readable) and not os.read(0, 64)
    deadline = time.time() + 25
    k = 0
    try:
        while not stdin_closed() and time.time() < deadline:
            if pmu.clients:
                ph = [(230.0 + (k % 100) / 10, 0.25), (229.0, -2.0), (10.0 + k % 7, 0.5)]
                stat = ("ok", True, "timestamp", False, False, False, 0, "<10", 0)
                pmu.send(DataFrame(1410, stat, ph, k % 100 - 50, 0, [float(k)], [k], cfg))
                k += 1
            time.sleep(0.05)
    finally:
        pmu.stop()
    """
)


def test_reads_a_pyc37_pmu() -> None:
    pytest.importorskip("pyc37.pmu")
    port = free_port()
    proc = subprocess.Popen(
        [sys.executable, "-c", PYC37_PMU, str(port)],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        start_new_session=True,
    )
    try:
        assert proc.stdout is not None
        for _ in range(200):
            line = proc.stdout.readline()
            if "READY" in line or not line:
                break
        assert "READY" in line, "pyc37 PMU did not start"

        async def scenario() -> tuple[PdcClient, list[DataFrame]]:
            client, frames, _ = make_client(port, idcode=1410, stale_after_s=5.0)
            async with client:
                await until(lambda: len(frames) >= 10, timeout=15.0)
            return client, frames

        client, frames = run(scenario(), timeout=25.0)
    finally:
        if proc.stdin is not None:
            proc.stdin.close()
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, 9)
            proc.wait(timeout=5)
    cfg = client.config
    assert cfg is not None and cfg.idcode == 1410 and cfg.version == 1
    pmu_cfg = cfg.pmus[0]
    assert pmu_cfg.station_name == "PYC37 PMU"
    assert [p.name for p in pmu_cfg.phasors] == ["VA", "VB", "IA"]
    assert [p.kind for p in pmu_cfg.phasors] == ["voltage", "voltage", "current"]
    assert cfg.data_rate == 20 and pmu_cfg.nominal_frequency_hz == 50
    for f in frames:
        s = f.pmus[0]
        (k,) = s.digitals  # the frame counter the pyc37 side wrote
        assert s.analogs == (float(k),)
        want = [(230.0 + (k % 100) / 10, 0.25), (229.0, -2.0), (10.0 + k % 7, 0.5)]
        for z, (mag, ang) in zip(s.phasors, want, strict=True):
            assert abs(z) == pytest.approx(mag, rel=1e-6)
            assert cmath.phase(z) == pytest.approx(ang, abs=1e-6)
        assert s.freq_hz == pytest.approx(50.0 + (k % 100 - 50) / 1000)
        assert s.stat.usable and s.stat.in_sync
    ks = [f.pmus[0].digitals[0] for f in frames]
    assert ks == sorted(ks) and len(set(ks)) == len(ks)  # in order, none twice
    assert client.counters.frames_rejected == 0


def test_a_task_that_dies_is_restarted_counted_and_reported(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """Issue 15, defect 2: an unexpected error in the reader task used to end the stream
    silently; now the task is restarted, counted, and a ``crashed`` event is raised."""
    original = PdcClient._on_data
    calls = {"n": 0}

    def explode_once(self: PdcClient, frame: DataFrame, config: ConfigFrame) -> None:
        calls["n"] += 1
        if calls["n"] == 5:
            raise RuntimeError("a bug")
        original(self, frame, config)

    monkeypatch.setattr(PdcClient, "_on_data", explode_once)

    async def scenario() -> None:
        async with pmu() as server:
            client, frames, events = make_client(server.port)
            async with client:
                await until(lambda: len(frames) >= 20, timeout=8.0)
            c = client.counters
            assert c.task_restarts == 1
            assert [e.kind for e in events].count("crashed") == 1
            assert c.reconnects == 1  # the restarted reader connected again

    run(scenario())


def test_a_connection_closed_before_the_cfg2_counts_as_refused() -> None:
    """A PMU that accepts and closes at once (full) is ``refused``, not a reconnect."""

    async def scenario() -> None:
        async def close_at_once(r: asyncio.StreamReader, w: asyncio.StreamWriter) -> None:
            w.close()

        server = await asyncio.start_server(close_at_once, "127.0.0.1", 0)
        port = server.sockets[0].getsockname()[1]
        client, _, events = make_client(port)
        async with client:
            await until(lambda: client.counters.connections_refused >= 3)
        server.close()
        c = client.counters
        assert c.reconnects == 0
        assert "refused" in [e.kind for e in events]

    run(scenario())
