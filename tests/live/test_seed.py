"""``voltsense run --seed FILE`` (issue 10): the estimator seeded from a recording.

The recording is 15 minutes of the twin's true state in the ``estimate`` input format
(what ``voltsense record`` writes, sensor errors off): the loads and the battery excite
their buses, the PV plants (no probing) do not.
"""

from __future__ import annotations

import asyncio
import dataclasses
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pytest

from voltsense.errors import ConfigError
from voltsense.estimation import RecursiveLeastSquares
from voltsense.live.emulator import Emulator
from voltsense.live.log import RunLog
from voltsense.live.runner import Runner
from voltsense.live.site import SiteConfig
from voltsense.simulation.engine import Prepared, prepare

from .conftest import setup_with_twin_seed
from .hostile import HARDENING_SET, two_sites

SOC0 = 1_800_000_000


@pytest.fixture(scope="module")
def prep() -> Prepared:
    return prepare(
        "desl-2022-07-18", overrides=[f"{k}={str(v).lower()}" for k, v in HARDENING_SET.items()]
    )


@pytest.fixture(scope="module")
def site(tmp_path_factory: pytest.TempPathFactory) -> SiteConfig:
    _, run_site, _ = two_sites(tmp_path_factory.mktemp("seed"))
    return run_site


@pytest.fixture(scope="module")
def recording(prep: Prepared, site: SiteConfig) -> pd.DataFrame:
    emulator = Emulator(prep, site, start_s=43200 + 60)
    # the same 15 minutes of the day whenever the test runs: from the clock's anchor on
    anchor = emulator.twin_clock.anchor_soc
    assert emulator.twin_clock.position(anchor) == 60
    net = prep.network
    rows = []
    for k in range(900):
        st = emulator.state(anchor + k)
        row: dict[str, Any] = {"timestamp": pd.Timestamp(SOC0 + k, unit="s", tz="UTC")}
        for b in prep.pmu_buses:
            row[f"vm_pu.{b}"] = st.vm_pu[net.index(b)]
        for b in prep.injection_buses:
            row[f"p_kw.{b}"] = st.p_kw[net.index(b)]
            row[f"q_kvar.{b}"] = st.q_kvar[net.index(b)]
        rows.append(row)
    return pd.DataFrame(rows)


def test_the_estimator_is_seeded_from_the_recording(
    prep: Prepared, site: SiteConfig, recording: pd.DataFrame, tmp_path: Path
) -> None:
    path = tmp_path / "rec.parquet"
    recording.to_parquet(path)
    runner = Runner(setup_with_twin_seed(prep, site), site, seed_file=path)
    assert runner.seed is not None and runner.seed.samples >= 850
    layout = runner.loop.layout
    coef = runner.loop.estimator.coef
    scenario_seed = RecursiveLeastSquares.from_state(prep.seed_state).coef
    row = {name: k for k, name in enumerate(layout.feature_names)}
    col = {name: k for k, name in enumerate(layout.output_names)}
    # the true coefficients at the recording's first second (the network, for the test only)
    net = prep.network
    first = recording.iloc[0]
    p_all = np.zeros(len(net.bus_names))
    q_all = np.zeros(len(net.bus_names))
    for b in prep.injection_buses:
        p_all[net.index(b)] = first[f"p_kw.{b}"]
        q_all[net.index(b)] = first[f"q_kvar.{b}"]
    flow = net.power_flow(p_all, q_all, vm_slack_pu=float(first[f"vm_pu.{prep.pmu_buses[0]}"]))
    true = net.sensitivities(flow)
    # a load of constant power factor: only Kp + r Kq is identifiable (r = dq/dp of the load)
    for bus in ("B03", "B05"):
        dp = recording[f"p_kw.{bus}"].diff().to_numpy()[1:]
        dq = recording[f"q_kvar.{bus}"].diff().to_numpy()[1:]
        r = float(dp @ dq / (dp @ dp))
        i, j = net.index(bus), net.index(bus)
        want = true.kp_pu_per_kw[i, j] + r * true.kq_pu_per_kvar[i, j]
        out = col[f"vm_pu.{bus}"]
        got = coef[row[f"p_kw.{bus}"], out] + r * coef[row[f"q_kvar.{bus}"], out]
        assert got == pytest.approx(want, rel=0.15), bus
    # the PV plants were not probed: nothing learnt about them, unlike the scenario's seed
    pv = coef[row["p_kw.B11"], col["vm_pu.B11"]]
    assert abs(pv) < 0.2 * scenario_seed[row["p_kw.B11"], col["vm_pu.B11"]]


def test_a_recording_of_other_buses_is_refused_naming_the_columns(
    prep: Prepared, site: SiteConfig, recording: pd.DataFrame, tmp_path: Path
) -> None:
    path = tmp_path / "other.csv"
    recording.drop(columns=["vm_pu.B13", "p_kw.B14"]).to_csv(path, index=False)
    with pytest.raises(ConfigError) as info:
        Runner(setup_with_twin_seed(prep, site), site, seed_file=path)
    text = str(info.value)
    assert "no column vm_pu.B13" in text and "no column p_kw.B14" in text
    short = tmp_path / "short.parquet"
    recording.iloc[:12].to_parquet(short)
    with pytest.raises(ConfigError, match="record longer"):
        Runner(setup_with_twin_seed(prep, site), site, seed_file=short)
    with pytest.raises(ConfigError, match="no such file"):
        Runner(setup_with_twin_seed(prep, site), site, seed_file=tmp_path / "missing.parquet")


def test_on_resume_the_seed_replaces_the_checkpoints_estimator(
    prep: Prepared, site: SiteConfig, recording: pd.DataFrame, tmp_path: Path
) -> None:
    path = tmp_path / "rec.parquet"
    recording.to_parquet(path)
    site = dataclasses.replace(site, log_path=tmp_path / "resume.sqlite")
    first = Runner(setup_with_twin_seed(prep, site), site)
    state = first.loop.state()
    state["cycles"] = 41
    layout = first.loop.layout
    with RunLog(site.log_path) as lg:
        lg.set_checkpoint(
            "loop",
            {
                "loop": state,
                "features": layout.feature_names,
                "outputs": layout.output_names,
                "plants": [p.name for p in prep.plants],
            },
            timestamp=1.0e9,
        )
        lg.commit()
    seeded = Runner(setup_with_twin_seed(prep, site), site, seed_file=path)
    counters = asyncio.run(seeded.run(duration_s=0.3))
    assert counters["cycles_total"] >= 41  # the checkpoint's counters are kept
    assert seeded.seed is not None
    np.testing.assert_array_equal(
        seeded.loop.estimator.coef, RecursiveLeastSquares.from_state(seeded.seed.estimator).coef
    )
    with RunLog(site.log_path, readonly=True) as lg:
        assert lg.events()["message"].str.contains("estimator seeded from").any()


def _ingest(runner: Runner, recording: pd.DataFrame, n: int) -> int:
    prep = runner.setup.loop
    for k in range(n):
        row = recording.iloc[k]
        runner.loop.ingest(
            SOC0 + k,
            np.array([row[f"vm_pu.{b}"] for b in prep.pmu_buses]),
            np.array([row[f"p_kw.{b}"] for b in prep.injection_buses]),
            np.array([row[f"q_kvar.{b}"] for b in prep.injection_buses]),
            800.0,
            25.0,
        )
    return SOC0 + n


def test_safe_mode_sends_nothing_until_the_plants_intervals_are_usable(
    prep: Prepared, site: SiteConfig, recording: pd.DataFrame
) -> None:
    """Issue 10: with neither a seed nor a checkpoint, ``safe_start`` begins with an empty
    estimator and no setpoints; it ends once every plant's half-widths are below the
    threshold (here checked with the scenario's seed, whose Kp intervals are that narrow)."""
    # noise-free twin data narrow the intervals within seconds: a tiny threshold keeps it safe
    empty = Runner(setup_with_twin_seed(prep, site), site, safe_start=True, safe_half_width=1e-12)
    empty._start_safe()
    assert not np.any(empty.loop.estimator.coef)
    second = _ingest(empty, recording, 40)
    rec = empty._guarded_cycle(second)
    safe = empty._safe_cycle(rec)
    assert safe.status == "safe" and empty._safe
    assert np.array_equal(safe.p_kw, empty._no_setpoint_p) and not np.any(safe.q_kvar)
    assert empty.counters["safe_cycles"] == 1

    seeded = Runner(setup_with_twin_seed(prep, site), site, safe_start=True)
    seeded._safe = True  # as if in safe mode, but with the scenario's (narrow) seed
    second = _ingest(seeded, recording, 40)
    rec = dataclasses.replace(seeded._guarded_cycle(second), fallback=False, reason="")
    assert seeded._safe_cycle(rec) is rec
    assert not seeded._safe


@pytest.mark.live
@pytest.mark.timeout(90)
def test_in_safe_mode_no_setpoint_reaches_the_inverters(prep: Prepared, tmp_path: Path) -> None:
    from .hostile import emulate_and_run

    emu_site, run_site, _ = two_sites(tmp_path)
    counters, emulator, _ = asyncio.run(
        emulate_and_run(
            prep,
            emu_site,
            run_site,
            7.0,
            runner_options={"safe_start": True, "safe_half_width": 1e-12},
        )
    )
    assert counters["safe_mode"] and counters["safe_cycles"] >= 2
    assert counters["setpoints_sent"] == 0
    assert emulator.counters["setpoints_accepted"] == 0
    with RunLog(run_site.log_path, readonly=True) as lg:
        assert set(lg.cycles()["status"]) == {"safe"}
        assert lg.setpoints().empty
        assert lg.events()["message"].str.contains("safe mode: no seed").any()
