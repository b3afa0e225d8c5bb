"""The plausibility screens of ``run`` (issue 15, defect 3), piece by piece.

The end-to-end attacks (1e30 V for 6 s, 10 pu for 2 s through a tampering proxy) are in
``test_hardening.py``; here: the report bounds, the step gate, negative magnitudes in the
decoder, the estimator roll-back, the checkpoint check on resume and ``--reset-estimator``,
and the ``[limits]`` table of the site file.
"""

from __future__ import annotations

import asyncio
import dataclasses
import math
import struct
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from voltsense.errors import ConfigError
from voltsense.live.c37118 import (
    ConfigFrame,
    DataFrame,
    FrameError,
    PhasorChannel,
    PhasorSample,
    PmuConfig,
    Timestamp,
    crc_ccitt,
    decode_data,
    encode_data,
)
from voltsense.live.log import RunLog
from voltsense.live.plausibility import (
    ReportScreen,
    StepGate,
    estimate_problem,
    estimator_state_problem,
)
from voltsense.live.runner import Runner
from voltsense.live.site import Limits, parse_site

from .conftest import setup_with_twin_seed
from .test_live_inprocess import WINDOW, make_site, prepared

V_BASE = 400.0 / math.sqrt(3.0)


def _screen(**limits: Any) -> ReportScreen:
    return ReportScreen(
        voltage_base_v=[V_BASE, V_BASE],
        voltage_index=[0, 1],
        current_index=[2],
        nominal_hz=50.0,
        limits=Limits(**limits),
    )


def _sample(v0: complex, v1: complex = V_BASE, i: complex = 10.0, f: float = 50.0) -> Any:
    return PhasorSample((v0, v1, i), f)


def test_report_bounds_per_channel() -> None:
    screen = _screen()
    assert screen.problem(_sample(1.02 * V_BASE)) is None
    assert screen.problem(_sample(complex(math.nan, math.nan))) is None  # absent data
    assert "pu" in (screen.problem(_sample(1e30)) or "")
    assert "pu" in (screen.problem(_sample(10 * V_BASE)) or "")
    assert "pu" in (screen.problem(_sample(0.1 * V_BASE)) or "")
    assert "pu" in (screen.problem(_sample(V_BASE, complex(math.inf, 0))) or "")
    assert "|I|" in (screen.problem(_sample(V_BASE, V_BASE, 1e6)) or "")
    assert "FREQ" in (screen.problem(_sample(V_BASE, f=60.0)) or "")
    assert screen.problem(_sample(V_BASE, f=math.nan)) is None
    wide = _screen(vm_max_pu=20.0)
    assert wide.problem(_sample(10 * V_BASE)) is None


def test_the_step_gate_holds_out_jumps_relative_to_the_slack() -> None:
    gate = StepGate(3, max_step_pu=0.05, reanchor_s=5)
    base = np.array([1.02, 1.03, 1.04])
    assert not gate.screen(0, base).any()
    assert not gate.screen(1, base + 0.001).any()
    # one bus at 1.3 pu for two seconds: held out, then back
    assert gate.screen(2, np.array([1.021, 1.3, 1.041])).tolist() == [False, True, False]
    assert gate.screen(3, np.array([1.021, 1.3, 1.041])).tolist() == [False, True, False]
    assert not gate.screen(4, base + 0.001).any()
    # an upstream tap step moves every bus together: not a jump
    assert not gate.screen(5, base + 0.026).any()
    # the slack alone spikes: the slack is the outlier, not every other bus
    assert gate.screen(6, np.array([1.4, 1.056, 1.066])).tolist() == [True, False, False]
    assert not gate.screen(7, base + 0.026).any()
    # a lasting new level is accepted after reanchor_s seconds
    held = [gate.screen(8 + k, np.array([1.046, 1.2, 1.066]))[1] for k in range(6)]
    assert held == [True, True, True, True, False, False]
    assert gate.reanchored == 1
    assert gate.held_out.tolist() == [1, 6, 0]
    # after a dropout longer than reanchor_s the first value is taken as it is
    assert not gate.screen(30, np.array([1.046, 1.1, 1.066])).any()


def _frame_with_magnitude(value: float) -> tuple[bytes, ConfigFrame]:
    cfg = ConfigFrame(7, (PmuConfig("B07", 7, phasors=(PhasorChannel("V_B07"),)),), data_rate=10)
    raw = encode_data(
        DataFrame(7, Timestamp(1_700_000_000, 0), (PhasorSample((230.0,), 50.0),)), cfg
    )
    body = bytearray(raw[:-2])
    body[16:20] = struct.pack(">f", value)
    return bytes(body) + crc_ccitt(bytes(body)).to_bytes(2, "big"), cfg


def test_the_decoder_refuses_negative_and_infinite_magnitudes() -> None:
    for bad in (-230.0, math.inf):
        raw, cfg = _frame_with_magnitude(bad)
        with pytest.raises(FrameError) as info:
            decode_data(raw, cfg)
        assert info.value.reason == "bad_field"
    raw, cfg = _frame_with_magnitude(math.nan)  # absent data stays absent
    (z,) = decode_data(raw, cfg).pmus[0].phasors
    assert math.isnan(z.real) and math.isnan(z.imag)


def test_estimate_checks() -> None:
    assert estimate_problem({"Kp": np.array([[1e-3, np.nan]])}, max_coefficient=0.1) is None
    assert "3e+23" in (estimate_problem({"Kp": np.array([3e23])}, max_coefficient=0.1) or "")
    assert "inf" in (estimate_problem({"dKq": np.array([np.inf])}, max_coefficient=0.1) or "")
    assert estimator_state_problem({"coef_scaled": [[1.0, 2.0]], "drift": math.inf}) is None
    assert "coef_scaled" in (estimator_state_problem({"coef_scaled": [[1.0, math.nan]]}) or "")


@pytest.fixture(scope="module")
def runner_parts(tmp_path_factory: pytest.TempPathFactory) -> tuple[Any, Any]:
    site = make_site(tmp_path_factory.mktemp("plaus"), WINDOW)
    return site, prepared(site)


def test_a_cycle_with_implausible_estimates_is_rolled_back(
    runner_parts: tuple[Any, Any], monkeypatch: pytest.MonkeyPatch
) -> None:
    site, prep = runner_parts
    runner = Runner(setup_with_twin_seed(prep, site), site)
    loop = runner.loop
    good = loop.estimator.state()
    p_before = loop.setpoint_p_kw.copy()
    real_cycle = loop.cycle

    def sabotaged(second: int, **kw: Any) -> Any:
        rec = real_cycle(second, **kw)
        bad_state = dict(loop.estimator.state())
        bad_state["coef_scaled"] = (np.asarray(bad_state["coef_scaled"]) * 1e25).tolist()
        from voltsense.estimation import RecursiveLeastSquares

        loop.estimator = RecursiveLeastSquares.from_state(bad_state)
        loop.setpoint_p_kw = np.zeros_like(p_before)
        return dataclasses.replace(rec, kp_pu_per_kw=rec.kp_pu_per_kw * 1e25 + 1.0)

    monkeypatch.setattr(loop, "cycle", sabotaged)
    rec = runner._guarded_cycle(1_800_000_000)
    assert rec.fallback and rec.reason in ("implausible_estimate", "stale")
    assert loop.estimator.state() == good
    assert loop.setpoint_p_kw.tolist() == p_before.tolist()
    assert rec.p_kw.tolist() == p_before.tolist()
    assert runner.counters["estimates_rejected"] == 1


def test_resume_refuses_an_implausible_checkpoint_unless_reset(
    runner_parts: tuple[Any, Any], tmp_path: Path
) -> None:
    site, prep = runner_parts
    site = dataclasses.replace(site, log_path=tmp_path / "poisoned.sqlite")
    runner = Runner(setup_with_twin_seed(prep, site), site)
    state = runner.loop.state()
    est = dict(state["estimator"])
    est["coef_scaled"] = (np.asarray(est["coef_scaled"]) * 1e25).tolist()
    state["estimator"] = est
    layout = runner.loop.layout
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
    with pytest.raises(ConfigError, match="reset-estimator"):
        asyncio.run(Runner(setup_with_twin_seed(prep, site), site).run(duration_s=0.1))
    fresh = Runner(setup_with_twin_seed(prep, site), site, reset_estimator=True)
    counters = asyncio.run(fresh.run(duration_s=0.5))
    assert counters["resumed_from"] is not None
    assert fresh._checkpoint_problem(fresh.loop.state()) is None
    with RunLog(site.log_path, readonly=True) as lg:
        assert lg.events()["message"].str.contains("estimator reset").any()


def test_the_limits_table_is_validated() -> None:
    base = {"pmu": [{"bus": "B01", "port": 4712, "idcode": 1}]}
    site = parse_site({**base, "limits": {"vm_max_pu": 1.3, "step_reanchor_s": 30}})
    assert site.limits.vm_max_pu == 1.3 and site.limits.step_reanchor_s == 30
    assert parse_site(base).limits == Limits()
    with pytest.raises(ConfigError) as info:
        parse_site(
            {
                **base,
                "limits": {"vm_min_pu": 1.2, "current_max_a": -1, "bogus": 1, "max_step_pu": "x"},
            }
        )
    text = str(info.value)
    for key in ("limits.current_max_a", "limits.bogus", "limits.max_step_pu", "vm_min_pu < 1"):
        assert key in text


def test_a_reset_without_a_seed_is_safe_mode_not_an_empty_estimator(
    runner_parts: tuple[Any, Any], tmp_path: Path
) -> None:
    """Model-less (no seed to go back to): --reset-estimator keeps the rest of the
    checkpoint and starts safe mode; no setpoint comes from an empty estimator."""
    from voltsense.live.setup import live_setup

    site, _ = runner_parts
    site = dataclasses.replace(site, log_path=tmp_path / "poisoned-modelless.sqlite")
    setup = live_setup(site)
    runner = Runner(setup, site)
    state = runner.loop.state()
    est = dict(state["estimator"])
    est["coef_scaled"] = (np.asarray(est["coef_scaled"]) + 1e25).tolist()
    state["estimator"] = est
    layout = runner.loop.layout
    with RunLog(site.log_path) as lg:
        lg.set_checkpoint(
            "loop",
            {
                "loop": state,
                "features": layout.feature_names,
                "outputs": layout.output_names,
                "plants": [p.name for p in setup.loop.plants],
            },
            timestamp=1.0e9,
        )
        lg.commit()
    with pytest.raises(ConfigError, match="reset-estimator"):
        asyncio.run(Runner(setup, site).run(duration_s=0.1))
    counters = asyncio.run(Runner(setup, site, reset_estimator=True).run(duration_s=0.5))
    assert counters["resumed_from"] is not None and counters["safe_mode"] is True
    with RunLog(site.log_path, readonly=True) as lg:
        messages = lg.events()["message"]
    assert messages.str.contains("without a seed: safe mode").any()
