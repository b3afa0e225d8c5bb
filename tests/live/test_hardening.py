"""Issue 15: a hostile or broken PMU, PDC, disk or restart must never steer the controller.

Each test reproduces one attack of the issue on loopback (a tampering proxy in front of one
of the emulator's PMUs, idle sockets, a full disk, restarts) and checks that the attack is
rejected, counted and logged, and that control carries on. Emulator and runner share one
event loop; the emulator runs without sensor errors so that logged values can be compared
with the twin's true state.
"""

from __future__ import annotations

import asyncio
import dataclasses
import math
import time
from pathlib import Path
from typing import Any

import pandas as pd
import pytest

from voltsense.live.c37118 import (
    ConfigFrame,
    DataFrame,
    PhasorSample,
    Timestamp,
    encode_data,
)
from voltsense.live.log import RunLog
from voltsense.simulation.engine import Prepared, prepare

from .hostile import (
    FIRST_ANGLE,
    HARDENING_SET,
    TamperProxy,
    emulate_and_run,
    patch_float,
    two_sites,
)

pytestmark = [pytest.mark.live]

V_BASE = 400.0 / math.sqrt(3.0)


@pytest.fixture(scope="module")
def prep() -> Prepared:
    return prepare(
        "desl-2022-07-18", overrides=[f"{k}={str(v).lower()}" for k, v in HARDENING_SET.items()]
    )


def _events(path: Path) -> Any:
    with RunLog(path, readonly=True) as lg:
        return lg.events()


# -- defect 1: a PMU speaks for another PMU's IDCODE -----------------------------------------


@pytest.mark.timeout(120)
def test_a_pmu_cannot_deliver_another_pmus_idcode(prep: Prepared, tmp_path: Path) -> None:
    """The device on B13's port adds a block for IDCODE 11 (B11's voltage x1.10, stamped
    1 s ahead so that it comes first): its frames are rejected, B11 is unaffected."""
    emu_site, run_site, proxy_ports = two_sites(tmp_path, proxied=("B13",))
    b13 = emu_site.pmus[6]
    b11_cfg: list[Any] = []

    def forge_config(cfg: ConfigFrame) -> ConfigFrame:
        (block,) = cfg.pmus
        fake = dataclasses.replace(
            block,
            station_name="B11",
            idcode=11,
            phasors=(
                dataclasses.replace(block.phasors[0], name="V_B11"),
                dataclasses.replace(block.phasors[0], name="I_B11", kind="current"),
            ),
        )
        forged = ConfigFrame(cfg.idcode, (block, fake), cfg.time_base, cfg.data_rate, cfg.timestamp)
        b11_cfg[:] = [forged]
        return forged

    def forge_data(frame: DataFrame, raw: bytes, cfg: ConfigFrame) -> list[bytes]:
        (sample,) = frame.pmus
        fake = PhasorSample((sample.phasors[0] * 1.10, 10.0 + 0j), sample.freq_hz)
        ts = Timestamp(frame.timestamp.soc + 1, frame.timestamp.fracsec)  # ahead of B11
        return [encode_data(DataFrame(frame.idcode, ts, (sample, fake)), b11_cfg[0])]

    proxy = TamperProxy(
        b13.port, port=proxy_ports["B13"], on_config=forge_config, on_data=forge_data
    )
    counters, _, _ = asyncio.run(emulate_and_run(prep, emu_site, run_site, 9.0, proxies=(proxy,)))

    assert proxy.frames_tampered > 20
    assert counters["rejected"].get("foreign_idcode", 0) > 20
    assert counters["reports_duplicate"] == 0
    errors = _events(run_site.log_path)
    errors = errors[errors["severity"] == "error"]
    forged = [d for d in errors["data"] if d and d.get("reason") == "foreign_idcode"]
    assert forged and forged[0]["idcodes"] == [13, 11]
    with RunLog(run_site.log_path, readonly=True) as lg:
        meas = lg.measurements()
    vm = meas["vm_pu.B11"].dropna()
    assert len(vm) >= 5
    # the twin's B11 voltage is about 1.04-1.05 pu at noon; x1.10 would be > 1.14
    assert vm.max() < 1.07


# -- defect 2: one frame kills a PMU stream for the whole session ----------------------------


def _cycles(path: Path) -> Any:
    with RunLog(path, readonly=True) as lg:
        return lg.cycles()


@pytest.mark.timeout(120)
def test_an_infinite_angle_costs_one_frame_not_the_stream(prep: Prepared, tmp_path: Path) -> None:
    """One data frame of B13 with angle +inf: one counted rejection, the stream goes on, no
    cycle falls back as stale after it."""
    emu_site, run_site, proxy_ports = two_sites(tmp_path, proxied=("B13",))
    attacked: list[int] = []

    def poison(frame: DataFrame, raw: bytes, cfg: ConfigFrame) -> list[bytes]:
        if not attacked and frame.timestamp.soc % 2 == 0 and frame.timestamp.fracsec == 500_000:
            attacked.append(frame.timestamp.soc)
            return [patch_float(raw, FIRST_ANGLE, math.inf)]
        return [raw]

    proxy = TamperProxy(emu_site.pmus[6].port, port=proxy_ports["B13"], on_data=poison)
    counters, _, _ = asyncio.run(emulate_and_run(prep, emu_site, run_site, 10.0, proxies=(proxy,)))

    assert len(attacked) == 1
    assert counters["frames_rejected"] == 1
    assert counters["rejected"] == {"bad_field": 1}
    assert counters["pdc_task_restarts"] == 0
    assert counters["log_errors"] == counters["callback_errors"] == 0
    cycles = _cycles(run_site.log_path)
    after = cycles[cycles["timestamp"] > pd.Timestamp(attacked[0], unit="s", tz="UTC")]
    assert len(after) >= 3
    reasons = [d["reason"] for d in after["detail"]]
    assert "stale" not in reasons, reasons


# -- defect 6: 16 idle TCP connections per PMU port lock the controller out ----------------


def _sample(_: pd.Timestamp) -> PhasorSample:
    return PhasorSample((V_BASE + 0j,), 50.0)


@pytest.mark.timeout(60)
def test_sixteen_idle_sockets_do_not_lock_the_pdc_out() -> None:
    """16 idle connections on a PMU port: the PDC client still gets its frames at once
    (idle clients that never sent a command are evicted), and a client that sends no
    command is closed after the handshake timeout; every one is counted."""
    from voltsense.live.pdc_client import PdcClient
    from voltsense.live.pmu_server import PmuServer

    async def scenario() -> tuple[Any, Any, int]:
        server = PmuServer(idcode=1, station_name="B01", voltage_channels=["V_B01"], source=_sample)
        async with server:
            idle = [await asyncio.open_connection("127.0.0.1", server.port) for _ in range(16)]
            await asyncio.sleep(0.3)
            frames: list[DataFrame] = []
            client = PdcClient(
                host="127.0.0.1",
                port=server.port,
                idcode=1,
                on_frame=lambda f, c: frames.append(f),
                backoff_initial_s=0.1,
                backoff_max_s=0.5,
            )
            async with client:
                loop = asyncio.get_running_loop()
                end = loop.time() + 3.0
                while len(frames) < 10 and loop.time() < end:
                    await asyncio.sleep(0.05)
            for _, w in idle:
                w.close()
            return client.counters, server.counters, len(frames)

    pdc, srv, n_frames = asyncio.run(asyncio.wait_for(scenario(), 30))
    assert n_frames >= 10
    assert pdc.connections_refused == 0 and pdc.reconnects == 0
    # the per-host limit (8) evicted the 8 oldest idle sockets, the client one more
    assert srv.clients_evicted == 9
    assert srv.clients_refused == 0


@pytest.mark.timeout(60)
def test_a_client_that_never_sends_a_command_is_closed_after_the_handshake_timeout() -> None:
    from voltsense.live.pmu_server import PmuServer

    async def scenario() -> tuple[Any, bytes]:
        server = PmuServer(
            idcode=1,
            station_name="B01",
            voltage_channels=["V_B01"],
            source=_sample,
            handshake_timeout_s=0.5,
        )
        async with server:
            reader, writer = await asyncio.open_connection("127.0.0.1", server.port)
            writer.write(b"\x00" * 40)  # garbage is no command
            data = await asyncio.wait_for(reader.read(100), 5.0)  # b"": closed by the PMU
            writer.close()
            return server.counters, data

    counters, data = asyncio.run(asyncio.wait_for(scenario(), 30))
    assert data == b""
    assert counters.clients_timed_out == 1
    assert counters.bytes_discarded == 40


# -- defect 5: restarts move the UDP sequence ahead, a new log then locks the sender out ---

KEY_BYTES = bytes.fromhex("6465736c2d6d6963726f677269642d6c6f6f706261636b2d64656d6f2d6b6579")


async def _deliver(receiver_addr: tuple[str, int], **sender: Any) -> list[Any]:
    from voltsense.actuation.base import Setpoint
    from voltsense.actuation.udp import UdpSetpointSender

    tx = UdpSetpointSender(
        {"PV1": receiver_addr}, key=KEY_BYTES, timeout_s=0.2, retries=2, validity_s=30.0, **sender
    )
    await tx.start()
    try:
        out = []
        for p_kw in (10.0, 9.0):
            out += await tx.send_and_wait([Setpoint("PV1", p_kw)])
        return [*out, tx.counters]
    finally:
        await tx.close()


@pytest.mark.timeout(60)
def test_three_restarts_then_a_fresh_sequence_file_are_accepted(tmp_path: Path) -> None:
    """Three restarts on the same state file, then a fresh one (a new log path, as the
    checkpoint-mismatch error suggests): every setpoint is acknowledged."""
    from voltsense.actuation.udp import SequenceCounter, SetpointReceiver

    async def scenario() -> tuple[list[Any], dict[str, int]]:
        got: list[Any] = []
        rx = SetpointReceiver(key=KEY_BYTES, plants={"PV1"}, on_setpoint=got.append)
        addr = await rx.start()
        results = []
        try:
            for _ in range(3):
                await asyncio.sleep(0.3)  # a restart takes longer than the 0.25-s reserve
                seq = SequenceCounter(tmp_path / "run.sqlite.seq")
                results += await _deliver(addr, sequence=seq)
            # restarts do not push the stored mark ahead of the clock
            lead_s = (SequenceCounter(tmp_path / "run.sqlite.seq").last - time.time_ns()) / 1e9
            results.append({"lead_s": lead_s})
            seq = SequenceCounter(tmp_path / "fresh.sqlite.seq")
            results += await _deliver(addr, sequence=seq)
        finally:
            await rx.close()
        return results, rx.counters

    results, rx = asyncio.run(asyncio.wait_for(scenario(), 40))
    deliveries = [r for r in results if not isinstance(r, dict)]
    assert [d.status for d in deliveries] == ["acked"] * 8
    assert rx["setpoints_accepted"] == 8
    (lead,) = [r["lead_s"] for r in results if isinstance(r, dict) and "lead_s" in r]
    assert lead < 0.3
    # restarted within milliseconds, the fresh sender may be behind the last accepted
    # number by the 0.25-s reserve: one signed NACK, one resynchronisation, no timeout
    assert rx["rejected_replayed"] <= 1


@pytest.mark.timeout(60)
def test_a_replay_refusal_is_a_signed_nack_and_the_sender_resynchronises() -> None:
    """A receiver that accepted a number 0.8 s ahead (a sender with a fast clock, within
    max_future_s) refuses the next sender's numbers as replayed: it says so in a signed
    NACK with its last number, the sender jumps past it and is acknowledged; a sender 10 s
    behind is told ``stale`` and fails at once instead of timing out."""
    from voltsense.actuation.udp import SetpointReceiver

    async def scenario() -> tuple[list[Any], list[Any], dict[str, int]]:
        rx = SetpointReceiver(key=KEY_BYTES, plants={"PV1"}, on_setpoint=lambda sp: None)
        addr = await rx.start()
        try:
            await _deliver(addr, clock=lambda: time.time_ns() + 800_000_000)
            fine = await _deliver(addr)
            late = await _deliver(addr, clock=lambda: time.time_ns() - 10_000_000_000)
        finally:
            await rx.close()
        return fine, late, rx.counters

    fine, late, rx = asyncio.run(asyncio.wait_for(scenario(), 40))
    *deliveries, counters = fine
    assert [d.status for d in deliveries] == ["acked", "acked"]
    assert counters["nacked_replayed"] >= 1 and counters["resyncs"] >= 1
    *deliveries, counters = late
    assert [d.status for d in deliveries] == ["failed", "failed"]
    assert all(d.attempts == 1 and "stale" in (d.error or "") for d in deliveries)
    assert counters["nacked_stale"] == 2 and counters["timeouts"] == 0
    assert rx["nacks_sent"] >= 3


# -- defect 4: a full disk made the log unrecoverable and broke actuation ------------------


@pytest.mark.timeout(180)
def test_a_full_disk_does_not_stop_control_and_the_log_recovers(tmp_path: Path) -> None:
    """The log (and the UDP sequence file) on a 1-MB tmpfs that fills up at the start and
    for 7 s (so that the first rows and their channel names are in failed commits): setpoints
    keep being sent and acknowledged, commit failures are counted, and once space returns
    the log is written again (an event says so) and is sound."""
    import json
    import shutil
    import subprocess
    import sys

    if shutil.which("unshare") is None or shutil.which("mount") is None:
        pytest.skip("needs unshare(1) and mount(8) for a private tmpfs")
    disk = tmp_path / "disk"
    disk.mkdir()
    root = Path(__file__).resolve().parents[2]
    script = Path(__file__).with_name("disk_full_child.py")
    probe = subprocess.run(
        ["unshare", "-rm", "sh", "-c", f"mount -t tmpfs -o size=1m tmpfs {disk}"],
        capture_output=True,
    )
    if probe.returncode != 0:
        pytest.skip(f"cannot mount a private tmpfs: {probe.stderr.decode()[-200:]}")
    cmd = (
        f"mount -t tmpfs -o size=1m tmpfs {disk} && "
        f"exec {sys.executable} {script} {root} {disk} {tmp_path}"
    )
    proc = subprocess.run(
        ["unshare", "-rm", "sh", "-c", cmd], capture_output=True, text=True, timeout=150
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    result = json.loads(proc.stdout.strip().splitlines()[-1])
    counters, marks, lg = result["counters"], result["marks"], result["log"]
    # while the disk was full: commits failed (counted), setpoints still went out and were
    # acknowledged by the twin's inverters
    assert marks["log_errors_at_free"] > 0
    assert marks["accepted_at_free"] - marks["accepted_at_full"] >= 4
    # after: the log is written again, sound, with the cycles after the space came back
    assert lg["integrity"] == "ok"
    assert lg["cycles_after_free"] >= 2
    assert lg["last_measurement"] > marks["free_at"] + 2
    assert lg["recovered_events"] >= 1
    assert counters["send_failures"] == 0


# -- defect 3: no plausibility bounds ---------------------------------------------------------


def _scale_b13(factor: float, start_after_s: float, seconds: float, hits: list[int]) -> Any:
    """A data hook that multiplies B13's voltage by ``factor`` for ``seconds``, starting
    ``start_after_s`` after the first frame."""
    first: list[int] = []

    def hook(frame: DataFrame, raw: bytes, cfg: ConfigFrame) -> list[bytes]:
        soc = frame.timestamp.soc
        if not first:
            first.append(soc)
        if first[0] + start_after_s <= soc < first[0] + start_after_s + seconds:
            hits.append(soc)
            (sample,) = frame.pmus
            bad = PhasorSample(
                tuple(z * factor for z in sample.phasors),
                sample.freq_hz,
                sample.rocof_hz_per_s,
                sample.analogs,
                sample.digitals,
                sample.stat,
            )
            return [encode_data(DataFrame(frame.idcode, frame.timestamp, (bad,)), cfg)]
        return [raw]

    return hook


@pytest.mark.timeout(150)
@pytest.mark.parametrize(("factor", "seconds"), [(1e30, 6.0), (10.0, 2.0)])
def test_absurd_voltages_are_rejected_and_do_not_reach_the_estimator(
    prep: Prepared, tmp_path: Path, factor: float, seconds: float
) -> None:
    """|V| x1e30 at B13 for 6 s (and x10 for 2 s): rejected as implausible before the
    window; the estimates stay put and no cycle fails after it."""
    emu_site, run_site, proxy_ports = two_sites(tmp_path, proxied=("B13",))
    hits: list[int] = []
    proxy = TamperProxy(
        emu_site.pmus[6].port,
        port=proxy_ports["B13"],
        on_data=_scale_b13(factor, 5.0, seconds, hits),
    )
    counters, _, _ = asyncio.run(emulate_and_run(prep, emu_site, run_site, 20.0, proxies=(proxy,)))

    # the emulator skips frames it is late for (10 per second when idle): under CPU load
    # fewer fall in the window, and every one that does must be rejected
    assert len(hits) >= 5 * seconds
    assert counters["rejected"].get("implausible", 0) == len(hits)
    assert "solver_failed" not in counters["fallback_reasons"]
    assert counters["checkpoints_refused"] == 0
    assert counters["log_errors"] == counters["callback_errors"] == 0
    with RunLog(run_site.log_path, readonly=True) as lg:
        est = lg.estimates()
        cycles = lg.cycles()
        meas = lg.measurements()
        events = lg.events(min_severity="error")
    attack = pd.Timestamp(hits[0], unit="s", tz="UTC")
    after = cycles[cycles["timestamp"] > attack]
    assert len(after) >= 4
    # without B13 the rows are incomplete: stale fallbacks while it lasts, nothing else
    assert {d["reason"] for d in after["detail"]} <= {"", "stale"}
    over = cycles[cycles["timestamp"] > pd.Timestamp(hits[-1] + 4, unit="s", tz="UTC")]
    assert len(over) >= 2 and {d["reason"] for d in over["detail"]} == {""}
    # the estimates and half-widths after the attack are those of a grid, not of 1e30 V
    late = est[est["timestamp"] > attack]
    assert late["coef"].abs().max() < 0.01
    assert late["half_width"].abs().max() < 0.01
    assert meas["vm_pu.B13"].max() < 1.2
    assert events["message"].str.contains("implausible").any()


# -- also: SunSpec coil writes, writes outside the map ----------------------------------------


@pytest.mark.timeout(60)
def test_sunspec_refuses_coil_functions_and_counts_requests_outside_the_map() -> None:
    """``write_coil(40187, True)`` used to set WMaxLimPct to 0.01 %; now refused
    (ILLEGAL_FUNCTION) and counted, like writes and reads outside the map; a broadcast
    (unit 0) used to get a reply: now it gets none and is not applied."""
    from pymodbus.client import AsyncModbusTcpClient

    from voltsense.actuation.sunspec import InverterRating, SunSpecServer

    async def scenario() -> tuple[dict[str, int], list[Any], list[bool]]:
        got: list[Any] = []
        server = SunSpecServer(
            plant="PV2",
            rating=InverterRating(s_kva=27.0, pf_min=0.85, q_capable=True),
            on_setpoint=got.append,
        )
        host, port = await server.start("127.0.0.1", 0)
        client = AsyncModbusTcpClient(host, port=port, timeout=2)
        await client.connect()
        errors = []
        try:
            for call in (
                client.write_coil(40187, True, device_id=1),
                client.write_coils(40180, [True] * 8, device_id=1),
                client.read_coils(40000, count=8, device_id=1),
                client.write_register(1000, 7, device_id=1),
                client.read_holding_registers(60000, count=4, device_id=1),
            ):
                response = await call
                errors.append(response.isError())
            good = await client.read_holding_registers(40000, count=2, device_id=1)
            errors.append(good.isError())
            # a broadcast (unit 0) must get no reply at all, and not be applied
            silent = await client.write_register(40187, 1, device_id=0, no_response_expected=True)
            errors.append(silent is None)
            after = await client.read_holding_registers(40000, count=2, device_id=1)
            errors.append(after.isError())
        finally:
            client.close()
            await server.close()
        return server.counters, got, errors

    counters, got, errors = asyncio.run(asyncio.wait_for(scenario(), 30))
    assert errors == [True, True, True, True, True, False, True, False]
    assert got == []  # nothing applied
    assert counters["rejected_coil_function"] == 3
    assert counters["rejected_outside_map"] == 2
    assert counters["rejected_wrong_unit"] == 1 and counters["broadcasts_unanswered"] == 1


def test_every_site_rate_gets_a_pmu_configuration_the_emulator_can_serve() -> None:
    """Site files accepted 120 frames/s that emulate refused ("time_base 1000000 is not
    a multiple of data_rate 120"); every rate of the site file now gets a time base."""
    from voltsense.live.emulator import time_base_for
    from voltsense.live.pmu_server import pmu_config
    from voltsense.live.site import PMU_RATES

    for rate in PMU_RATES:
        cfg = pmu_config(
            idcode=1,
            station_name="B01",
            voltage_channels=["V_B01"],
            data_rate=rate,
            time_base=time_base_for(rate),
        )
        assert cfg.time_base % rate == 0


@pytest.mark.timeout(60)
def test_reports_far_in_the_future_reach_the_counters(prep: Prepared, tmp_path: Path) -> None:
    """20 reports of B13 stamped SOC + 1e6 s: the aligner drops them (``out_of_window``),
    and now the run's counters and events say so."""
    emu_site, run_site, proxy_ports = two_sites(tmp_path, proxied=("B13",))
    shifted: list[int] = []

    def future(frame: DataFrame, raw: bytes, cfg: ConfigFrame) -> list[bytes]:
        if len(shifted) >= 20:
            return [raw]
        shifted.append(frame.timestamp.soc)
        ts = Timestamp(frame.timestamp.soc + 1_000_000, frame.timestamp.fracsec)
        return [encode_data(DataFrame(frame.idcode, ts, frame.pmus), cfg)]

    proxy = TamperProxy(emu_site.pmus[6].port, port=proxy_ports["B13"], on_data=future)
    counters, _, _ = asyncio.run(emulate_and_run(prep, emu_site, run_site, 5.0, proxies=(proxy,)))
    assert len(shifted) == 20
    assert counters["reports_out_of_window"] == 20
    events = _events(run_site.log_path)
    assert events["message"].str.contains("outside the time window").any()


def test_a_failed_setpoint_leaves_the_last_one_taken_in_force(tmp_path) -> None:
    """A setpoint that never reached its inverter must not become the loop's setpoint in
    force: the next decision of a plant on a shared bus starts from it (docs/control.md,
    "The plant's own output"). The last one the inverter took stays, or no cap once that
    one expired; a failure of an older setpoint after a newer one was sent changes nothing."""
    from voltsense.actuation.base import Delivery, Setpoint
    from voltsense.live.runner import Runner

    from .conftest import setup_with_twin_seed
    from .test_live_inprocess import WINDOW, make_site, prepared

    site = make_site(tmp_path, WINDOW)
    now = [1_797_552_000.0]
    runner = Runner(
        setup_with_twin_seed(prepared(site), site), site, clock=lambda: int(now[0] * 1e9)
    )
    loop = runner.loop
    j = runner._plant_names.index("PV2")
    no_cap = float(loop.setpoint_p_kw[j])

    def send(p_kw: float, q_kvar: float, valid_s: float = 90.0) -> Setpoint:
        sp = Setpoint("PV2", p_kw, q_kvar, valid_until=now[0] + valid_s)
        loop.setpoint_p_kw[j], loop.setpoint_q_kvar[j] = p_kw, q_kvar  # what a cycle does
        runner._newest_sent[sp.plant] = id(sp)
        return sp

    # nothing taken yet: a failure means the inverter runs uncapped at q = 0
    first = send(12.0, -3.0)
    runner._on_delivery(Delivery(first, "failed", 3, error="timeout"))
    assert (loop.setpoint_p_kw[j], loop.setpoint_q_kvar[j]) == (no_cap, 0.0)
    taken = send(12.0, -3.0)
    runner._on_delivery(Delivery(taken, "acked", 1, rtt_s=0.01))
    lost = send(20.0, 0.0)
    runner._on_delivery(Delivery(lost, "failed", 3, error="timeout"))
    assert (loop.setpoint_p_kw[j], loop.setpoint_q_kvar[j]) == (12.0, -3.0)
    # an older setpoint failing after a newer one went out leaves the newer one
    newer = send(15.0, -1.0)
    runner._on_delivery(Delivery(lost, "failed", 3, error="timeout"))
    assert (loop.setpoint_p_kw[j], loop.setpoint_q_kvar[j]) == (15.0, -1.0)
    # the last one taken has expired by the time the newest fails: no cap
    now[0] += 120.0
    runner._on_delivery(Delivery(newer, "failed", 3, error="timeout"))
    assert (loop.setpoint_p_kw[j], loop.setpoint_q_kvar[j]) == (no_cap, 0.0)
