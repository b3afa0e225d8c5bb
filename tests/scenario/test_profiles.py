"""Stochastic profiles: statistics of the building blocks, shapes, steps and ramps, taps."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from voltsense.scenario import LoadSettings, ProsumerSettings
from voltsense.scenario.config import SlackSettings
from voltsense.scenario.profiles import (
    daily_shape,
    load_profile,
    local_hours,
    ou_process,
    prosumer_profile,
    slack_voltage,
    stream,
    tap_changer,
    tap_count,
)
from voltsense.scenario.weather import day_index

HOURS = local_hours(day_index(pd.Timestamp("2022-07-18").date()), "Europe/Zurich")


def test_ou_process_has_its_std_and_correlation() -> None:
    x = ou_process(400_000, np.random.default_rng(1), sigma=0.3, tau_s=20.0)
    assert x.std() == pytest.approx(0.3, rel=0.03)
    lag = 10
    rho = np.corrcoef(x[:-lag], x[lag:])[0, 1]
    assert rho == pytest.approx(np.exp(-lag / 20.0), abs=0.02)


def test_streams_are_independent_and_reproducible() -> None:
    a = stream(5, "2022-07-18", "load", "L1").random(4)
    assert np.array_equal(a, stream(5, "2022-07-18", "load", "L1").random(4))
    assert not np.array_equal(a, stream(5, "2022-07-18", "load", "L2").random(4))
    assert not np.array_equal(a, stream(6, "2022-07-18", "load", "L1").random(4))
    assert not np.array_equal(a, stream(5, "2022-07-17", "load", "L1").random(4))


def test_local_hours_follow_the_time_zone() -> None:
    # 00:00 UTC is 02:00 in Lausanne in July (CEST)
    assert HOURS[0] == pytest.approx(2.0)
    assert HOURS[3600 * 10] == pytest.approx(12.0)


@pytest.mark.parametrize("kind", ["residential", "commercial", "flat"])
def test_daily_shape_spans_base_to_peak(kind: str) -> None:
    s = daily_shape(HOURS, kind, base_share=0.3)
    assert s.max() == pytest.approx(1.0)
    assert s.min() == pytest.approx(0.3 if kind != "flat" else 1.0, abs=1e-9)
    if kind == "residential":
        assert np.argmax(s) / 3600 + 2 == pytest.approx(19.5, abs=0.5)  # evening peak (local)
    with pytest.raises(ValueError, match="unknown load shape"):
        daily_shape(HOURS, "industrial", base_share=0.3)


def test_load_profile_consumes_with_power_factor_and_varies_every_second() -> None:
    s = LoadSettings(name="L", bus="B03", p_peak_kw=10.0, pf=0.9)
    prof = load_profile(HOURS, np.random.default_rng(3), s)
    p, q = prof.p_kw, prof.q_kvar
    assert p.shape == q.shape == (86400,)
    assert np.all(p <= 0.0)  # generator sign: consumption
    assert np.allclose(q, p * np.tan(np.arccos(0.9)))
    consumption = -p
    assert 0.2 * 10 < np.median(consumption) < 10
    assert consumption.max() < 3 * 10
    steps = np.abs(np.diff(consumption))
    assert np.mean(steps > 1e-6) > 0.99  # it moves every second
    assert 0.005 < np.median(steps) / np.median(consumption) < 0.1  # realistic 1-s variability
    assert np.sum(steps > 0.7) > 20  # appliance switching: sizeable steps


def test_prosumer_steps_and_ramps_within_limits() -> None:
    s = ProsumerSettings(
        name="B",
        bus="B05",
        p_max_kw=15.0,
        q_max_kvar=10.0,
        p_changes_per_day=40,
        q_changes_per_day=20,
        noise_kw=0.0,
    )
    prof = prosumer_profile(HOURS, np.random.default_rng(11), s)
    p, q = prof.p_kw, prof.q_kvar
    outside = (HOURS < 6.0) | (HOURS >= 22.0)
    assert np.all(p[outside] == 0.0) and np.all(q[outside] == 0.0)
    assert np.abs(p).max() <= 15.0 and np.abs(q).max() <= 10.0
    assert p.min() < 0 < p.max()  # charges and discharges
    dp = np.abs(np.diff(p))
    assert np.sum(dp > 1.0) >= 5  # steps
    ramping = (dp > 1e-9) & (dp < 0.5)
    assert np.sum(ramping) > 300  # ramps: many small equal increments
    assert np.any(np.abs(np.diff(q)) > 1.0)


def test_prosumer_jitter_only_while_active() -> None:
    s = ProsumerSettings(name="B", bus="B05", p_max_kw=15.0, noise_kw=0.2, idle_share=0.5)
    prof = prosumer_profile(HOURS, np.random.default_rng(2), s)
    assert np.all(prof.q_kvar == 0.0)  # q_max_kvar = 0: no Q at all
    idle = prof.p_kw == 0.0
    assert idle.sum() > 8 * 3600


@settings(max_examples=25, deadline=None)
@given(
    step=st.floats(0.002, 0.02),
    ratio=st.floats(0.55, 1.5),
    delay=st.integers(0, 300),
    seed=st.integers(0, 2**16),
)
def test_tap_changer_brings_deviation_back_into_band(
    step: float, ratio: float, delay: int, seed: int
) -> None:
    band = step * ratio
    rng = np.random.default_rng(seed)
    dev = np.cumsum(rng.normal(0, 2e-4, 20_000))  # a wandering upstream voltage
    corr = tap_changer(dev, step_pu=step, deadband_pu=band, delay_s=delay)
    levels = np.unique(np.round(corr / step, 6))
    assert np.allclose(levels, np.round(levels))  # whole tap steps only
    assert np.all(np.abs(np.diff(corr)) <= step + 1e-12)  # one step at a time
    v = dev + corr
    side = np.sign(v) * (np.abs(v) > band)
    tapped = np.r_[False, np.diff(corr) != 0]
    run = longest = 0
    for k in range(v.size):
        # seconds spent outside the band on one side since the last tap
        run = run + 1 if side[k] != 0 and not tapped[k] and side[k] == side[k - 1] else 0
        longest = max(longest, run)
    assert longest <= max(delay, 1)
    # every tap moves against the deviation that caused it
    at = np.flatnonzero(tapped)
    assert np.all(np.sign(corr[at] - corr[at - 1]) == -np.sign(v[at - 1]))


def test_slack_voltage_level_drift_and_a_few_taps() -> None:
    s = SlackSettings(vm_pu=1.02)
    sun = np.clip(np.sin(np.pi * (np.arange(86400) - 4 * 3600) / (16 * 3600)), 0, None)
    counts = []
    for seed in range(6):
        v = slack_voltage(sun, np.random.default_rng(seed), s)
        assert abs(np.median(v) - 1.02) < 0.006
        assert np.all(np.abs(v - 1.02) < 0.02)
        counts.append(tap_count(v, s.tap_step_pu))
        dv30 = np.abs(v[30:] - v[:-30])
        jumps = dv30 > s.tap_step_pu / 2
        assert 5e-5 < np.median(dv30[~jumps]) < 1e-3  # moves a few 1e-4 pu in 30 s
    assert 1 <= np.median(counts) <= 12
