"""End-to-end latency of the live loop: the last frame of a cycle to the setpoint on the wire.

``voltsense emulate`` runs in its own process (the DESL twin behind 7 PMUs at 10 frames/s,
PV1 on authenticated UDP, PV2 on SunSpec); the controller (:class:`voltsense.live.runner.
Runner`) runs here with a 1-s control period. For every cycle triggered by data, the runner
measures the time from the arrival of the frame that completed the second the cycle runs on
(the callback of the PDC client that delivered it) to the return of the actuator's ``send``,
when PV1's signed UDP datagram has been handed to the socket (PV2's Modbus write is issued
in the next event-loop step). That figure contains the alignment, the 1-s row (phasors to
|V|, P, Q), the estimator update, the forecast, the robust QP and the signing. Its peer is
the cycle's own computation time (``CycleRecord.cycle_ms``: estimator, forecast, margin,
solve) of the same cycles. ``python benchmarks/run_all.py live``.
"""

from __future__ import annotations

import asyncio
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

DURATION_S = 40.0
KEY = "6465736c2d6d6963726f677269642d6c6f6f706261636b2d64656d6f2d6b6579"
PMU_BUSES = ("B01", "B03", "B05", "B07", "B09", "B11", "B13")


def _free_ports(n: int) -> list[int]:
    socks, ports = [], []
    while len(ports) < n:
        tcp = socket.socket()
        tcp.bind(("127.0.0.1", 0))
        port = tcp.getsockname()[1]
        udp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            udp.bind(("127.0.0.1", port))
        except OSError:
            tcp.close()
            udp.close()
            continue
        socks += [tcp, udp]
        ports.append(port)
    for s in socks:
        s.close()
    return ports


def _site(tmp: Path) -> Path:
    ports = _free_ports(9)
    lines = [
        'scenario = "desl-2022-07-18"',
        "[set]",
        "control.period_s = 1",
        "control.window_s = 300",
        "control.deadline_s = 0.9",
        "time.start_s = 43200",
        "time.duration_s = 1800",
        "[control]",
        "v_min_pu = 0.96",
        "v_max_pu = 1.04",
        "period_s = 1",
        "window_s = 300",
        "deadline_s = 0.9",
        "[location]",
        "latitude = 46.518",
        "longitude = 6.565",
        "[log]",
        f'path = "{tmp / "bench.sqlite"}"',
        "[security]",
        f'key = "{KEY}"',
    ]
    # what each PMU streams (run needs no grid model); B14 rides on PMU-B07
    channels = {"B01": [], "B07": ["B14"], "B13": []}
    for bus, port in zip(PMU_BUSES, ports, strict=False):
        lines += ["[[pmu]]", f'bus = "{bus}"', f"port = {port}", f"idcode = {int(bus[1:])}"]
        current = channels.get(bus, [bus])
        voltage = [bus, *(b for b in current if b != bus)]
        lines += ["base_kv = 0.4", f"voltage_buses = {voltage!r}", f"current_buses = {current!r}"]
    lines += ["[[inverter]]", 'plant = "PV1"', 'bus = "B11"', 'protocol = "udp"']
    lines += [f"port = {ports[7]}", "s_kva = 21.0", "kwp = 20.0"]
    lines += ["[[inverter]]", 'plant = "PV2"', 'bus = "B09"', 'protocol = "sunspec"']
    lines += [f"port = {ports[8]}", "s_kva = 27.0", "kwp = 25.0", "q_control = true"]
    lines += ["pf_min = 0.85"]
    path = tmp / "site.toml"
    path.write_text("\n".join(lines) + "\n")
    return path


def _wait_ready(proc: subprocess.Popen[str], timeout: float) -> None:
    end = time.monotonic() + timeout
    assert proc.stderr is not None
    while time.monotonic() < end:
        line = proc.stderr.readline()
        if not line:
            raise RuntimeError(f"emulator ended early (exit {proc.poll()})")
        if ": ready" in line:
            return
    raise RuntimeError("emulator not ready in time")


def _stats(name: str, values: np.ndarray) -> str:
    return (
        f"{name:<46s} p50 {np.percentile(values, 50):7.2f} ms   "
        f"p99 {np.percentile(values, 99):7.2f} ms   max {values.max():7.2f} ms"
    )


def run() -> None:
    import dataclasses

    from voltsense.live.runner import Runner
    from voltsense.live.setup import live_setup
    from voltsense.live.site import load_site
    from voltsense.simulation.engine import prepare

    with tempfile.TemporaryDirectory() as name:
        tmp = Path(name)
        site_path = _site(tmp)
        emulator = subprocess.Popen(
            [sys.executable, "-m", "voltsense", "emulate", "--site", str(site_path)],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        try:
            site = load_site(site_path)
            prep = prepare(site.scenario, overrides=site.override_items)
            _wait_ready(emulator, 120.0)
            # the twin's seed (as simulate's), so that setpoints go out from the first cycle
            setup = live_setup(site)
            loop = dataclasses.replace(
                setup.loop,
                injection_buses=prep.injection_buses,
                q_buses=prep.q_buses,
                layout=prep.layout,
                seed_state=prep.seed_state,
                whitener_state=prep.whitener_state,
                decoupling=prep.decoupling,
            )
            seeded = dataclasses.replace(setup, loop=loop, seeded_from="the twin's previous day")
            runner = Runner(seeded, site)
            counters = asyncio.run(runner.run(duration_s=DURATION_S))
        finally:
            emulator.send_signal(signal.SIGTERM)
            try:
                emulator.communicate(timeout=20)
            except subprocess.TimeoutExpired:
                emulator.kill()
        latency = np.asarray(runner._latency_ms, dtype=float)
        cycle = np.asarray(runner._cycle_ms, dtype=float)
        data = np.isfinite(latency)
        latency, cycle = latency[data], cycle[data]
    if latency.size < 5:
        raise RuntimeError(f"only {latency.size} data-triggered cycles: {counters}")
    print(
        f"{latency.size} cycles triggered by data in {DURATION_S:.0f} s "
        f"(period 1 s, 7 PMUs x 10 frames/s, {counters['frames_received']} frames, "
        f"{counters['fallbacks']} fallbacks, {counters['setpoints_acked']} setpoints acked)"
    )
    print(_stats("last frame of the cycle -> setpoint on the wire", latency))
    print(_stats("peer: the cycle's own computation (cycle_ms)", cycle))
    overhead = latency - cycle
    print(_stats("difference (alignment, row, signing, I/O)", overhead))
    print(
        f"ratio end-to-end / computation: p50 {np.median(latency) / np.median(cycle):.2f}x, "
        f"p99 {np.percentile(latency, 99) / np.percentile(cycle, 99):.2f}x"
    )


if __name__ == "__main__":
    run()
