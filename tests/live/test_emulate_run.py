"""``voltsense emulate`` and ``voltsense run`` as a user runs them: two processes on loopback.

One emulator serves the module. PMU-B13 reaches ``run`` through a proxy that injects
garbage between frames and can go silent. The tests check the counters of both sides
against each other, garbage at every endpoint, the stale fallback, and ``kill -9`` of
``run`` followed by a restart that resumes from the checkpoint and appends.
"""

from __future__ import annotations

import asyncio
import random
import signal
import socket
import sqlite3
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from voltsense.live.log import RunLog

from .conftest import Proc, twin_recording
from .test_live_inprocess import site_text

pytestmark = [pytest.mark.live]

PERIOD = {
    "control.period_s": 5,
    "control.deadline_s": 4.0,
    "time.start_s": 43200,
    "time.duration_s": 1800,
}


class GarbageProxy:
    """TCP proxy for one PMU: forwards frames, injects garbage between them, can go mute."""

    def __init__(self, upstream_port: int) -> None:
        self.upstream_port = upstream_port
        self.port = 0
        self.frames = 0
        self.garbage_runs = 0
        self.dropped = 0
        self.mute = False
        self._rng = random.Random(7)
        self._loop = asyncio.new_event_loop()
        started = threading.Event()
        self._thread = threading.Thread(target=self._run, args=(started,), daemon=True)
        self._thread.start()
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
                    is_data = (frame[1] >> 4) & 0x7 == 0
                    if is_data and self.mute:
                        self.dropped += 1
                        continue
                    cw.write(frame)
                    if is_data:
                        self.frames += 1
                        if self.frames % 7 == 0:  # garbage between frames, 0xAA included
                            junk = bytes(
                                self._rng.randrange(256) for _ in range(self._rng.randint(3, 60))
                            )
                            cw.write(junk)
                            self.garbage_runs += 1
                await cw.drain()
            cw.close()

        await asyncio.gather(up(), down(), return_exceptions=True)


@pytest.fixture(scope="module")
def live(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, Any]]:
    tmp = tmp_path_factory.mktemp("live")
    from .test_live_inprocess import free_ports

    ports = free_ports(9)
    proxy = GarbageProxy(ports[6])  # PMU-B13
    emu_site = tmp / "emulate.toml"
    emu_site.write_text(site_text(ports, tmp / "unused.sqlite", PERIOD))
    emulator = Proc("emulate", "--site", str(emu_site), "--start", "12:05:00")
    # run has no twin: its estimator is seeded from a recording of the twin (issue 10)
    from voltsense.simulation.engine import prepare

    overrides = [f"{k}={v}" for k, v in PERIOD.items()]
    seed = twin_recording(prepare("desl-2022-07-18", overrides=overrides), tmp / "seed.pq")
    env = {"tmp": tmp, "ports": ports, "proxy": proxy, "emulator": emulator, "seed": seed}

    def run_site(name: str) -> Path:
        path = tmp / f"{name}.toml"
        path.write_text(
            site_text(ports, tmp / f"{name}.sqlite", PERIOD, pmu_ports={"B13": proxy.port})
        )
        return path

    env["run_site"] = run_site
    try:
        yield env
    finally:
        if emulator.p.poll() is None:
            emulator.p.send_signal(signal.SIGTERM)
            final = emulator.finish(30)
            assert final["frames_sent"] > 0
        emulator.kill()


def emulator_status(emulator: Proc) -> dict[str, Any]:
    n = len(emulator.json_lines())
    emulator.p.send_signal(signal.SIGUSR1)
    emulator.wait_for(lambda: len(emulator.json_lines()) > n, 10, "status line")
    return emulator.json_lines()[-1]


def committed_cycles(path: Path) -> int:
    if not path.exists():
        return 0
    try:
        with RunLog(path, readonly=True) as lg:
            return len(lg.cycles())
    except Exception:
        return 0


def send_garbage(ports: list[int]) -> int:
    """Random datagrams to PV1's UDP port, random bytes to a PMU and to PV2's Modbus port."""
    rng = random.Random(11)
    n = 25
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        for _ in range(n):
            s.sendto(
                bytes(rng.randrange(256) for _ in range(rng.randint(1, 200))),
                ("127.0.0.1", ports[7]),
            )
    for port in (ports[0], ports[8]):
        with socket.create_connection(("127.0.0.1", port), timeout=5) as c:
            c.sendall(bytes(rng.randrange(256) for _ in range(500)))
            time.sleep(0.2)
    return n


@pytest.mark.timeout(120)
def test_run_against_the_emulator_counters_garbage_and_silence(live: dict[str, Any]) -> None:
    site = live["run_site"]("run")
    emulator: Proc = live["emulator"]
    emulator.ready()
    # the emulator's counters before run connects: every frame run receives is counted after
    before = emulator_status(emulator)
    run = Proc(
        "run",
        "--site",
        str(site),
        "--seed",
        str(live["seed"]),
        "--duration",
        "32",
        "--stale-after",
        "3",
    )
    run.ready()
    n_garbage = send_garbage(live["ports"])
    log_path = live["tmp"] / "run.sqlite"
    run.wait_for(lambda: committed_cycles(log_path) >= 2, 40, "two cycles in the log")
    proxy: GarbageProxy = live["proxy"]
    proxy.mute = True  # PMU-B13 goes silent for 7 s: a stale fallback must follow
    time.sleep(7.0)
    proxy.mute = False
    counters = run.finish(60)
    after = emulator_status(emulator)

    # counters of both sides agree
    sent = after["frames_sent"] - before["frames_sent"]
    assert sent > 0
    assert 0 <= sent - proxy.dropped - counters["frames_received"] <= 3 * 7, (sent, counters)
    assert counters["frames_rejected"] >= 1  # the proxy's garbage, counted
    assert counters["cycles"] >= 5
    assert counters["callback_errors"] == counters["log_errors"] == 0
    assert counters["fallbacks"] >= 1
    assert counters["fallback_reasons"].get("stale", 0) >= 1
    assert counters["setpoints_sent"] >= counters["cycles"] - counters["fallbacks"]
    assert counters["stale_events"] >= 1
    assert counters["reports_duplicate"] == 0
    accepted = after["setpoints_accepted"] - before["setpoints_accepted"]
    assert accepted > 0
    assert accepted == counters["setpoints_acked"]
    # garbage at the emulator: counted, nothing crashed (it still answers SIGUSR1)
    assert after["setpoints_rejected"] - before["setpoints_rejected"] >= n_garbage
    assert after["rejected"].get("malformed", 0) >= n_garbage
    assert after["bytes_discarded"] + after["commands_rejected"] > 0
    assert emulator.p.poll() is None

    with RunLog(log_path, readonly=True) as lg:
        assert lg.integrity_check() == "ok"
        events = lg.events()
        cycles = lg.cycles()
        meas = lg.measurements()
    messages = " | ".join(events["message"])
    assert "PMU-B13 (IDCODE 13): stale" in messages
    assert "fell back (stale)" in messages
    assert len(cycles) == counters["cycles"]
    assert {d["reason"] for d in cycles["detail"]} >= {"", "stale"}
    assert len(meas) >= counters["rows"] - 2


@pytest.mark.timeout(120)
def test_kill_9_then_restart_resumes_and_appends(live: dict[str, Any]) -> None:
    site = live["run_site"]("kill")
    log_path = live["tmp"] / "kill.sqlite"
    first = Proc("run", "--site", str(site), "--seed", str(live["seed"]))
    live["emulator"].ready()
    try:
        first.ready()
        first.wait_for(lambda: committed_cycles(log_path) >= 1, 40, "a cycle in the log")
        time.sleep(0.6)  # kill in the middle of a period, between commits or inside one
    finally:
        first.p.send_signal(signal.SIGKILL)
        first.p.wait(10)
    assert first.p.returncode == -signal.SIGKILL

    con = sqlite3.connect(log_path)
    assert con.execute("pragma integrity_check").fetchone()[0] == "ok"
    con.close()
    with RunLog(log_path, readonly=True) as lg:
        cp = lg.checkpoint("loop")
        assert cp is not None
        cycles_before = lg.cycles()
        n_meas_before = len(lg.measurements())
        last_meas_before = lg.last_time("measurements")
    assert cp.state["loop"]["cycles"] == cycles_before["cycle"].max()
    # where each plant is, for log report (PV1 at B11 P only, PV2 at B09 four-quadrant)
    assert cp.state["plant_buses"] == ["B11", "B09"]
    assert cp.state["plant_q_control"] == [False, True]

    second = Proc("run", "--site", str(site), "--duration", "9")  # resumes: no --seed
    counters = second.finish(60)
    assert counters["resumed_from"] == cp.timestamp.isoformat()
    assert counters["cycles"] >= 1
    assert counters["cycles_total"] == cycles_before["cycle"].max() + counters["cycles"]

    with RunLog(log_path, readonly=True) as lg:
        assert lg.integrity_check() == "ok"
        cycles = lg.cycles()
        meas = lg.measurements()
        sessions = lg.sessions()
        events = lg.events()
    # appended: everything from before is still there, numbering continues
    assert len(cycles) == len(cycles_before) + counters["cycles"]
    assert cycles["cycle"].is_monotonic_increasing and cycles["cycle"].is_unique
    assert len(meas) > n_meas_before
    assert last_meas_before in meas.index
    assert len(sessions) == 2 and sessions["resumed_from"].iloc[1] == cp.timestamp
    assert events["message"].str.contains("resumed from the checkpoint").any()
