"""``voltsense record`` (issue 10): the site's PMUs into an ``estimate`` input file, no model.

The emulator runs the twin (sensor errors off) in this process; the recorder reads it
through a model-less site file (every ``[[pmu]]`` says what it streams and its base
voltage) in this process and, as a user runs it, in a subprocess that must not import
the simulation or pandapower.
"""

from __future__ import annotations

import asyncio
import json
import subprocess
import sys
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pytest

from voltsense.errors import ConfigError
from voltsense.live.channels import site_layouts
from voltsense.live.emulator import Emulator, TwinState, stream_layouts
from voltsense.live.log import RunLog
from voltsense.live.recorder import Recorder
from voltsense.live.site import SiteConfig, load_site, parse_site
from voltsense.measurement.table import read_measurement_table
from voltsense.simulation.engine import Prepared, prepare

from .hostile import HARDENING_SET
from .test_live_inprocess import free_ports, site_text

pytestmark = [pytest.mark.live]


def modelless_site_text(ports: list[int], log_path: Path) -> str:
    """The DESL loopback site (with the model-less keys, as every live test site)."""
    return site_text(ports, log_path, HARDENING_SET)


@pytest.fixture(scope="module")
def prep() -> Prepared:
    return prepare(
        "desl-2022-07-18", overrides=[f"{k}={str(v).lower()}" for k, v in HARDENING_SET.items()]
    )


@pytest.fixture
def site(tmp_path: Path) -> SiteConfig:
    path = tmp_path / "site.toml"
    path.write_text(modelless_site_text(free_ports(9), tmp_path / "run.sqlite"))
    return load_site(path)


def _phasors(layouts: Any) -> list[tuple[Any, ...]]:
    return [
        (lay.name, lay.bus, lay.idcode, lay.voltage_buses, lay.current_buses) for lay in layouts
    ]


def test_the_model_less_layout_is_the_emulators(site: SiteConfig, prep: Prepared) -> None:
    layouts, bases = site_layouts(site)
    want = stream_layouts(site, network=prep.network, injection_buses=prep.injection_buses)
    assert _phasors(layouts) == _phasors(want)
    # record and run read the weather, never the emulator's twin-time channel
    assert layouts[0].analogs == ("GHI", "TEMP_AIR") and "TWIN_S" in want[0].analogs
    assert bases["B14"] == pytest.approx(400 / np.sqrt(3))


def test_a_site_without_the_model_less_keys_is_named_key_by_key() -> None:
    site = parse_site(
        {
            "pmu": [
                {"bus": "B01", "port": 4701, "idcode": 1},
                {
                    "bus": "B07",
                    "port": 4707,
                    "idcode": 7,
                    "base_kv": 0.4,
                    "voltage_buses": ["B07"],
                    "current_buses": ["B14"],
                },
            ]
        }
    )
    with pytest.raises(ConfigError) as info:
        site_layouts(site)
    text = str(info.value)
    assert "pmu[0].base_kv: missing" in text
    assert "pmu[0].voltage_buses" in text
    assert "pmu[1].current_buses: 'B14' needs its voltage" in text
    with pytest.raises(ConfigError, match="must start with the PMU's own bus"):
        parse_site(
            {
                "pmu": [
                    {
                        "bus": "B07",
                        "port": 1,
                        "idcode": 7,
                        "voltage_buses": ["B14"],
                        "current_buses": [],
                    }
                ]
            }
        )


async def _record(
    prep: Prepared, site: SiteConfig, out: Path, seconds: float
) -> tuple[dict[str, Any], dict[int, TwinState]]:
    emulator = Emulator(prep, site, start_s=43200 + 60)
    states: dict[int, TwinState] = {}
    solve = emulator.state

    def recording(soc: int) -> TwinState:
        st = solve(soc)
        states[soc] = st
        return st

    emulator.state = recording  # type: ignore[method-assign]
    async with emulator:
        counters = await Recorder(site, out).run(duration_s=seconds)
    return counters, states


@pytest.mark.timeout(90)
def test_record_writes_the_twins_state_in_the_estimate_format(
    prep: Prepared, site: SiteConfig, tmp_path: Path
) -> None:
    out = tmp_path / "rec.parquet"
    counters, states = asyncio.run(_record(prep, site, out, 6.0))
    assert counters["frames_rejected"] == 0 and counters["log_errors"] == 0
    assert counters["rows_written"] >= 5
    table = read_measurement_table(out)  # what `voltsense estimate` reads
    assert list(table.vm_pu.columns) == ["B01", "B03", "B05", "B07", "B09", "B11", "B13"]
    assert list(table.p_kw.columns) == ["B03", "B05", "B14", "B09", "B11"]
    assert len(table.timestamp) >= 5
    raw = pd.read_parquet(out)
    assert list(raw.columns[:2]) == ["timestamp", "vm_pu.B01"]
    assert {"p_kw.B14", "q_kvar.B14", "ghi", "temp_air"} <= set(raw.columns)
    net = prep.network
    compared = 0
    for _, row in raw.iterrows():
        st = states.get(int(row["timestamp"].timestamp()))
        if st is None or row.isna().any():
            continue
        compared += 1
        for bus in ("B01", "B11", "B13"):
            assert row[f"vm_pu.{bus}"] == pytest.approx(st.vm_pu[net.index(bus)], rel=2e-7)
        for bus in ("B03", "B14"):
            assert row[f"p_kw.{bus}"] == pytest.approx(st.p_kw[net.index(bus)], abs=1e-3)
        assert row["ghi"] == pytest.approx(prep.inputs.day.ghi[st.position], rel=1e-6)
    assert compared >= 3


_CHILD = """
import argparse, json, sys
from voltsense.cli import record
# The record command's own code path. (voltsense.cli.main registers every command, and
# demo, simulate, sweep and scenario import the simulation when they are imported.)
parser = argparse.ArgumentParser()
record.register(parser.add_subparsers())
args = parser.parse_args(sys.argv[1:])
code = args.func(args)
banned = [m for m in sys.modules
          if m.startswith(("voltsense.simulation", "pandapower", "voltsense.scenario"))]
print(json.dumps({"code": code, "banned": banned,
                  "grid": [m for m in sys.modules if m.startswith("voltsense.grid")]}))
"""


@pytest.fixture
def emulator_thread(prep: Prepared, site: SiteConfig) -> Iterator[None]:
    ready = threading.Event()
    stop: list[Any] = []

    def serve() -> None:
        async def main() -> None:
            done = asyncio.Event()
            stop.append((asyncio.get_running_loop(), done))
            async with Emulator(prep, site, start_s=43200 + 60):
                ready.set()
                await done.wait()

        asyncio.run(main())

    thread = threading.Thread(target=serve, daemon=True)
    thread.start()
    assert ready.wait(30)
    yield
    loop, done = stop[0]
    loop.call_soon_threadsafe(done.set)
    thread.join(10)


@pytest.mark.timeout(120)
def test_the_record_command_imports_no_model(
    site: SiteConfig, tmp_path: Path, emulator_thread: None
) -> None:
    out = tmp_path / "cmd.parquet"
    # a model-less site file: no scenario (the emulator got its own from this process)
    text = Path(site.source).read_text()
    modelless = tmp_path / "modelless.toml"
    modelless.write_text(text.replace('scenario = "desl-2022-07-18"\n', ""))
    assert "scenario" not in modelless.read_text().split("[set]")[0]
    proc = subprocess.run(
        [
            sys.executable,
            "-c",
            _CHILD,
            "record",
            "--site",
            str(modelless),
            "--duration",
            "4",
            "--out",
            str(out),
        ],
        capture_output=True,
        text=True,
        timeout=90,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    lines = proc.stdout.strip().splitlines()
    counters, child = json.loads(lines[-2]), json.loads(lines[-1])
    assert child["code"] == 0
    assert child["banned"] == []  # no simulation, no scenario, no pandapower
    assert counters["rows_written"] >= 2 and counters["frames_rejected"] == 0
    assert "voltsense record: ready" in proc.stderr
    assert out.is_file()


async def _record_probing(
    prep: Prepared, site: SiteConfig, out: Path, seconds: float, *, q_depth: float = 0.0
) -> tuple[dict[str, Any], dict[int, TwinState], Any, Emulator]:
    from voltsense.live.recorder import ProbeSettings

    emulator = Emulator(prep, site, start_s=43200 + 60)
    states: dict[int, TwinState] = {}
    solve = emulator.state

    def recording(soc: int) -> TwinState:
        st = solve(soc)
        states[soc] = st
        return st

    emulator.state = recording  # type: ignore[method-assign]
    async with emulator:
        probe = ProbeSettings(share=0.3, period_s=2, seed=3, q_depth=q_depth)
        recorder = Recorder(site, out, probe=probe)
        counters = await recorder.run(duration_s=seconds)
        await asyncio.sleep(1.2)  # the release reaches the twin at the next second
        released = emulator.actuator.setpoints()
    return counters, states, released, emulator


@pytest.mark.timeout(90)
def test_probing_curtails_within_bounds_through_the_sites_inverters(
    prep: Prepared, site: SiteConfig, tmp_path: Path
) -> None:
    out = tmp_path / "probe.parquet"
    counters, states, released, emulator = asyncio.run(_record_probing(prep, site, out, 11.0))
    assert counters["probe_steps"] >= 4
    assert counters["setpoints_acked"] >= 2 * counters["probe_steps"]
    assert counters["setpoints_failed"] == 0
    raw = pd.read_parquet(out)
    capped = raw.dropna(subset=["p_cap_kw.PV1", "p_cap_kw.PV2"], how="all")
    assert len(capped) >= 2  # some seconds were curtailed (seed 3)
    # the twin's plants were curtailed, never by more than the 30 % share of their power
    depth = [
        st.p_pv_kw[j] / st.p_mpp_kw[j]
        for st in states.values()
        for j in range(2)
        if st.p_mpp_kw[j] > 1.0
    ]
    assert min(depth) < 0.995  # some curtailment reached the twin
    assert min(depth) >= 0.69
    # every plant released at the end
    assert np.isinf(released.p_kw).all()
    assert emulator.counters["setpoints_rejected"] == 0


@pytest.mark.timeout(90)
def test_reactive_probes_reach_the_four_quadrant_plant_within_its_capability(
    prep: Prepared, site: SiteConfig, tmp_path: Path
) -> None:
    out = tmp_path / "probe-q.parquet"
    counters, states, released, emulator = asyncio.run(
        _record_probing(prep, site, out, 11.0, q_depth=0.4)
    )
    assert counters["q_probe_steps"] >= 1 and counters["setpoints_failed"] == 0
    raw = pd.read_parquet(out)
    assert "q_set_kvar.PV2" in raw.columns and "q_set_kvar.PV1" not in raw.columns
    assert (raw["q_set_kvar.PV2"].dropna() <= 0.0).all()
    assert (raw["q_set_kvar.PV2"] < 0.0).any()
    # the twin's PV2 absorbed, never beyond 0.4 of its capability (27 kVA, pf 0.85) at the
    # power it had; PV1 (P only) never moved its Q
    zeta = np.sqrt(1 - 0.85**2) / 0.85
    q2 = np.array([st.q_pv_kvar[1] for st in states.values()])
    p2 = np.array([st.p_pv_kw[1] for st in states.values()])
    cap = np.minimum(zeta * p2, np.sqrt(np.maximum(27.0**2 - p2**2, 0.0)))
    assert q2.min() < -0.5
    assert (q2 >= -0.4 * cap * 1.05 - 1e-9).all()
    assert all(st.q_pv_kvar[0] == 0.0 for st in states.values())
    # released: no cap, q = 0
    assert np.isinf(released.p_kw).all() and (released.q_kvar == 0.0).all()
    assert emulator.counters["setpoints_rejected"] == 0


def test_reactive_probes_need_the_converters_rating(site: SiteConfig, tmp_path: Path) -> None:
    import dataclasses

    from voltsense.live.recorder import ProbeSettings

    inverters = tuple(
        dataclasses.replace(v, plant_keys=(("q_control", True),)) if v.plant == "PV2" else v
        for v in site.inverters
    )
    unrated = dataclasses.replace(site, inverters=inverters)
    with pytest.raises(ConfigError, match=r"inverter\[1\].s_kva: None; reactive probes need"):
        Recorder(unrated, tmp_path / "x.parquet", probe=ProbeSettings(q_depth=0.4))
    Recorder(unrated, tmp_path / "y.parquet", probe=ProbeSettings(q_depth=0.0))
    with pytest.raises(ConfigError, match="q_depth"):
        ProbeSettings(q_depth=1.5)


def test_probing_needs_the_plants_measured_power(site: SiteConfig, tmp_path: Path) -> None:
    import dataclasses

    from voltsense.live.recorder import ProbeSettings

    pmus = tuple(
        dataclasses.replace(m, current_buses=()) if m.bus == "B11" else m for m in site.pmus
    )
    blind = dataclasses.replace(site, pmus=pmus)
    with pytest.raises(ConfigError, match=r"inverter\[0\].bus: 'B11' has no current phasor"):
        Recorder(blind, tmp_path / "x.parquet", probe=ProbeSettings())
    with pytest.raises(ConfigError, match="share"):
        ProbeSettings(share=0.9)


async def _record_then_run(
    prep: Prepared, site: SiteConfig, out: Path, record_s: float, run_s: float
) -> tuple[dict[str, Any], dict[str, Any], dict[int, TwinState]]:
    from voltsense.live.recorder import ProbeSettings
    from voltsense.live.runner import Runner
    from voltsense.live.setup import live_setup

    emulator = Emulator(prep, site, start_s=43200 + 60)
    states: dict[int, TwinState] = {}
    solve = emulator.state

    def recording(soc: int) -> TwinState:
        st = solve(soc)
        states[soc] = st
        return st

    emulator.state = recording  # type: ignore[method-assign]
    async with emulator:
        recorded = await Recorder(site, out, probe=ProbeSettings(share=0.3, period_s=4)).run(
            duration_s=record_s
        )
        ran = await Runner(
            live_setup(site), site, seed_file=out, stale_after_s=3.0, sun_clock=emulator.sun_time
        ).run(duration_s=run_s)
    return recorded, ran, states


@pytest.mark.timeout(180)
def test_record_with_probing_then_run_seeded_from_it(
    prep: Prepared, site: SiteConfig, tmp_path: Path
) -> None:
    """Issue 10's chain, shortened: record with probing, then run seeded from the
    recording: it cycles without a failed solve and keeps the twin within its limits."""
    out = tmp_path / "seed.parquet"
    recorded, ran, states = asyncio.run(_record_then_run(prep, site, out, 50.0, 24.0))
    assert recorded["rows_written"] >= 45 and recorded["probe_steps"] >= 10
    assert ran["cycles"] >= 8
    assert set(ran["fallback_reasons"]) <= {"stale"}
    assert ran["fallback_reasons"].get("stale", 0) <= 1  # at most the first cycle
    with RunLog(site.log_path, readonly=True) as lg:
        events = lg.events()
        cycles = lg.cycles()
    assert events["message"].str.contains(f"seeded by LS on {out}").any()
    v_max = prep.scenario.control.v_max_pu
    late = [st for soc, st in states.items() if soc >= int(cycles["timestamp"].iloc[2].timestamp())]
    assert late and max(float(st.vm_pu.max()) for st in late) <= v_max + 1e-3


@pytest.mark.timeout(150)
def test_kill_9_of_record_loses_no_committed_row_and_a_restart_appends(
    site: SiteConfig, tmp_path: Path, emulator_thread: None
) -> None:
    import os
    import signal
    import sqlite3
    import time

    out = tmp_path / "killed.parquet"
    log_path = Path(f"{out}.sqlite")
    cmd = [sys.executable, "-m", "voltsense", "record", "--site", site.source, "--out", str(out)]

    def committed() -> int:
        if not log_path.exists():
            return 0
        try:
            con = sqlite3.connect(f"file:{log_path}?mode=ro", uri=True)
            n = con.execute("select count(distinct t_ns) from measurements").fetchone()[0]
            con.close()
            return int(n)
        except sqlite3.Error:
            return 0

    first = subprocess.Popen([*cmd, "--duration", "60"], stderr=subprocess.DEVNULL)
    end = time.monotonic() + 60
    while committed() < 4 and time.monotonic() < end:
        time.sleep(0.2)
    before = committed()
    assert before >= 4
    os.kill(first.pid, signal.SIGKILL)
    first.wait(10)
    assert not out.exists()  # killed before the export: the rows are in the log
    con = sqlite3.connect(log_path)
    assert con.execute("pragma integrity_check").fetchone()[0] == "ok"
    con.close()
    again = subprocess.run([*cmd, "--duration", "4"], capture_output=True, text=True, timeout=90)
    assert again.returncode == 0, again.stderr[-2000:]
    table = pd.read_parquet(out)
    assert len(table) >= before + 3  # the first run's committed rows, then the new ones
    assert table["timestamp"].is_monotonic_increasing
    with RunLog(log_path, readonly=True) as lg:
        assert len(lg.sessions()) == 2


def test_the_example_site_says_what_its_pmus_stream(prep: Prepared) -> None:
    example = Path(__file__).resolve().parents[2] / "examples" / "site-loopback.toml"
    site = load_site(example)
    layouts, _ = site_layouts(site)
    assert _phasors(layouts) == _phasors(
        stream_layouts(site, network=prep.network, injection_buses=prep.injection_buses)
    )
    assert all(m.port < 32768 for m in site.pmus) and all(v.port < 32768 for v in site.inverters)
