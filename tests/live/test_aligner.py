"""Aligner: 1-s rows from 100-ms reports, waiting, exact accounting (hypothesis)."""

from __future__ import annotations

import cmath
import math

import numpy as np
import pandas as pd
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from voltsense.errors import ConfigError
from voltsense.live.aligner import Aligner, PmuLayout, rows_to_frame
from voltsense.live.c37118 import (
    ConfigFrame,
    DataFormat,
    DataFrame,
    PhasorChannel,
    PhasorSample,
    PmuConfig,
    Stat,
    Timestamp,
)

S = 1_658_102_400  # 2022-07-18 00:00:00 UTC
NS = 1_000_000_000
TB = 1_000_000


def config(idcode: int, name: str, *, n_v: int = 2, n_i: int = 1, rate: int = 10) -> ConfigFrame:
    phasors = tuple(PhasorChannel(f"V{k}") for k in range(n_v)) + tuple(
        PhasorChannel(f"I{k}", "current") for k in range(n_i)
    )
    return ConfigFrame(idcode, (PmuConfig(name, idcode, DataFormat(), phasors),), TB, rate)


CFG_A = config(1, "B03")
CFG_B = config(2, "B05")
LAYOUTS = [PmuLayout.from_config(CFG_A), PmuLayout.from_config(CFG_B)]


def value(idcode: int, soc: int, slot: int, channel: int) -> complex:
    """A deterministic phasor: magnitude and angle vary with PMU, time and channel."""
    mag = 230.0 + idcode + 0.1 * channel + 0.01 * slot + 0.001 * (soc - S)
    ang = 0.1 * idcode - 0.05 * channel + 0.002 * slot
    return cmath.rect(mag, ang)


def frame(
    cfg: ConfigFrame, soc: int, slot: int, *, stat: Stat | None = None, rate: int = 10
) -> DataFrame:
    n = len(cfg.pmus[0].phasors)
    ph = tuple(value(cfg.idcode, soc, slot, c) for c in range(n))
    sample = PhasorSample(ph, 50.0 + 0.001 * slot, 0.0, stat=stat or Stat())
    return DataFrame(cfg.idcode, Timestamp(soc, slot * TB // rate), (sample,))


def test_average_is_mean_magnitude_and_circular_mean_angle() -> None:
    al = Aligner(LAYOUTS, wait_s=0.5)
    rows = []
    for soc in (S, S + 1):
        for slot in range(10):
            for cfg in (CFG_A, CFG_B):
                rows += al.add(frame(cfg, soc, slot), cfg, now_ns=soc * NS + slot * NS // 10)
    # both seconds complete -> emitted as soon as the last report arrived
    assert [r.soc for r in rows] == [S, S + 1]
    row = rows[0]
    assert al.voltage_columns == ("B03.V0", "B03.V1", "B05.V0", "B05.V1")
    assert al.current_columns == ("B03.I0", "B05.I0")
    for col, (idc, ch) in enumerate([(1, 0), (1, 1), (2, 0), (2, 1)]):
        z = np.array([value(idc, S, k, ch) for k in range(10)])
        assert row.vm_v[col] == pytest.approx(np.abs(z).mean(), rel=1e-12)
        assert row.va_rad[col] == pytest.approx(np.angle(np.exp(1j * np.angle(z)).sum()), abs=1e-12)
    zi = np.array([value(2, S, k, 2) for k in range(10)])
    assert row.im_a[1] == pytest.approx(np.abs(zi).mean(), rel=1e-12)
    assert row.freq_hz == pytest.approx([50.0045, 50.0045])
    assert row.n_reports.tolist() == [10, 10] and row.n_used.tolist() == [10, 10]
    assert row.timestamp == pd.Timestamp("2022-07-18 00:00:00", tz="UTC")
    c = al.counters
    assert c.reports_in == 40 and c.reports_in_rows == 40 and c.pending == 0 and c.balanced


def test_circular_mean_across_the_branch_cut() -> None:
    al = Aligner([PmuLayout(1, "X", ("V",))], wait_s=0.0)
    cfg = config(1, "X", n_v=1, n_i=0, rate=2)
    rows = []
    for slot, ang in enumerate((math.pi - 0.01, -math.pi + 0.03)):
        sample = PhasorSample((cmath.rect(1.0, ang),), 50.0)
        rows += al.add(DataFrame(1, Timestamp(S, slot * TB // 2), (sample,)), cfg, now_ns=S * NS)
    (row,) = rows  # two reports at 2 frames/s: complete, out at once
    assert row.va_rad[0] == pytest.approx(-math.pi + 0.01)


def test_decimate_takes_the_top_of_the_second() -> None:
    al = Aligner(LAYOUTS, reduction="decimate", wait_s=0.2)
    for slot in range(10):
        al.add(frame(CFG_A, S, slot), CFG_A, now_ns=S * NS)
        if slot:  # PMU B misses its top-of-second report
            al.add(frame(CFG_B, S, slot), CFG_B, now_ns=S * NS)
    (row,) = al.poll(now_ns=(S + 1) * NS + 200_000_000)
    assert row.vm_v[0] == pytest.approx(abs(value(1, S, 0, 0)))
    assert row.va_rad[1] == pytest.approx(cmath.phase(value(1, S, 0, 1)))
    assert np.isnan(row.vm_v[2:]).all() and np.isnan(row.freq_hz[1])
    assert row.n_reports.tolist() == [10, 9] and row.n_used.tolist() == [1, 0]
    c = al.counters
    assert c.reports_in_rows == 19 and c.reports_unused == 18 and c.balanced


def test_incomplete_second_waits_then_goes_out_with_nan() -> None:
    al = Aligner(LAYOUTS, wait_s=0.5)
    for slot in range(10):
        assert al.add(frame(CFG_A, S, slot), CFG_A, now_ns=S * NS + slot * NS // 10) == []
    assert al.poll(now_ns=(S + 1) * NS + 499_999_999) == []
    (row,) = al.poll(now_ns=(S + 1) * NS + 500_000_000)
    assert np.isfinite(row.vm_v[:2]).all() and np.isnan(row.vm_v[2:]).all()
    assert np.isnan(row.im_a[1]) and row.n_reports.tolist() == [10, 0]
    # the following seconds come out too, empty, one per second: no gaps
    rows = al.poll(now_ns=(S + 4) * NS)
    assert [r.soc for r in rows] == [S + 1, S + 2]
    assert all(np.isnan(r.vm_v).all() for r in rows)


def test_late_duplicate_unknown_and_mismatched_reports_are_counted() -> None:
    al = Aligner(LAYOUTS, wait_s=0.1)
    al.add(frame(CFG_A, S, 0), CFG_A, now_ns=S * NS)
    al.add(frame(CFG_A, S, 0), CFG_A, now_ns=S * NS)  # duplicate
    al.add(frame(CFG_A, S, 0, stat=Stat(data_error=3)), CFG_A, now_ns=S * NS)  # same key
    other = config(9, "B99")
    al.add(frame(other, S, 1), other, now_ns=S * NS)  # unknown IDCODE
    wrong = config(2, "B05", n_v=3)
    al.add(frame(wrong, S, 1), wrong, now_ns=S * NS)  # layout mismatch
    al.add(frame(CFG_B, S + 3600, 0), CFG_B, now_ns=S * NS)  # an hour ahead
    rows = al.poll(now_ns=(S + 2) * NS + 100_000_000)
    assert [r.soc for r in rows] == [S, S + 1]
    al.add(frame(CFG_B, S, 5), CFG_B, now_ns=(S + 2) * NS)  # late
    c = al.counters
    assert c.reports_in == 7
    assert (c.duplicates, c.unknown_pmu, c.layout_mismatch, c.out_of_window) == (2, 1, 1, 1)
    assert c.late_dropped == 1 and c.reports_in_rows == 1 and c.balanced


def test_unusable_reports_count_but_do_not_enter_values() -> None:
    al = Aligner(LAYOUTS, wait_s=0.0)
    al.add(frame(CFG_A, S, 0, stat=Stat(data_error=2)), CFG_A, now_ns=S * NS)
    al.add(frame(CFG_A, S, 1), CFG_A, now_ns=S * NS)
    (row,) = al.poll(now_ns=(S + 1) * NS)
    assert row.vm_v[0] == pytest.approx(abs(value(1, S, 1, 0)))
    assert row.n_reports[0] == 2 and row.n_used[0] == 1


def test_multi_pmu_frames_feed_every_block() -> None:
    cfg = ConfigFrame(50, (CFG_A.pmus[0], CFG_B.pmus[0]), TB, 10, Timestamp(S, 0))
    al = Aligner(LAYOUTS, wait_s=0.0)
    for slot in range(10):
        a = frame(CFG_A, S, slot).pmus[0]
        b = frame(CFG_B, S, slot).pmus[0]
        rows = al.add(DataFrame(50, Timestamp(S, slot * 100_000), (a, b)), cfg, now_ns=S * NS)
    assert len(rows) == 1 and rows[0].n_reports.tolist() == [10, 10]


def test_rows_to_frame_is_a_utc_table() -> None:
    al = Aligner(LAYOUTS, wait_s=0.0)
    for slot in range(10):
        al.add(frame(CFG_A, S, slot), CFG_A, now_ns=S * NS)
    rows = al.poll(now_ns=(S + 3) * NS)
    table = rows_to_frame(rows, al)
    assert str(table.index.tz) == "UTC" and table.index.name == "timestamp"
    assert len(table) == 3
    assert "vm_v.B03.V1" in table and "ia_rad.B05.I0" in table and "freq_hz.B05" in table
    assert table["n_reports.B03"].tolist() == [10, 0, 0]


def test_options_are_checked() -> None:
    with pytest.raises(ConfigError, match="reduction"):
        Aligner(LAYOUTS, reduction="median")  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="not unique"):
        Aligner([LAYOUTS[0], LAYOUTS[0]])
    with pytest.raises(ConfigError, match="wait_s"):
        Aligner(LAYOUTS, wait_s=-1)
    with pytest.raises(TypeError):
        Aligner(LAYOUTS, wiat_s=1)  # type: ignore[call-arg]


@settings(max_examples=60, deadline=None)
@given(
    st.lists(
        st.tuples(
            st.integers(0, 1),  # PMU
            st.integers(0, 5),  # second
            st.integers(0, 9),  # slot
            st.integers(1, 3),  # copies
            st.integers(0, 2_500),  # arrival delay [ms]
        ),
        min_size=1,
        max_size=80,
    ),
    st.randoms(use_true_random=False),
    st.booleans(),
)
def test_accounting_is_exact(
    reports: list[tuple[int, int, int, int, int]], rnd: object, short_delays: bool
) -> None:
    """Every report ends up in exactly one place; with delays below the waiting time none
    is late and each unique report is counted in its row once."""
    wait_s = 3.0 if short_delays else 0.3
    al = Aligner(LAYOUTS, wait_s=wait_s, max_age_s=1e9, max_future_s=1e9)
    arrivals = []
    for pmu, sec, slot, copies, delay in reports:
        t = (S + sec) * NS + slot * NS // 10 + delay * 1_000_000
        for c in range(copies):
            arrivals.append((t + c, pmu, sec, slot))
    rnd.shuffle(arrivals)  # type: ignore[attr-defined]
    arrivals.sort(key=lambda a: a[0])
    rows = []
    for t, pmu, sec, slot in arrivals:
        cfg = (CFG_A, CFG_B)[pmu]
        rows += al.add(frame(cfg, S + sec, slot), cfg, now_ns=t)
    rows += al.flush()
    c = al.counters
    assert c.balanced and c.pending == 0
    assert c.reports_in == len(arrivals)
    unique = {(p, s, k) for _, p, s, k in arrivals}
    counted = sum(int(r.n_reports.sum()) for r in rows)
    assert counted == c.reports_in_rows <= len(unique)
    socs = [r.soc for r in rows]
    assert socs == list(range(socs[0], socs[0] + len(socs)))  # in order, no gaps
    if short_delays:
        # the first report filed sets the first second; a report of an earlier second
        # arriving after it is late, so compare per second from the first row on
        first = socs[0]
        kept = {u for u in unique if S + u[1] >= first}
        # (copies of a report may also come after its second completed: late, not double)
        assert c.late_dropped >= sum(1 for _, p, s, k in arrivals if S + s < first)
        assert counted == len(kept)
        assert c.duplicates + c.late_dropped == len(arrivals) - counted
        for row in rows:
            for p in (0, 1):
                slots = sorted({k for (pp, s, k) in kept if pp == p and S + s == row.soc})
                assert row.n_reports[p] == len(slots)
                if slots:
                    z = np.array([value(p + 1, row.soc, k, 0) for k in slots])
                    assert row.vm_v[2 * p] == pytest.approx(np.abs(z).mean(), rel=1e-12)
