"""PMU server on loopback: commands, streaming, several clients, garbage, and pyc37's PDC."""

from __future__ import annotations

import asyncio
import cmath
import logging
import socket
from collections.abc import Coroutine
from typing import Any, TypeVar

import pandas as pd
import pytest

from voltsense.errors import ConfigError
from voltsense.live.c37118 import (
    Command,
    CommandFrame,
    ConfigFrame,
    DataFormat,
    DataFrame,
    FrameReassembler,
    HeaderFrame,
    PhasorSample,
    Timestamp,
    decode_frame,
    encode_command,
)
from voltsense.live.pmu_server import PmuServer, pmu_config

pytestmark = [pytest.mark.live, pytest.mark.timeout(30)]

T = TypeVar("T")


def run(coro: Coroutine[Any, Any, T], timeout: float = 15.0) -> T:
    return asyncio.run(asyncio.wait_for(coro, timeout))


def source(t: pd.Timestamp) -> PhasorSample:
    """Deterministic phasors as a function of the frame time."""
    x = (t.value // 1_000_000) % 100_000 / 1000.0  # seconds, 0..100, ms resolution
    return PhasorSample(
        (
            cmath.rect(230.0 + x / 10, 0.01 * x - 0.5),
            cmath.rect(229.0 - x / 10, -2.0 + 0.01 * x),
            cmath.rect(12.0 + x / 100, 0.3),
        ),
        50.0 + (x % 10) / 1000.0,
        0.25,
    )


def make_server(**kw: Any) -> PmuServer:
    options: dict[str, Any] = {
        "idcode": 3,
        "station_name": "B03",
        "voltage_channels": ["VA", "VB"],
        "current_channels": ["IA"],
        "source": source,
        "data_rate": 20,
    }
    options.update(kw)
    return PmuServer(**options)


class RawClient:
    """A bare-bones PDC for driving the server."""

    def __init__(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        self.reader, self.writer = reader, writer
        self.r = FrameReassembler()
        self.frames: list[bytes] = []

    @classmethod
    async def connect(cls, port: int) -> RawClient:
        return cls(*await asyncio.open_connection("127.0.0.1", port))

    async def send(self, command: Command, idcode: int = 3) -> None:
        self.writer.write(encode_command(CommandFrame(idcode, int(command), Timestamp(1, 0))))
        await self.writer.drain()

    async def next_frame(self, timeout: float = 3.0) -> bytes:
        while not self.frames:
            chunk = await asyncio.wait_for(self.reader.read(4096), timeout)
            if not chunk:
                raise EOFError
            self.frames += self.r.feed(chunk)
        return self.frames.pop(0)

    async def close(self) -> None:
        self.writer.close()
        await self.writer.wait_closed()


def test_configuration_is_checked_all_at_once() -> None:
    with pytest.raises(ConfigError) as info:
        pmu_config(
            idcode=0,
            station_name="a much too long station",
            voltage_channels=["VA", "VA", "Vé"],
            data_rate=0,
        )
    text = str(info.value)
    for part in ("not unique", "data_rate must not be 0", "IDCODE 0", "longer than 16", "ASCII"):
        assert part in text
    assert len(info.value.problems) >= 5
    with pytest.raises(TypeError):
        PmuServer(source=source, idcode=1, station_name="X", voltage_channel=["V"])  # type: ignore[call-arg]
    with pytest.raises(ConfigError, match="either config"):
        PmuServer(
            source=source,
            idcode=1,
            config=pmu_config(idcode=1, station_name="X", voltage_channels=["V"]),
        )
    with pytest.raises(ConfigError, match="multiple of data_rate"):
        pmu_config(idcode=1, station_name="X", voltage_channels=["V"], data_rate=7)


def test_commands_and_streaming() -> None:
    async def scenario() -> None:
        async with make_server() as pmu:
            assert pmu.host == "127.0.0.1" and pmu.port > 0
            c = await RawClient.connect(pmu.port)
            await c.send(Command.SEND_HEADER)
            header = decode_frame(await c.next_frame())
            assert isinstance(header, HeaderFrame) and "B03" in header.text
            await c.send(Command.SEND_CFG2)
            cfg = decode_frame(await c.next_frame())
            assert isinstance(cfg, ConfigFrame)
            assert cfg.kind == 2 and cfg.with_timestamp(Timestamp()) == pmu.config
            await c.send(Command.SEND_CFG1)
            cfg1 = decode_frame(await c.next_frame())
            assert isinstance(cfg1, ConfigFrame) and cfg1.kind == 1 and cfg1.pmus == cfg.pmus
            await c.send(Command.TURN_ON)
            got = []
            for _ in range(15):
                frame = decode_frame(await c.next_frame(), config=cfg)
                assert isinstance(frame, DataFrame)
                got.append(frame)
            # stamped on exact 50-ms instants, consecutive
            ticks = [f.timestamp.soc * 20 + f.timestamp.fracsec // 50_000 for f in got]
            assert all(f.timestamp.fracsec % 50_000 == 0 for f in got)
            assert ticks == sorted(set(ticks))
            # consecutive, unless the loop was late and skipped instants (then counted)
            assert ticks[-1] - ticks[0] - 14 <= pmu.counters.ticks_missed
            for f in got:
                t = pd.Timestamp(f.timestamp.to_unix_ns(cfg.time_base), unit="ns", tz="UTC")
                want = source(t)
                have = f.pmus[0]
                for a, b in zip(have.phasors, want.phasors, strict=True):
                    assert abs(a - b) < 1e-4 * abs(b)
                assert have.freq_hz == pytest.approx(want.freq_hz, abs=0.0006)
                assert have.rocof_hz_per_s == pytest.approx(0.25)
            await c.send(Command.TURN_OFF)
            await asyncio.sleep(0.15)
            c.frames.clear()
            with pytest.raises(asyncio.TimeoutError):
                await c.next_frame(timeout=0.3)
            counters = pmu.counters
            assert counters.commands_received == 5
            assert counters.config_frames_sent == 2 and counters.header_frames_sent == 1
            assert counters.frames_sent >= 15 and counters.clients == 1
            await c.close()
            await asyncio.sleep(0.05)
            assert pmu.counters.clients == 0

    run(scenario())


def test_several_clients_stream_at_once() -> None:
    async def scenario() -> None:
        async with make_server(data_rate=50) as pmu:
            clients = [await RawClient.connect(pmu.port) for _ in range(3)]
            for c in clients[:2]:
                await c.send(Command.TURN_ON)
            stamps = []
            for c in clients[:2]:
                frames = [decode_frame(await c.next_frame(), config=pmu.config) for _ in range(10)]
                stamps.append({f.timestamp for f in frames if isinstance(f, DataFrame)})
            assert stamps[0] & stamps[1]  # the same instants went to both
            with pytest.raises(asyncio.TimeoutError):
                await clients[2].next_frame(timeout=0.2)  # never turned on
            assert pmu.counters.clients == 3
            for c in clients:
                await c.close()

    run(scenario())


def test_garbage_from_a_client_is_counted_and_ignored() -> None:
    async def scenario() -> None:
        async with make_server() as pmu:
            c = await RawClient.connect(pmu.port)
            c.writer.write(b"\x00\x01garbage\xaa\xaa\x12" * 20)
            bad = bytearray(encode_command(CommandFrame(3, 5, Timestamp(1, 0))))
            bad[-1] ^= 1
            c.writer.write(bytes(bad))
            await c.send(Command.SEND_CFG2)
            cfg = decode_frame(await c.next_frame())
            assert isinstance(cfg, ConfigFrame)
            c.writer.write(encode_command(CommandFrame(3, 0x0777, Timestamp(1, 0))))  # unknown
            await c.writer.drain()
            await asyncio.sleep(0.1)
            counters = pmu.counters
            assert counters.bytes_discarded > 0 and counters.commands_rejected >= 2
            assert counters.commands_received == 2
            await c.close()

    run(scenario())


def test_strict_idcode_ignores_commands_for_others() -> None:
    async def scenario() -> None:
        async with make_server(strict_idcode=True) as pmu:
            c = await RawClient.connect(pmu.port)
            await c.send(Command.SEND_CFG2, idcode=99)
            with pytest.raises(asyncio.TimeoutError):
                await c.next_frame(timeout=0.3)
            await c.send(Command.SEND_CFG2, idcode=3)
            assert isinstance(decode_frame(await c.next_frame()), ConfigFrame)
            assert pmu.counters.commands_rejected == 1
            await c.close()

    run(scenario())


def test_faulty_and_async_sources(caplog: pytest.LogCaptureFixture) -> None:
    calls = {"n": 0}

    def flaky(t: pd.Timestamp) -> PhasorSample:
        calls["n"] += 1
        if calls["n"] % 3 == 0:
            raise RuntimeError("twin not ready")
        if calls["n"] % 3 == 1:
            return PhasorSample((1j,), 50.0)  # wrong number of phasors
        return source(t)

    async def slow(t: pd.Timestamp) -> PhasorSample:
        await asyncio.sleep(0)
        return source(t)

    async def scenario() -> None:
        caplog.set_level(logging.WARNING, logger="voltsense.live.pmu_server")
        async with make_server(source=flaky) as pmu:
            c = await RawClient.connect(pmu.port)
            await c.send(Command.TURN_ON)
            for _ in range(3):
                await c.next_frame()
            assert pmu.counters.source_errors >= 4
            await c.close()
        assert "twin not ready" in caplog.text
        async with make_server(source=slow) as pmu:
            c = await RawClient.connect(pmu.port)
            await c.send(Command.TURN_ON)
            frame = decode_frame(await c.next_frame(), config=pmu.config)
            assert isinstance(frame, DataFrame)
            await c.close()

    run(scenario())


def test_stop_closes_clients_and_frees_the_port() -> None:
    async def scenario() -> int:
        pmu = make_server()
        await pmu.start()
        c = await RawClient.connect(pmu.port)
        await c.send(Command.TURN_ON)
        await c.next_frame()
        await pmu.stop()
        with pytest.raises((EOFError, ConnectionError)):
            for _ in range(50):
                await c.next_frame(timeout=1.0)
        await pmu.stop()  # idempotent
        return pmu.port

    port = run(scenario())
    with socket.socket() as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        s.bind(("127.0.0.1", port))


def test_listens_on_loopback_only_by_default() -> None:
    async def scenario() -> None:
        async with make_server() as pmu:
            assert pmu._server is not None
            addresses = {s.getsockname()[0] for s in pmu._server.sockets}
            assert addresses == {"127.0.0.1"}

    run(scenario())


# ----------------------------------------------------------------------------- pyc37 PDC

pyc37_pdc = pytest.importorskip("pyc37.pdc")


def _pyc37_session(port: int, n_frames: int) -> tuple[Any, Any, list[Any]]:
    pdc = pyc37_pdc.Pdc(pdc_id=42, pmu_ip="127.0.0.1", pmu_port=port)
    pdc.logger.setLevel(logging.WARNING)
    pdc.run()
    assert pdc.pmu_socket is not None
    pdc.pmu_socket.settimeout(5.0)
    try:
        header = pdc.get_header()
        cfg = pdc.get_config("cfg2")
        pdc.start()
        frames = []
        for _ in range(n_frames * 3):
            frame = pdc.get()  # pyc37 drops reads that hold more than one frame
            if frame is not None:
                frames.append(frame)
            if len(frames) >= n_frames:
                break
        pdc.stop()
    finally:
        pdc.quit()
    return header, cfg, frames


@pytest.mark.parametrize(
    "fmt",
    [
        DataFormat(polar=True, phasor_float=True, analog_float=True, freq_float=False),
        DataFormat(polar=False, phasor_float=False, analog_float=True, freq_float=False),
        DataFormat(polar=False, phasor_float=True, analog_float=True, freq_float=False),
    ],
    ids=["polar-float", "rect-int", "rect-float"],
)
def test_pyc37_pdc_reads_our_pmu(fmt: DataFormat) -> None:
    async def scenario() -> tuple[Any, Any, list[Any], ConfigFrame]:
        async with make_server(data_format=fmt, data_rate=10) as pmu:
            header, cfg, frames = await asyncio.to_thread(_pyc37_session, pmu.port, 8)
            return header, cfg, frames, pmu.config

    header, cfg, frames, ours = run(scenario(), timeout=25)
    assert "B03" in header.get_header()
    assert cfg.get_id_code() == 3 and cfg.get_stream_id_code() == 3
    assert cfg.get_station_name().strip() == "B03"
    assert [n.strip() for n in cfg.get_channel_names()] == ["VA", "VB", "IA"]
    assert [kind for _, kind in cfg.get_ph_units()] == ["v", "v", "i"]
    assert [scale for scale, _ in cfg.get_ph_units()] == [p.scale for p in ours.pmus[0].phasors]
    assert cfg.get_data_rate() == 10 and cfg.get_fnom() == 50
    assert cfg.get_time_base() == 1_000_000
    assert cfg.get_data_format() == (fmt.polar, fmt.phasor_float, fmt.analog_float, fmt.freq_float)
    assert len(frames) >= 5
    for f in frames:
        t_ns = f.get_soc() * 1_000_000_000 + f.get_frasec()[0] * 1000
        want = source(pd.Timestamp(t_ns, unit="ns", tz="UTC"))
        got = f.get_phasors()  # (magnitude, angle) pairs
        for (mag, ang), z in zip(got, want.phasors, strict=True):
            tol = 0.0075 if not fmt.phasor_float else 1e-4  # integer: 0.01 V per bit, re and im
            assert mag == pytest.approx(abs(z), abs=tol)
            tol_ang = 1e-4 if fmt.phasor_float else 0.0075 / abs(z)  # half a step, re and im
            assert ang == pytest.approx(cmath.phase(z), abs=tol_ang)
        assert 50.0 + f.get_freq() / 1000 == pytest.approx(want.freq_hz, abs=0.0006)
        assert f.get_dfreq() == 25  # ROCOF x 100
        assert f.get_stat()[0] == "ok" and f.get_stat()[1] is True
