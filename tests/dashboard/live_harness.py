"""emulate + run --dashboard on loopback, for the browser tests, the screenshot and the
cycle-time measurement (benchmarks/bench_dashboard.py)."""

from __future__ import annotations

import asyncio
import json
import os
import re
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

from tests.live.conftest import twin_recording
from tests.live.test_live_inprocess import free_ports, site_text

#: A 5-s period keeps a test short; the twin window around noon keeps preparation fast.
FAST = {
    "control.period_s": 5,
    "control.deadline_s": 4.0,
    "time.start_s": 43200,
    "time.duration_s": 1800,
}


class Proc:
    """A ``voltsense`` subprocess whose output is collected in threads."""

    def __init__(self, *args: str) -> None:
        self.p = subprocess.Popen(
            [sys.executable, "-m", "voltsense", *args],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            env={**os.environ, "PYTHONUNBUFFERED": "1"},
        )
        self.err: list[str] = []
        self.out: list[str] = []
        for stream, lines in ((self.p.stderr, self.err), (self.p.stdout, self.out)):
            threading.Thread(target=self._pump, args=(stream, lines), daemon=True).start()

    @staticmethod
    def _pump(stream: IO[str] | None, lines: list[str]) -> None:
        assert stream is not None
        for line in stream:
            lines.append(line)

    def wait_for(self, pattern: str, timeout: float) -> re.Match[str]:
        end = time.monotonic() + timeout
        while True:
            for line in self.err:
                m = re.search(pattern, line)
                if m:
                    return m
            if self.p.poll() is not None or time.monotonic() > end:
                raise AssertionError(f"no {pattern!r} on stderr: " + "".join(self.err[-20:]))
            time.sleep(0.05)

    def stop(self, timeout: float = 30.0) -> dict[str, Any] | None:
        """SIGTERM, wait; the last JSON line of stdout (the counters) if any."""
        if self.p.poll() is None:
            self.p.send_signal(signal.SIGTERM)
            try:
                self.p.wait(timeout)
            except subprocess.TimeoutExpired:
                self.p.kill()
                self.p.wait(10)
        time.sleep(0.2)
        lines = [json.loads(x) for x in self.out if x.startswith("{")]
        return lines[-1] if lines else None


class MuteProxy:
    """TCP proxy in front of one PMU: forwards everything; while ``mute``, drops its data
    frames (the PMU goes silent, its connection stays up)."""

    def __init__(self, upstream_port: int) -> None:
        self.upstream_port = upstream_port
        self.port = 0
        self.mute = False
        self._loop = asyncio.new_event_loop()
        started = threading.Event()
        threading.Thread(target=self._run, args=(started,), daemon=True).start()
        assert started.wait(10)

    def _run(self, started: threading.Event) -> None:
        asyncio.set_event_loop(self._loop)

        async def main() -> None:
            server = await asyncio.start_server(self._handle, "127.0.0.1", 0)
            self.port = server.sockets[0].getsockname()[1]
            started.set()
            await asyncio.Event().wait()

        self._loop.run_until_complete(main())

    async def _handle(self, cr: asyncio.StreamReader, cw: asyncio.StreamWriter) -> None:
        try:
            ur, uw = await asyncio.open_connection("127.0.0.1", self.upstream_port)
        except OSError:
            cw.close()
            return

        async def up() -> None:
            while chunk := await cr.read(4096):
                uw.write(chunk)
                await uw.drain()
            uw.close()

        async def down() -> None:
            buf = b""
            while chunk := await ur.read(65536):
                buf += chunk
                while len(buf) >= 4 and len(buf) >= int.from_bytes(buf[2:4], "big"):
                    size = int.from_bytes(buf[2:4], "big")
                    frame, buf = buf[:size], buf[size:]
                    if self.mute and (frame[1] >> 4) & 0x7 == 0:  # a data frame
                        continue
                    cw.write(frame)
                await cw.drain()
            cw.close()

        await asyncio.gather(up(), down(), return_exceptions=True)


@dataclass
class LiveRun:
    url: str
    log: Path
    run: Proc
    emulator: Proc
    proxy: MuteProxy
    extra: dict[str, Any] = field(default_factory=dict)


@contextmanager
def live_run(
    tmp: Path,
    *,
    dashboard: bool = True,
    overrides: Mapping[str, Any] = FAST,
    run_args: Sequence[str] = ("--stale-after", "3"),
    on_stop: Callable[[dict[str, Any] | None], None] | None = None,
) -> Iterator[LiveRun]:
    """An emulator and ``run --dashboard`` on loopback; PMU-B13 reaches ``run`` through a
    :class:`MuteProxy`. ``run`` has no twin: it is seeded from a recording of the twin
    without control (without one it would start in safe mode, sending no setpoints)."""
    from voltsense.simulation.engine import prepare

    ports = free_ports(10)
    proxy = MuteProxy(ports[6])
    emu_site = tmp / "emulate.toml"
    emu_site.write_text(site_text(ports[:9], tmp / "unused.sqlite", overrides))
    run_site = tmp / "run.toml"
    log = tmp / "run.sqlite"
    run_site.write_text(site_text(ports[:9], log, overrides, pmu_ports={"B13": proxy.port}))
    emulator = Proc("emulate", "--site", str(emu_site), "--start", "12:05:00")
    run: Proc | None = None
    try:
        seed = twin_recording(
            prepare("desl-2022-07-18", overrides=[f"{k}={v}" for k, v in overrides.items()]),
            tmp / "seed.parquet",
        )
        emulator.wait_for(r": ready", 120)
        args = ["run", "--site", str(run_site), "--seed", str(seed), *run_args]
        if dashboard:
            args += ["--dashboard", f"127.0.0.1:{ports[9]}"]
        run = Proc(*args)
        url = ""
        if dashboard:
            url = run.wait_for(r"dashboard on (http://\S+)", 120).group(1)
        run.wait_for(r": ready", 120)
        yield LiveRun(url=url, log=log, run=run, emulator=emulator, proxy=proxy)
    finally:
        counters = run.stop() if run is not None else None
        emulator.stop()
        if on_stop is not None:
            on_stop(counters)
