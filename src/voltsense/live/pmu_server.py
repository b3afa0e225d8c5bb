"""A C37.118.2-2011 PMU over TCP (asyncio): configuration, commands, a data stream.

One :class:`PmuServer` is one PMU with its IDCODE. It listens on ``host:port``
(127.0.0.1 by default), answers command frames (send CFG-1, CFG-2 or the header, turn
transmission on and off) and, to each client that turned transmission on, streams data
frames at DATA_RATE. The values come from a pluggable ``source(timestamp_utc)`` that
returns a :class:`~voltsense.live.c37118.PhasorSample` (the grid emulator feeds the twin's
phasors through it). Frames are stamped on exact multiples of the reporting period of UTC.

Examples
--------
>>> async def main():                                     # doctest: +SKIP
...     def source(t):
...         return PhasorSample((230.0 + 0j,), 50.0)
...     async with PmuServer(idcode=3, station_name="B03", voltage_channels=["VA"],
...                          source=source) as pmu:
...         print(pmu.port)
...         await asyncio.sleep(10)
"""

from __future__ import annotations

import asyncio
import contextlib
import inspect
import logging
import time
from collections.abc import Awaitable, Callable, Sequence
from dataclasses import dataclass
from typing import Literal

import pandas as pd

from voltsense.errors import ConfigError
from voltsense.live.c37118 import (
    Command,
    CommandFrame,
    ConfigFrame,
    DataFormat,
    DataFrame,
    FrameError,
    FrameReassembler,
    FrameType,
    HeaderFrame,
    PhasorChannel,
    PhasorSample,
    PmuConfig,
    Timestamp,
    decode_command,
    encode_config,
    encode_data,
    encode_header,
)

__all__ = ["PhasorSample", "PmuServer", "PmuServerCounters", "SampleSource", "pmu_config"]

logger = logging.getLogger(__name__)

#: What a sample source is: called with the frame's UTC time, returns the sample (or an
#: awaitable of it).
SampleSource = Callable[[pd.Timestamp], "PhasorSample | Awaitable[PhasorSample]"]

#: The default data format: float polar phasors and analogs, 16-bit integer FREQ/DFREQ.
#: Integer FREQ is the choice every reader handles: pyc37, for one, cannot decode a float
#: FREQ that carries the actual frequency (50 Hz) as the standard prescribes.
DEFAULT_FORMAT = DataFormat(polar=True, phasor_float=True, analog_float=True, freq_float=False)


def pmu_config(
    *,
    idcode: int,
    station_name: str,
    voltage_channels: Sequence[str],
    current_channels: Sequence[str] = (),
    nominal_frequency_hz: Literal[50, 60] = 50,
    data_rate: int = 10,
    data_format: DataFormat = DEFAULT_FORMAT,
    voltage_scale_v_per_bit: float = 0.01,
    current_scale_a_per_bit: float = 0.01,
    time_base: int = 1_000_000,
    cfg_count: int = 0,
) -> ConfigFrame:
    """Build and check the CFG-2 of a one-PMU stream.

    Parameters
    ----------
    idcode : int
        IDCODE of the PMU (1..65534).
    station_name : str
        Up to 16 ASCII characters.
    voltage_channels, current_channels : sequence of str
        Phasor channel names (up to 16 ASCII characters each); voltages come first in
        the data frames, then currents.
    nominal_frequency_hz : {50, 60}
        FNOM.
    data_rate : int
        Frames per second (positive) or seconds per frame (negative), not 0.
    data_format : DataFormat
        How values are written in data frames.
    voltage_scale_v_per_bit, current_scale_a_per_bit : float
        Resolution of 16-bit integer phasors [V/bit], [A/bit] (PHUNIT); unused for floats.
    time_base : int
        TIME_BASE, subdivisions of the second in FRACSEC.
    cfg_count : int
        CFGCNT.

    Raises
    ------
    ConfigError
        Listing every problem at once.
    """
    problems: list[str] = []
    names = list(voltage_channels) + list(current_channels)
    if not names:
        problems.append("a PMU needs at least one phasor channel")
    if len(set(names)) != len(names):
        problems.append(f"channel names are not unique: {names}")
    if data_rate == 0:
        problems.append("data_rate must not be 0 (frames per second, or -seconds per frame)")
    if data_rate > 0 and time_base % data_rate:
        problems.append(
            f"time_base {time_base} is not a multiple of data_rate {data_rate}: "
            "frame times would not be exact"
        )
    scales = {}
    for kind, per_bit in (
        ("voltage", voltage_scale_v_per_bit),
        ("current", current_scale_a_per_bit),
    ):
        scale = round(per_bit / 1e-5)
        if not 1 <= scale <= 0xFFFFFF:
            problems.append(f"{kind} scale {per_bit!r} per bit outside 1e-5 .. 167.77215")
        scales[kind] = max(1, min(scale, 0xFFFFFF))
    phasors = tuple(PhasorChannel(n, "voltage", scales["voltage"]) for n in voltage_channels)
    phasors += tuple(PhasorChannel(n, "current", scales["current"]) for n in current_channels)
    cfg = ConfigFrame(
        idcode,
        (
            PmuConfig(
                station_name,
                idcode,
                data_format,
                phasors,
                nominal_frequency_hz=nominal_frequency_hz,
                cfg_count=cfg_count,
            ),
        ),
        time_base=time_base,
        data_rate=data_rate,
    )
    problems += cfg.problems()
    if problems:
        raise ConfigError(problems, source=f"PMU {station_name!r} (IDCODE {idcode})")
    return cfg


@dataclass(frozen=True)
class PmuServerCounters:
    """Counters of a :class:`PmuServer`.

    Attributes
    ----------
    frames_sent : int
        Data frames written to clients (one per client per frame).
    commands_received : int
        Valid command frames received.
    clients : int
        Clients connected now.
    connections : int
        Connections accepted since start.
    config_frames_sent, header_frames_sent : int
        Answers to commands.
    commands_rejected : int
        Garbage, non-command frames and commands for another IDCODE (when strict).
    bytes_discarded : int
        Bytes from clients that were not part of any valid frame.
    source_errors : int
        Frames not sent because the source raised or returned an unusable sample.
    ticks_missed : int
        Reporting instants skipped because the event loop was late.
    clients_dropped : int
        Clients disconnected because they did not read their data (send buffer full).
    clients_refused : int
        Connections closed at once: the server (or the client's host) was full of clients
        that had all sent a command, so none could be evicted.
    clients_evicted : int
        Clients that had never sent a valid command, closed to make room for a new one.
    clients_timed_out : int
        Clients closed because they sent no valid command within ``handshake_timeout_s``
        of connecting, or, not streaming, nothing for ``idle_timeout_s``.
    """

    frames_sent: int
    commands_received: int
    clients: int
    connections: int
    config_frames_sent: int
    header_frames_sent: int
    commands_rejected: int
    bytes_discarded: int
    source_errors: int
    ticks_missed: int
    clients_dropped: int
    clients_refused: int = 0
    clients_evicted: int = 0
    clients_timed_out: int = 0


class _Client:
    __slots__ = ("commanded", "connected_at", "host", "peer", "streaming", "writer")

    def __init__(self, writer: asyncio.StreamWriter, now: float) -> None:
        self.writer = writer
        self.streaming = False
        self.commanded = False  # sent at least one valid command frame
        self.connected_at = now
        peer = writer.get_extra_info("peername")
        self.peer = f"{peer[0]}:{peer[1]}" if isinstance(peer, tuple) else str(peer)
        self.host = str(peer[0]) if isinstance(peer, tuple) else str(peer)


class PmuServer:
    """One PMU: a TCP server speaking C37.118.2-2011.

    Parameters
    ----------
    idcode, station_name, voltage_channels, current_channels, nominal_frequency_hz,
    data_rate, data_format, voltage_scale_v_per_bit, current_scale_a_per_bit, time_base
        The stream's configuration, see :func:`pmu_config`. Alternatively pass a ready
        ``config`` (then these must be left out).
    source : callable
        ``source(timestamp_utc) -> PhasorSample`` (or an awaitable of one): the values of
        the frame stamped ``timestamp_utc`` (a tz-aware UTC :class:`pandas.Timestamp`).
        Called once per reporting instant while at least one client streams.
    config : ConfigFrame, optional
        A complete CFG-2 instead of the keyword arguments above.
    host : str
        Interface to bind; loopback unless told otherwise.
    port : int
        TCP port; 0 picks a free one (see :attr:`port` after :meth:`start`).
    header_text : str, optional
        Text of the header frame.
    max_clients : int
        Most clients served at once. A new connection beyond it (or beyond
        ``max_clients_per_host``) evicts the oldest client that never sent a valid command;
        if every client did, the new connection is refused (closed at once, counted).
    max_clients_per_host : int
        Most clients from one IP address.
    handshake_timeout_s : float
        A client that sends no valid command this long after connecting is closed [s].
    idle_timeout_s : float
        A client that does not stream and sends nothing this long is closed [s].
    strict_idcode : bool
        Ignore (and count) commands addressed to another IDCODE. Off by default because
        some PDCs (pyc37, for one) put their own ID there.
    clock : callable
        Wall clock in integer nanoseconds since the Unix epoch (UTC).
    max_send_buffer : int
        A client whose unsent data exceeds this many bytes is disconnected.
    """

    def __init__(
        self,
        *,
        source: SampleSource,
        idcode: int | None = None,
        station_name: str | None = None,
        voltage_channels: Sequence[str] = (),
        current_channels: Sequence[str] = (),
        nominal_frequency_hz: Literal[50, 60] = 50,
        data_rate: int = 10,
        data_format: DataFormat = DEFAULT_FORMAT,
        voltage_scale_v_per_bit: float = 0.01,
        current_scale_a_per_bit: float = 0.01,
        time_base: int = 1_000_000,
        config: ConfigFrame | None = None,
        host: str = "127.0.0.1",
        port: int = 0,
        header_text: str | None = None,
        max_clients: int = 16,
        max_clients_per_host: int = 8,
        handshake_timeout_s: float = 5.0,
        idle_timeout_s: float = 60.0,
        strict_idcode: bool = False,
        clock: Callable[[], int] = time.time_ns,
        max_send_buffer: int = 1 << 20,
    ) -> None:
        if config is None:
            if idcode is None or station_name is None:
                raise ConfigError("PmuServer needs idcode and station_name, or a config")
            config = pmu_config(
                idcode=idcode,
                station_name=station_name,
                voltage_channels=voltage_channels,
                current_channels=current_channels,
                nominal_frequency_hz=nominal_frequency_hz,
                data_rate=data_rate,
                data_format=data_format,
                voltage_scale_v_per_bit=voltage_scale_v_per_bit,
                current_scale_a_per_bit=current_scale_a_per_bit,
                time_base=time_base,
            )
        else:
            if idcode is not None or station_name is not None or voltage_channels:
                raise ConfigError("PmuServer: pass either config or idcode/station_name/channels")
            problems = config.problems()
            if config.data_rate == 0:
                problems.append("DATA_RATE 0")
            if problems:
                raise ConfigError(problems, source="PmuServer config")
        if not 0 <= port <= 65535:
            raise ConfigError(f"PmuServer: port {port} outside 0..65535")
        limits = []
        for name, value in (
            ("max_clients", max_clients),
            ("max_clients_per_host", max_clients_per_host),
        ):
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                limits.append(f"{name}={value!r}; allowed: an integer >= 1")
        for name, t in (
            ("handshake_timeout_s", handshake_timeout_s),
            ("idle_timeout_s", idle_timeout_s),
        ):
            if not (isinstance(t, int | float) and 0 < t < float("inf")):
                limits.append(f"{name}={t!r}; allowed: a number > 0 [s]")
        if limits:
            raise ConfigError(limits, source="PmuServer")
        self.config = config
        self.source = source
        self.host = host
        self._port = port
        self.header_text = (
            header_text
            if header_text is not None
            else f"voltsense PMU emulator {config.pmus[0].station_name} IDCODE {config.idcode}"
        )
        self.max_clients = max_clients
        self.max_clients_per_host = max_clients_per_host
        self.handshake_timeout_s = float(handshake_timeout_s)
        self.idle_timeout_s = float(idle_timeout_s)
        self.strict_idcode = strict_idcode
        self.clock = clock
        self.max_send_buffer = max_send_buffer
        self._server: asyncio.Server | None = None
        self._ticker: asyncio.Task[None] | None = None
        self._clients: set[_Client] = set()
        self._handlers: set[asyncio.Task[None]] = set()
        self._n = dict.fromkeys(
            (
                "frames_sent",
                "commands_received",
                "connections",
                "config_frames_sent",
                "header_frames_sent",
                "commands_rejected",
                "bytes_discarded",
                "source_errors",
                "ticks_missed",
                "clients_dropped",
                "clients_refused",
                "clients_evicted",
                "clients_timed_out",
            ),
            0,
        )
        self._wake = asyncio.Event()

    # -- lifecycle ---------------------------------------------------------------------

    @property
    def idcode(self) -> int:
        """IDCODE of this PMU's stream."""
        return self.config.idcode

    @property
    def port(self) -> int:
        """The bound TCP port (the real one once started, also when 0 was asked)."""
        return self._port

    @property
    def counters(self) -> PmuServerCounters:
        """A snapshot of the counters."""
        return PmuServerCounters(clients=len(self._clients), **self._n)

    async def start(self) -> None:
        """Bind and start serving (returns once listening)."""
        if self._server is not None:
            return
        self._server = await asyncio.start_server(self._handle, self.host, self._port)
        sockets = self._server.sockets
        if sockets:
            self._port = sockets[0].getsockname()[1]
        self._ticker = asyncio.create_task(self._tick_loop(), name=f"pmu-{self.idcode}-ticker")
        logger.info(
            "PMU %s (IDCODE %d) listening on %s:%d, %s frames/s",
            self.config.pmus[0].station_name,
            self.idcode,
            self.host,
            self._port,
            self.config.data_rate,
        )

    async def stop(self) -> None:
        """Stop listening, close every client and the streaming task."""
        if self._server is None:
            return
        self._server.close()
        if self._ticker is not None:
            self._ticker.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._ticker
        for client in list(self._clients):
            client.writer.close()
        for task in list(self._handlers):
            task.cancel()
        if self._handlers:
            await asyncio.wait(self._handlers, timeout=2.0)
        with contextlib.suppress(Exception):
            await asyncio.wait_for(self._server.wait_closed(), timeout=2.0)
        self._server = None
        logger.info("PMU IDCODE %d stopped: %s", self.idcode, self.counters)

    async def __aenter__(self) -> PmuServer:
        await self.start()
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.stop()

    # -- clients -----------------------------------------------------------------------

    def _admit(self, client: _Client) -> bool:
        """Make room for ``client`` (evicting clients that never sent a command) or say no."""
        for limit, pool in (
            (self.max_clients_per_host, [c for c in self._clients if c.host == client.host]),
            (self.max_clients, list(self._clients)),
        ):
            if len(pool) < limit:
                continue
            idle = sorted((c for c in pool if not c.commanded), key=lambda c: c.connected_at)
            if len(pool) - len(idle) >= limit:
                return False
            for victim in idle[: len(pool) - limit + 1]:
                self._n["clients_evicted"] += 1
                logger.warning(
                    "PMU %d: evicting %s (no command since it connected) for %s",
                    self.idcode,
                    victim.peer,
                    client.peer,
                )
                self._clients.discard(victim)
                victim.streaming = False
                victim.writer.transport.abort()
        return True

    async def _handle(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        task = asyncio.current_task()
        if task is not None:
            self._handlers.add(task)
        client = _Client(writer, asyncio.get_running_loop().time())
        self._n["connections"] += 1
        try:
            if not self._admit(client):
                self._n["clients_refused"] += 1
                logger.warning(
                    "PMU %d: refusing %s, %d clients (every one sent a command)",
                    self.idcode,
                    client.peer,
                    len(self._clients),
                )
                return
            self._clients.add(client)
            logger.info("PMU %d: client %s connected", self.idcode, client.peer)
            await self._serve(client, reader)
        except TimeoutError:
            self._n["clients_timed_out"] += 1
            logger.warning(
                "PMU %d: closing %s: %s",
                self.idcode,
                client.peer,
                "no valid command in time" if not client.commanded else "idle",
            )
        except (ConnectionError, asyncio.IncompleteReadError, OSError) as exc:
            logger.info("PMU %d: client %s lost: %s", self.idcode, client.peer, exc)
        except asyncio.CancelledError:
            pass
        finally:
            self._clients.discard(client)
            writer.close()
            with contextlib.suppress(Exception):
                await asyncio.wait_for(writer.wait_closed(), timeout=1.0)
            if task is not None:
                self._handlers.discard(task)
            logger.info("PMU %d: client %s gone", self.idcode, client.peer)

    def _read_timeout(self, client: _Client) -> float | None:
        """How long the next read may wait: the handshake deadline until a valid command
        came, the idle timeout while not streaming, no limit while streaming."""
        if not client.commanded:
            left = (
                client.connected_at + self.handshake_timeout_s - asyncio.get_running_loop().time()
            )
            return max(left, 0.0)
        return None if client.streaming else self.idle_timeout_s

    async def _serve(self, client: _Client, reader: asyncio.StreamReader) -> None:
        reassembler = FrameReassembler(max_frame_size=4096)
        while True:
            chunk = await asyncio.wait_for(reader.read(4096), self._read_timeout(client))
            if not chunk:
                return
            before = reassembler.counters
            frames = reassembler.feed(chunk)
            after = reassembler.counters
            self._n["bytes_discarded"] += after.bytes_discarded - before.bytes_discarded
            self._n["commands_rejected"] += after.frames_rejected - before.frames_rejected
            for raw in frames:
                self._on_frame(client, raw)
            await client.writer.drain()

    def _on_frame(self, client: _Client, raw: bytes) -> None:
        if (raw[1] >> 4) & 0x7 != FrameType.COMMAND:
            self._n["commands_rejected"] += 1
            logger.debug("PMU %d: %s sent a non-command frame", self.idcode, client.peer)
            return
        try:
            cmd = decode_command(raw)
        except FrameError as exc:
            self._n["commands_rejected"] += 1
            logger.debug("PMU %d: bad command from %s: %s", self.idcode, client.peer, exc)
            return
        if self.strict_idcode and cmd.idcode != self.idcode:
            self._n["commands_rejected"] += 1
            logger.info("PMU %d: command for IDCODE %d ignored", self.idcode, cmd.idcode)
            return
        self._n["commands_received"] += 1
        client.commanded = True
        self._answer(client, cmd)

    def _answer(self, client: _Client, cmd: CommandFrame) -> None:
        now = self._now_timestamp()
        code = cmd.known
        logger.debug("PMU %d: %s from %s", self.idcode, code or cmd.command, client.peer)
        if code is Command.TURN_ON:
            client.streaming = True
            self._wake.set()
        elif code is Command.TURN_OFF:
            client.streaming = False
        elif code is Command.SEND_CFG2 or code is Command.SEND_CFG1:
            cfg = self.config.with_timestamp(now)
            if code is Command.SEND_CFG1:
                cfg = ConfigFrame(
                    cfg.idcode, cfg.pmus, cfg.time_base, cfg.data_rate, now, 1, cfg.version
                )
            client.writer.write(encode_config(cfg))
            self._n["config_frames_sent"] += 1
        elif code is Command.SEND_HEADER:
            client.writer.write(encode_header(HeaderFrame(self.idcode, self.header_text, now)))
            self._n["header_frames_sent"] += 1
        else:
            self._n["commands_rejected"] += 1
            logger.info("PMU %d: unsupported command 0x%04X", self.idcode, cmd.command)

    def _now_timestamp(self) -> Timestamp:
        return Timestamp.from_unix_ns(self.clock(), self.config.time_base)

    # -- streaming ---------------------------------------------------------------------

    def _instant(self, k: int) -> tuple[int, Timestamp]:
        """Nanosecond time and timestamp of the k-th reporting instant since the epoch."""
        rate = self.config.data_rate
        tb = self.config.time_base
        if rate > 0:
            soc, j = divmod(k, rate)
            fracsec = j * tb // rate
            t_ns = soc * 1_000_000_000 + j * 1_000_000_000 // rate
        else:
            soc, fracsec = k * -rate, 0
            t_ns = soc * 1_000_000_000
        return t_ns, Timestamp(soc, fracsec)

    def _index_at(self, t_ns: int) -> int:
        """Index of the last reporting instant at or before ``t_ns``."""
        rate = self.config.data_rate
        if rate > 0:
            return t_ns * rate // 1_000_000_000
        return t_ns // (-rate * 1_000_000_000)

    async def _tick_loop(self) -> None:
        k = self._index_at(self.clock()) + 1
        while True:
            if not any(c.streaming for c in self._clients):
                self._wake.clear()
                await self._wake.wait()
                k = self._index_at(self.clock()) + 1
            t_ns, ts = self._instant(k)
            delay = (t_ns - self.clock()) / 1e9
            if delay > 0:
                await asyncio.sleep(delay)
            latest = self._index_at(self.clock())
            if latest > k:  # the loop was late: skip to the newest instant
                self._n["ticks_missed"] += latest - k
                k = latest
                t_ns, ts = self._instant(k)
            await self._emit(t_ns, ts)
            k += 1

    async def _emit(self, t_ns: int, ts: Timestamp) -> None:
        streaming = [c for c in self._clients if c.streaming]
        if not streaming:
            return
        try:
            sample = self.source(pd.Timestamp(t_ns, unit="ns", tz="UTC"))
            if inspect.isawaitable(sample):
                sample = await sample
            if not isinstance(sample, PhasorSample):
                raise TypeError(f"source returned {type(sample).__name__}, not PhasorSample")
            raw = encode_data(DataFrame(self.idcode, ts, (sample,)), self.config)
        except Exception as exc:  # a faulty source must not stop the PMU
            self._n["source_errors"] += 1
            level = logging.WARNING if self._n["source_errors"] <= 10 else logging.DEBUG
            logger.log(level, "PMU %d: no frame at %s: %s", self.idcode, ts, exc)
            return
        for client in streaming:
            transport = client.writer.transport
            if transport.is_closing():
                continue
            if transport.get_write_buffer_size() > self.max_send_buffer:
                self._n["clients_dropped"] += 1
                logger.warning("PMU %d: dropping %s, it does not read", self.idcode, client.peer)
                client.streaming = False
                transport.abort()
                continue
            client.writer.write(raw)
            self._n["frames_sent"] += 1
