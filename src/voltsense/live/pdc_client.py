"""A C37.118.2-2011 PDC client (asyncio): read one PMU's stream, robustly.

:class:`PdcClient` connects to a PMU, asks for its CFG-2, turns transmission on and
decodes every data frame with that configuration, handing each to ``on_frame(frame,
config)``. It never crashes on input: garbage, bad CRCs, frames of an unknown IDCODE or
that do not match the configuration are dropped and counted by reason. A lost connection
is re-established with exponential backoff; a PMU that goes silent (no data frame for
``stale_after_s``) raises the :attr:`~PdcClient.stale` flag and a ``"stale"`` event, and
after ``silence_reconnect_s`` the connection is dropped and made anew.

Examples
--------
>>> async def main():                                     # doctest: +SKIP
...     client = PdcClient(host="127.0.0.1", port=4712, idcode=3,
...                        on_frame=lambda frame, cfg: print(frame.timestamp))
...     async with client:
...         await asyncio.sleep(10)
...     print(client.counters)
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time
from collections import Counter
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field
from typing import Literal

from voltsense.errors import ConfigError
from voltsense.live.c37118 import (
    Command,
    CommandFrame,
    ConfigFrame,
    DataFrame,
    FrameError,
    FrameReassembler,
    FrameType,
    HeaderFrame,
    Timestamp,
    decode_config,
    decode_data,
    decode_header,
    encode_command,
)

__all__ = ["PdcClient", "PdcCounters", "PdcEvent"]

logger = logging.getLogger(__name__)

EventKind = Literal[
    "connected",
    "connect_failed",
    "refused",
    "disconnected",
    "config",
    "stale",
    "recovered",
    "crashed",
]


@dataclass(frozen=True)
class PdcEvent:
    """Something that happened to a stream.

    Attributes
    ----------
    kind : str
        ``connected``, ``connect_failed``, ``refused`` (the PMU closed the connection
        before sending a CFG-2: busy, or not a PMU), ``disconnected``, ``config`` (a CFG-2
        was received), ``stale`` (no data frame for ``stale_after_s``), ``recovered`` or
        ``crashed`` (a task of the client died of an unexpected error and was restarted).
    idcode : int
        IDCODE of the stream.
    time_ns : int
        Wall-clock time of the event [ns since the Unix epoch].
    detail : str
        Human-readable detail.
    """

    kind: EventKind
    idcode: int
    time_ns: int
    detail: str = ""


@dataclass(frozen=True)
class PdcCounters:
    """Counters of a :class:`PdcClient`.

    Attributes
    ----------
    frames_received : int
        Data frames decoded and handed to ``on_frame``.
    frames_rejected : int
        Everything dropped, all reasons together (= sum of ``rejected``).
    rejected : dict of str to int
        Drops by reason: the stream-level reasons of the reassembler (``bad_sync``,
        ``bad_crc``, ``bad_size``... one per run of garbage) and the frame-level ones
        (``unknown_idcode``, ``config_mismatch``, ``config_missing``, ``bad_field``,
        ``unexpected_frame``, ``decode_error`` for anything else a decoder raised).
    reconnects : int
        Connections that delivered a CFG-2, after the first one.
    connect_failures : int
        Failed connection attempts.
    connections_refused : int
        Connections the PMU accepted and closed before sending a CFG-2.
    bytes_discarded : int
        Bytes that were not part of any valid frame.
    stale_events : int
        Times the stream went silent.
    callback_errors : int
        Exceptions raised by ``on_frame`` (logged, then ignored).
    task_restarts : int
        Times a task of the client died of an unexpected error and was restarted.
    """

    frames_received: int
    frames_rejected: int
    rejected: dict[str, int] = field(default_factory=dict)
    reconnects: int = 0
    connect_failures: int = 0
    bytes_discarded: int = 0
    stale_events: int = 0
    callback_errors: int = 0
    connections_refused: int = 0
    task_restarts: int = 0


class _Retry(Exception):
    """Drop the connection and connect again."""


class PdcClient:
    """Read one PMU's C37.118.2 stream over TCP.

    Parameters
    ----------
    host, port : str, int
        Where the PMU listens.
    idcode : int
        IDCODE of the PMU's stream: commands are addressed to it and data frames of any
        other IDCODE are rejected (``unknown_idcode``).
    on_frame : callable, optional
        ``on_frame(frame, config)`` for every decoded data frame, with the CFG-2 that
        decoded it. Exceptions it raises are counted and logged, not propagated. To feed
        an :class:`asyncio.Queue`, pass ``lambda f, c: queue.put_nowait((f, c))``.
    on_event : callable, optional
        ``on_event(event)`` for every :class:`PdcEvent`.
    stale_after_s : float
        Silence after which the stream is flagged stale [s].
    silence_reconnect_s : float or None
        Silence after which the connection is dropped and re-established [s]; None never.
    backoff_initial_s, backoff_max_s : float
        Reconnection delays: doubled after each failure from the first up to the cap [s].
    connect_timeout_s : float
        Timeout of a TCP connect [s].
    config_timeout_s : float
        Time to wait for the CFG-2 after asking for it [s].
    config_refresh_s : float
        Least time between two requests for a fresh CFG-2 [s]. One is asked for when a
        data frame does not match the configuration or STAT announces a change.
    clock : callable
        Wall clock in integer ns since the Unix epoch (for event times).
    """

    def __init__(
        self,
        *,
        host: str,
        port: int,
        idcode: int,
        on_frame: Callable[[DataFrame, ConfigFrame], None] | None = None,
        on_event: Callable[[PdcEvent], None] | None = None,
        stale_after_s: float = 3.0,
        silence_reconnect_s: float | None = 10.0,
        backoff_initial_s: float = 0.5,
        backoff_max_s: float = 30.0,
        connect_timeout_s: float = 5.0,
        config_timeout_s: float = 5.0,
        config_refresh_s: float = 5.0,
        clock: Callable[[], int] = time.time_ns,
    ) -> None:
        problems = []
        if not 1 <= idcode <= 65534:
            problems.append(f"idcode {idcode} outside 1..65534")
        if not 0 < port <= 65535:
            problems.append(f"port {port} outside 1..65535")
        for name, value in (
            ("stale_after_s", stale_after_s),
            ("backoff_initial_s", backoff_initial_s),
            ("backoff_max_s", backoff_max_s),
            ("connect_timeout_s", connect_timeout_s),
            ("config_timeout_s", config_timeout_s),
            ("config_refresh_s", config_refresh_s),
        ):
            if not value > 0:
                problems.append(f"{name} must be > 0, got {value!r}")
        if silence_reconnect_s is not None and not silence_reconnect_s > 0:
            problems.append(f"silence_reconnect_s must be > 0 or None, got {silence_reconnect_s!r}")
        if backoff_max_s < backoff_initial_s:
            problems.append("backoff_max_s is below backoff_initial_s")
        if problems:
            raise ConfigError(problems, source=f"PdcClient {host}:{port}")
        self.host = host
        self.port = port
        self.idcode = idcode
        self.on_frame = on_frame
        self.on_event = on_event
        self.stale_after_s = stale_after_s
        self.silence_reconnect_s = silence_reconnect_s
        self.backoff_initial_s = backoff_initial_s
        self.backoff_max_s = backoff_max_s
        self.connect_timeout_s = connect_timeout_s
        self.config_timeout_s = config_timeout_s
        self.config_refresh_s = config_refresh_s
        self.clock = clock
        #: The CFG-2 in use (None until one was received).
        self.config: ConfigFrame | None = None
        #: The last header frame received, if any.
        self.header: HeaderFrame | None = None
        #: True while the stream is silent for longer than ``stale_after_s``.
        self.stale = False
        #: True while a connection is up.
        self.connected = False
        self._frames = 0
        self._rejected: Counter[str] = Counter()
        self._connects = 0  # connections that delivered a CFG-2
        self._connect_failures = 0
        self._refused = 0
        self._task_restarts = 0
        self._bytes_discarded = 0
        self._stale_events = 0
        self._callback_errors = 0
        self._last_data = 0.0
        self._task: asyncio.Task[None] | None = None
        self._watchdog: asyncio.Task[None] | None = None
        self._stopping = asyncio.Event()
        self._got_config = asyncio.Event()
        self._writer: asyncio.StreamWriter | None = None
        self._last_cfg_request = -1e9
        self._resend_cfg = False
        self._frames_since_connect = 0
        self._discarded_seen = 0
        self._rejected_seen: dict[str, int] = {}
        self._session_config: ConfigFrame | None = None

    # -- public ------------------------------------------------------------------------

    @property
    def counters(self) -> PdcCounters:
        """A snapshot of the counters."""
        return PdcCounters(
            frames_received=self._frames,
            frames_rejected=sum(self._rejected.values()),
            rejected=dict(self._rejected),
            reconnects=max(0, self._connects - 1),
            connect_failures=self._connect_failures,
            bytes_discarded=self._bytes_discarded,
            stale_events=self._stale_events,
            callback_errors=self._callback_errors,
            connections_refused=self._refused,
            task_restarts=self._task_restarts,
        )

    async def start(self) -> None:
        """Start connecting and reading in the background."""
        if self._task is not None:
            return
        self._stopping.clear()
        self._last_data = asyncio.get_running_loop().time()
        self._task = asyncio.create_task(
            self._supervise("reader", self._run), name=f"pdc-{self.idcode}"
        )
        self._watchdog = asyncio.create_task(
            self._supervise("watchdog", self._watch), name=f"pdc-{self.idcode}-watchdog"
        )

    async def stop(self) -> None:
        """Turn transmission off (best effort), close the connection, stop the tasks."""
        self._stopping.set()
        writer = self._writer
        if writer is not None and not writer.is_closing():
            with contextlib.suppress(Exception):
                writer.write(self._command(Command.TURN_OFF))
                await asyncio.wait_for(writer.drain(), timeout=0.5)
        for task in (self._task, self._watchdog):
            if task is not None:
                task.cancel()
                try:
                    await task
                except asyncio.CancelledError:
                    pass
                except Exception:  # the supervisor catches everything; say so if not
                    logger.exception("PDC IDCODE %d: task ended with an error", self.idcode)
        self._task = self._watchdog = None

    async def wait_config(self, timeout: float) -> ConfigFrame:
        """Wait until a CFG-2 is known and return it (``TimeoutError`` after ``timeout`` s)."""
        await asyncio.wait_for(self._got_config.wait(), timeout)
        assert self.config is not None
        return self.config

    async def __aenter__(self) -> PdcClient:
        await self.start()
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.stop()

    # -- internals ---------------------------------------------------------------------

    def _event(self, kind: EventKind, detail: str = "") -> None:
        event = PdcEvent(kind, self.idcode, self.clock(), detail)
        level = (
            logging.WARNING if kind in ("stale", "connect_failed", "disconnected") else logging.INFO
        )
        logger.log(
            level, "PDC %s:%d IDCODE %d: %s %s", self.host, self.port, self.idcode, kind, detail
        )
        if self.on_event is not None:
            try:
                self.on_event(event)
            except Exception:
                logger.exception("on_event raised for %s", event)

    def _command(self, command: Command) -> bytes:
        ts = Timestamp.from_unix_ns(self.clock(), 1_000_000)
        return encode_command(CommandFrame(self.idcode, int(command), ts))

    def _reject(self, reason: str, detail: object) -> None:
        self._rejected[reason] += 1
        logger.debug("PDC IDCODE %d: rejected (%s): %s", self.idcode, reason, detail)

    async def _supervise(self, name: str, body: Callable[[], Awaitable[None]]) -> None:
        """Run ``body`` until stopped; if it dies of any error, count, log, restart it."""
        while not self._stopping.is_set():
            try:
                await body()
                return
            except asyncio.CancelledError:
                raise
            except Exception as exc:
                self._task_restarts += 1
                logger.error(
                    "PDC %s:%d IDCODE %d: the %s task died (%s: %s); restarting it",
                    self.host,
                    self.port,
                    self.idcode,
                    name,
                    type(exc).__name__,
                    exc,
                    exc_info=True,
                )
                self.connected = False
                writer, self._writer = self._writer, None
                if writer is not None:
                    writer.transport.abort()
                self._event("crashed", f"{name}: {type(exc).__name__}: {exc}")
                await self._sleep_backoff(min(self._task_restarts, 4))

    async def _run(self) -> None:
        failures = 0
        while not self._stopping.is_set():
            try:
                reader, writer = await asyncio.wait_for(
                    asyncio.open_connection(self.host, self.port), self.connect_timeout_s
                )
            except (TimeoutError, OSError) as exc:
                self._connect_failures += 1
                self._event("connect_failed", f"{type(exc).__name__}: {exc}")
                failures += 1
                await self._sleep_backoff(failures)
                continue
            self._writer = writer
            self.connected = True
            self._event("connected", f"{self.host}:{self.port}")
            healthy = False
            self._session_config = None
            try:
                healthy = await self._session(reader, writer)
            except (TimeoutError, OSError, asyncio.IncompleteReadError, _Retry) as exc:
                if self._session_config is None and not isinstance(exc, TimeoutError | _Retry):
                    self._refused += 1
                    self._event("refused", f"closed before a CFG-2: {type(exc).__name__}: {exc}")
                else:
                    self._event("disconnected", f"{type(exc).__name__}: {exc}")
            else:
                if self._session_config is None:
                    self._refused += 1
                    self._event("refused", "closed by the PMU before it sent a CFG-2")
                else:
                    self._event("disconnected", "closed by the PMU")
            finally:
                self.connected = False
                self._writer = None
                writer.close()
                with contextlib.suppress(Exception):
                    await asyncio.wait_for(writer.wait_closed(), timeout=1.0)
            failures = 0 if healthy or self._frames_since_connect > 0 else failures + 1
            if not self._stopping.is_set():
                await self._sleep_backoff(max(failures, 1))

    async def _sleep_backoff(self, failures: int) -> None:
        delay = min(self.backoff_initial_s * 2 ** (failures - 1), self.backoff_max_s)
        with contextlib.suppress(asyncio.TimeoutError):
            await asyncio.wait_for(self._stopping.wait(), delay)

    async def _session(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> bool:
        """One connection: CFG-2, turn on, read until the stream ends. True if it streamed."""
        self._frames_since_connect = 0
        self._discarded_seen = 0
        self._rejected_seen = {}
        self._session_config = None
        reassembler = FrameReassembler()
        loop = asyncio.get_running_loop()
        # one command per write and per round trip: some PMUs (pyc37's, for one) read a
        # single frame per receive and lose commands that arrive in the same segment
        writer.write(self._command(Command.SEND_CFG2))
        self._last_cfg_request = loop.time()
        await writer.drain()
        deadline = loop.time() + self.config_timeout_s
        while self._session_config is None:
            remaining = deadline - loop.time()
            if remaining <= 0:
                raise _Retry(f"no CFG-2 within {self.config_timeout_s} s")
            chunk = await asyncio.wait_for(reader.read(65536), remaining)
            if not chunk:
                return False
            self._feed(reassembler, chunk, before_config=True)
        self._connects += 1
        writer.write(self._command(Command.TURN_ON))
        await writer.drain()
        self._last_data = loop.time()
        while True:
            chunk = await reader.read(65536)
            if not chunk:
                reassembler.reset()
                self._account(reassembler)
                return self._frames_since_connect > 0
            self._feed(reassembler, chunk, before_config=False)
            if self._resend_cfg and loop.time() - self._last_cfg_request >= self.config_refresh_s:
                writer.write(self._command(Command.SEND_CFG2))
                self._last_cfg_request = loop.time()
                self._resend_cfg = False
            await writer.drain()

    def _account(self, reassembler: FrameReassembler) -> None:
        counters = reassembler.counters
        self._bytes_discarded += counters.bytes_discarded - self._discarded_seen
        self._discarded_seen = counters.bytes_discarded
        for reason, count in counters.rejected.items():
            new = count - self._rejected_seen.get(reason, 0)
            if new:
                self._rejected[reason] += new
        self._rejected_seen = dict(counters.rejected)

    def _feed(self, reassembler: FrameReassembler, chunk: bytes, *, before_config: bool) -> None:
        frames = reassembler.feed(chunk)
        self._account(reassembler)
        for raw in frames:
            self._on_raw(raw, before_config=before_config)

    def _on_raw(self, raw: bytes, *, before_config: bool) -> None:
        ftype = (raw[1] >> 4) & 0x7
        idcode = (raw[4] << 8) | raw[5]
        if ftype == FrameType.DATA:
            if before_config:
                self._reject("config_missing", "data frame before the CFG-2")
                return
            config = self.config
            if idcode != self.idcode:
                self._reject("unknown_idcode", f"IDCODE {idcode}")
                return
            assert config is not None
            try:
                frame = decode_data(raw, config)
            except FrameError as exc:
                self._reject(exc.reason, exc)
                if exc.reason == "config_mismatch":
                    self._resend_cfg = True
                return
            except Exception as exc:  # a decoder bug must cost one frame, not the stream
                self._reject("decode_error", f"{type(exc).__name__}: {exc}")
                return
            self._on_data(frame, config)
        elif ftype == FrameType.CFG2:
            try:
                cfg = decode_config(raw)
            except FrameError as exc:
                self._reject(exc.reason, exc)
                return
            except Exception as exc:
                self._reject("decode_error", f"{type(exc).__name__}: {exc}")
                return
            if cfg.idcode != self.idcode:
                self._reject("unknown_idcode", f"CFG-2 of IDCODE {cfg.idcode}")
                return
            if cfg != self.config:
                self._event(
                    "config",
                    f"{cfg.num_pmu} PMU(s), {sum(len(p.phasors) for p in cfg.pmus)} phasors,"
                    f" {cfg.data_rate} frames/s",
                )
            self.config = cfg
            self._session_config = cfg
            self._got_config.set()
        elif ftype == FrameType.HEADER:
            try:
                self.header = decode_header(raw)
            except FrameError as exc:
                self._reject(exc.reason, exc)
            except Exception as exc:
                self._reject("decode_error", f"{type(exc).__name__}: {exc}")
        else:
            self._reject("unexpected_frame", f"frame type {ftype} from a PMU")

    def _on_data(self, frame: DataFrame, config: ConfigFrame) -> None:
        self._frames += 1
        self._frames_since_connect += 1
        self._last_data = asyncio.get_running_loop().time()
        if self.stale:
            self.stale = False
            self._event("recovered", f"data again at {frame.timestamp.soc}")
        if any(s.stat.config_change for s in frame.pmus):
            self._resend_cfg = True
        if self.on_frame is not None:
            try:
                self.on_frame(frame, config)
            except Exception:
                self._callback_errors += 1
                logger.exception("PDC IDCODE %d: on_frame raised", self.idcode)

    async def _watch(self) -> None:
        loop = asyncio.get_running_loop()
        period = min(0.25, self.stale_after_s / 4)
        while True:
            await asyncio.sleep(period)
            silent = loop.time() - self._last_data
            if not self.stale and silent > self.stale_after_s:
                self.stale = True
                self._stale_events += 1
                self._event("stale", f"no data frame for {silent:.1f} s")
            if (
                self.silence_reconnect_s is not None
                and self.connected
                and silent > self.silence_reconnect_s
                and self._writer is not None
            ):
                logger.warning(
                    "PDC IDCODE %d: silent for %.1f s, reconnecting", self.idcode, silent
                )
                self._last_data = loop.time()  # one reconnect per silence period
                self._writer.transport.abort()
