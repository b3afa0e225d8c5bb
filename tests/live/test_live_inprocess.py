"""Emulator and runner in one process on loopback: the measurement chain checked end to end.

Without sensor errors the runner must recover the twin's true state from the C37.118
phasors (|V| in pu, P + jQ = 3 V conj(I)) to float32 precision, and the setpoints it sends
over UDP and SunSpec must be the caps the twin applies. Also the channel layout, the twin
clock and the option checks.
"""

from __future__ import annotations

import asyncio
import logging
import re
import socket
import sqlite3
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import tomli_w

from voltsense.errors import ConfigError
from voltsense.live.clock import TwinClock, parse_time_of_day
from voltsense.live.emulator import Emulator, TwinState, stream_layouts
from voltsense.live.log import RunLog
from voltsense.live.runner import Runner
from voltsense.live.site import SiteConfig, load_site
from voltsense.simulation.engine import Prepared, prepare

from .conftest import DESL_MODEL_TABLES, plant_lines, pmu_channel_lines, setup_with_twin_seed

KEY = "6465736c2d6d6963726f677269642d6c6f6f706261636b2d64656d6f2d6b6579"
PMU_BUSES = ("B01", "B03", "B05", "B07", "B09", "B11", "B13")
#: A short window around noon keeps preparation fast.
WINDOW = {"time.start_s": 43200, "time.duration_s": 1800}


def free_ports(n: int) -> list[int]:
    """``n`` distinct free ports (TCP and UDP) on 127.0.0.1."""
    socks: list[socket.socket] = []
    ports: list[int] = []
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


def site_text(
    ports: Sequence[int],
    log_path: Path,
    overrides: Mapping[str, Any],
    *,
    pmu_ports: Mapping[str, int] | None = None,
) -> str:
    """A DESL loopback site: 7 PMUs on ``ports[0:7]``, PV1 (UDP) on ``ports[7]``, PV2
    (SunSpec) on ``ports[8]``; ``pmu_ports`` replaces the port of some PMU buses. With
    the model-less keys ``run`` needs (channels, base voltages, plants, [control],
    [location]) and the scenario ``emulate`` needs."""
    lines = ['scenario = "desl-2022-07-18"', "", DESL_MODEL_TABLES, "[set]"]
    for key, value in overrides.items():
        lines.append(f"{key} = {tomli_w.dumps({'v': value}).split('=', 1)[1].strip()}")
    lines += [
        "",
        "[log]",
        f'path = "{log_path}"',
        "",
        "[security]",
        f'key = "{KEY}"',
        "",
        "[actuation]",
        "timeout_s = 0.5",
        "retries = 2",
        "validity_s = 60.0",
        "",
    ]
    for bus, port in zip(PMU_BUSES, ports[:7], strict=True):
        port = (pmu_ports or {}).get(bus, port)
        lines += ["[[pmu]]", f'bus = "{bus}"', f"port = {port}", f"idcode = {int(bus[1:])}"]
        lines += [*pmu_channel_lines(bus), ""]
    lines += [
        "[[inverter]]",
        'plant = "PV1"',
        'bus = "B11"',
        'protocol = "udp"',
        f"port = {ports[7]}",
        *plant_lines("PV1"),
        "",
        "[[inverter]]",
        'plant = "PV2"',
        'bus = "B09"',
        'protocol = "sunspec"',
        f"port = {ports[8]}",
        *plant_lines("PV2"),
        "",
    ]
    return "\n".join(lines)


def make_site(tmp: Path, overrides: Mapping[str, Any]) -> SiteConfig:
    path = tmp / "site.toml"
    path.write_text(site_text(free_ports(9), tmp / "run.sqlite", overrides))
    return load_site(path)


def prepared(site: SiteConfig) -> Prepared:
    return prepare(site.scenario, overrides=site.override_items)


# -- pure pieces --------------------------------------------------------------------------


def test_parse_time_of_day() -> None:
    assert parse_time_of_day("12:00:00") == 43200
    assert parse_time_of_day("7:05") == 7 * 3600 + 300
    assert parse_time_of_day("86399") == 86399
    for bad in ("24:00", "12:60", "noon", "-5", "86400", "1:2:3:4"):
        with pytest.raises(ConfigError, match="not a time of day"):
            parse_time_of_day(bad)


def test_twin_clock_maps_wall_seconds_to_the_window_and_wraps() -> None:
    clock = TwinClock.starting_at(
        43200 + 10, anchor_soc=1000, window_start_s=43200, n_steps=60, speed=1.0
    )
    assert clock.position(1000) == 10
    assert clock.position(1049) == 59
    assert clock.position(1050) == 0  # the window repeats
    assert clock.second_of_day(1001) == 43211
    fast = TwinClock(anchor_soc=0, start_position=0, n_steps=100, speed=3.0)
    assert [fast.position(s) for s in range(4)] == [0, 3, 6, 9]
    slow = TwinClock(anchor_soc=0, start_position=0, n_steps=100, speed=0.5)
    assert [slow.position(s) for s in range(4)] == [0, 0, 1, 1]
    with pytest.raises(ConfigError, match="outside the scenario's window"):
        TwinClock.starting_at(3600, anchor_soc=0, window_start_s=43200, n_steps=60)
    with pytest.raises(ConfigError, match="speed"):
        TwinClock(anchor_soc=0, start_position=0, n_steps=10, speed=0.0)


def test_stream_layouts_put_the_pmu_less_injection_on_the_nearest_pmu(tmp_path: Path) -> None:
    site = make_site(tmp_path, WINDOW)
    prep = prepared(site)
    layouts = stream_layouts(site, network=prep.network, injection_buses=prep.injection_buses)
    by_bus = {lay.bus: lay for lay in layouts}
    # B14 hangs off B07 (one line): its V and I ride on PMU-B07
    assert by_bus["B07"].voltage_channels == ("V_B07", "V_B14")
    assert by_bus["B07"].current_channels == ("I_B14",)
    assert by_bus["B03"].current_channels == ("I_B03",)
    assert by_bus["B13"].current_channels == ()  # not an injection bus
    assert by_bus["B01"].analogs == ("GHI", "TEMP_AIR", "TWIN_S")
    assert all(not lay.analogs for lay in layouts[1:])
    carried = sorted(b for lay in layouts for b in lay.current_buses)
    assert carried == sorted(prep.injection_buses)


def test_runner_rejects_bad_options(tmp_path: Path) -> None:
    site = make_site(tmp_path, WINDOW)
    prep = prepared(site)
    with pytest.raises(ConfigError, match="controller"):
        Runner(setup_with_twin_seed(prep, site), site, controller="oracle")  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="stale_after_s"):
        Runner(setup_with_twin_seed(prep, site), site, stale_after_s=0)
    with pytest.raises(TypeError):
        Runner(setup_with_twin_seed(prep, site), site, period=3)  # type: ignore[call-arg]
    with pytest.raises(ConfigError, match="outside the scenario's window"):
        Emulator(prep, site, start_s=3600)


# -- emulator and runner together ---------------------------------------------------------


async def _together(
    prep: Prepared, site: SiteConfig, seconds: float
) -> tuple[dict[str, Any], dict[str, Any], dict[int, TwinState], Emulator]:
    emulator = Emulator(prep, site, start_s=43200 + 60)
    states: dict[int, TwinState] = {}
    solve = emulator.state

    def recording(soc: int) -> TwinState:
        st = solve(soc)
        states[soc] = st
        return st

    emulator.state = recording  # type: ignore[method-assign]
    async with emulator:
        runner = Runner(
            setup_with_twin_seed(prep, site), site, stale_after_s=3.0, sun_clock=emulator.sun_time
        )
        counters = await runner.run(duration_s=seconds)
        await asyncio.sleep(0.3)
        return counters, emulator.counters, states, emulator


@pytest.mark.live
@pytest.mark.timeout(90)
def test_runner_recovers_the_twin_state_and_the_twin_applies_the_setpoints(
    tmp_path: Path,
) -> None:
    site = make_site(
        tmp_path,
        {**WINDOW, "control.period_s": 2, "control.deadline_s": 1.0, "measurement.errors": False},
    )
    prep = prepared(site)
    counters, emu, states, emulator = asyncio.run(_together(prep, site, 7.5))

    assert counters["cycles"] >= 3
    assert counters["callback_errors"] == counters["log_errors"] == 0
    assert counters["frames_rejected"] == 0
    # the emulator sent what the runner received (a frame or two per PMU in flight at most)
    assert 0 <= emu["frames_sent"] - counters["frames_received"] <= 2 * len(site.pmus)
    assert counters["reports_late"] == counters["reports_duplicate"] == 0
    assert counters["setpoints_sent"] >= 2 * (counters["cycles"] - counters["fallbacks"])
    assert emu["setpoints_accepted"] == counters["setpoints_acked"] > 0
    assert emu["setpoints_rejected"] == 0
    # the loop's own totals reach the summary: probes drawn, pairs left out for a tap
    assert 0 <= counters["probes"] <= len(site.inverters) * counters["cycles_total"]
    assert 0 <= counters["slack_step_pairs_dropped"] <= counters["rows"]

    with RunLog(site.log_path, readonly=True) as lg:
        assert lg.integrity_check() == "ok"
        meas = lg.measurements()
        setpoints = lg.setpoints()
        cycles = lg.cycles()
    assert len(meas) >= 5
    net = prep.network
    compared = 0
    for ts, row in meas.iterrows():
        st = states.get(int(ts.timestamp()))
        if st is None or row.isna().any():
            continue
        compared += 1
        vm_true = st.vm_pu[net.index(list(prep.pmu_buses))]
        vm_meas = row[[f"vm_pu.{b}" for b in prep.pmu_buses]].to_numpy(float)
        np.testing.assert_allclose(vm_meas, vm_true, rtol=2e-7)
        inj = net.index(list(prep.injection_buses))
        p_meas = row[[f"p_kw.{b}" for b in prep.injection_buses]].to_numpy(float)
        q_meas = row[[f"q_kvar.{b}" for b in prep.injection_buses]].to_numpy(float)
        # float32 phasors: ~1e-7 relative of |S|
        scale = np.abs(st.p_kw[inj] + 1j * st.q_kvar[inj]) + 1.0
        np.testing.assert_allclose(p_meas, st.p_kw[inj], atol=1e-5 * scale.max())
        np.testing.assert_allclose(q_meas, st.q_kvar[inj], atol=1e-5 * scale.max())
        assert "twin_s" not in row  # run never reads the emulator's twin-time channel
        assert row["ghi"] == pytest.approx(prep.inputs.day.ghi[st.position], rel=1e-6)
    assert compared >= 4

    # the last setpoints reached the twin (SunSpec resolution: 0.01 % of WMax = 2.7 W)
    last = setpoints[setpoints["timestamp"] == setpoints["timestamp"].max()]
    assert set(last["status"]) == {"acked"}
    caps = emulator.actuator.setpoints()
    for j, plant in enumerate(emulator.actuator.plants):
        sent = last[last["plant"] == plant].iloc[0]
        assert caps.p_kw[j] == pytest.approx(sent["p_kw"], abs=0.003)
        assert caps.q_kvar[j] == pytest.approx(sent["q_kvar"], abs=0.003)
    assert (cycles["cycle"].diff().dropna() == 1).all()


def test_resume_refuses_a_checkpoint_of_another_layout(tmp_path: Path) -> None:
    site = make_site(tmp_path, WINDOW)
    prep = prepared(site)
    runner = Runner(setup_with_twin_seed(prep, site), site)
    with RunLog(site.log_path) as lg:
        lg.set_checkpoint(
            "loop",
            {"loop": runner.loop.state(), "features": ["p_kw.B99"], "outputs": [], "plants": []},
            timestamp=1.0e9,
        )
        lg.commit()
    with pytest.raises(ConfigError, match="checkpoint features"):
        asyncio.run(Runner(setup_with_twin_seed(prep, site), site).run(duration_s=0.1))
    con = sqlite3.connect(site.log_path)
    assert con.execute("pragma integrity_check").fetchone()[0] == "ok"
    con.close()


def _pyc37_frames(port: int, n_frames: int) -> tuple[Any, list[Any]]:
    pdc_mod = pytest.importorskip("pyc37.pdc")
    pdc = pdc_mod.Pdc(pdc_id=42, pmu_ip="127.0.0.1", pmu_port=port)
    pdc.logger.setLevel(logging.WARNING)
    pdc.run()
    assert pdc.pmu_socket is not None
    pdc.pmu_socket.settimeout(5.0)
    try:
        cfg = pdc.get_config("cfg2")
        pdc.start()
        frames: list[Any] = []
        for _ in range(n_frames * 3):
            frame = pdc.get()  # pyc37 drops reads that hold more than one frame
            if frame is not None:
                frames.append(frame)
            if len(frames) >= n_frames:
                break
        pdc.stop()
    finally:
        pdc.quit()
    return cfg, frames


@pytest.mark.live
@pytest.mark.timeout(60)
def test_pyc37_reads_the_emulators_pmus(tmp_path: Path) -> None:
    """An independent PDC (pyc37) reads the weather PMU (analogs) and PMU-B07 (three
    phasors, two measurement points) of the emulator."""
    pytest.importorskip("pyc37")
    site = make_site(tmp_path, {**WINDOW, "measurement.errors": False})
    prep = prepared(site)
    ports = {m.bus: m.port for m in site.pmus}

    async def scenario() -> dict[str, tuple[Any, list[Any]]]:
        async with Emulator(prep, site, start_s=43200 + 30) as emulator:
            out = {}
            for bus in ("B01", "B07"):
                out[bus] = await asyncio.to_thread(_pyc37_frames, ports[bus], 5)
            out["state"] = (emulator.state(time.time_ns() // 10**9), [])
            return out

    got = asyncio.run(asyncio.wait_for(scenario(), 40))
    cfg, frames = got["B01"]
    assert [n.strip() for n in cfg.get_channel_names()] == ["V_B01", "GHI", "TEMP_AIR", "TWIN_S"]
    assert cfg.get_analog_num() == 3 and cfg.get_fnom() == 50
    state: TwinState = got["state"][0]
    day = prep.inputs.day
    assert len(frames) >= 3
    for f in frames:
        ghi, temp, twin_s = f.get_analog()
        pos = int(twin_s) - 43200
        assert abs(pos - state.position) <= 5
        assert ghi == pytest.approx(day.ghi[pos], rel=1e-6)
        assert temp == pytest.approx(day.temp_air[pos], abs=1e-4)
        ((mag, _ang),) = f.get_phasors()
        assert mag / (400 / np.sqrt(3)) == pytest.approx(state.vm_pu[0], abs=1e-3)
    cfg, frames = got["B07"]
    assert [n.strip() for n in cfg.get_channel_names()] == ["V_B07", "V_B14", "I_B14"]
    assert [kind for _, kind in cfg.get_ph_units()] == ["v", "v", "i"]
    assert len(frames) >= 3 and all(len(f.get_phasors()) == 3 for f in frames)


@pytest.mark.live
@pytest.mark.timeout(60)
def test_busy_addresses_and_a_busy_log_are_named(tmp_path: Path) -> None:
    from voltsense.errors import VoltsenseError
    from voltsense.live.log import LogBusyError

    site = make_site(tmp_path, WINDOW)
    prep = prepared(site)
    pmu, ss = site.pmus[2], site.inverter("PV2")
    for port, where in ((pmu.port, f"pmu {pmu.name}"), (ss.port, "inverter PV2 (sunspec)")):
        with socket.socket() as busy:
            busy.bind(("127.0.0.1", port))
            busy.listen()

            async def start() -> None:
                await Emulator(prep, site).start()

            with pytest.raises(VoltsenseError, match=rf"{re.escape(where)}: cannot listen on"):
                asyncio.run(start())
    with RunLog(site.log_path), pytest.raises(LogBusyError, match="one writer at a time"):
        asyncio.run(Runner(setup_with_twin_seed(prep, site), site).run(duration_s=0.5))
