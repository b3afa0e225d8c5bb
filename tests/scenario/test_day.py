"""The built day: reproducibility, layout, and the open-loop voltages it produces."""

from __future__ import annotations

import dataclasses
import datetime as dt
from typing import Any

import numpy as np
import pandas as pd
import pytest

from tests.scenario.helpers import cigre_net, desl_net, snapshot_vm
from voltsense.errors import ConfigError
from voltsense.scenario import DayInputs, Scenario, build_day, build_series, load_scenario, with_pv

SERIES = ("p_kw", "q_kvar", "vm_slack_pu", "ghi", "temp_air", "wind_speed", "p_mpp_kw")


def _open_loop(inputs: DayInputs, which: str = "day") -> tuple[np.ndarray, np.ndarray]:
    ser = getattr(inputs, which)
    return with_pv(
        ser.p_kw,
        ser.q_kvar,
        p_pv_kw=ser.p_mpp_kw,
        q_pv_kvar=np.zeros_like(ser.p_mpp_kw),
        bus_index=inputs.plant_bus_index,
    )


def test_layout(desl_day: DayInputs) -> None:
    d = desl_day
    assert d.bus_names == tuple(f"B{k:02d}" for k in range(1, 15))
    assert [p.name for p in d.plants] == ["PV1", "PV2"]
    assert d.plant_bus_index.tolist() == [10, 8]
    for ser, date in ((d.day, dt.date(2022, 7, 18)), (d.previous, dt.date(2022, 7, 17))):
        assert ser.date == date
        assert len(ser.index) == 86400 and str(ser.index.tz) == "UTC"
        assert ser.index[0] == pd.Timestamp(date, tz="UTC")
        assert ser.p_kw.shape == ser.q_kvar.shape == (86400, 14)
        assert ser.p_mpp_kw.shape == (86400, 2)
        for name in SERIES:
            a = getattr(ser, name)
            assert a.shape[0] == 86400 and not a.flags.writeable and np.all(np.isfinite(a))
        # zeros where there is nothing; loads consume
        busy = [2, 4, 13]  # B03, B05, B14
        idle = [k for k in range(14) if k not in busy]
        assert np.all(ser.p_kw[:, idle] == 0) and np.all(ser.q_kvar[:, idle] == 0)
        assert np.all(ser.p_kw[:, [2, 13]] < 0)
        assert np.all(ser.p_mpp_kw >= 0) and np.all(ser.p_mpp_kw <= [21.0, 27.0])
    frame = d.day.to_frame()
    assert list(frame.columns[:4]) == ["vm_slack_pu", "ghi", "temp_air", "wind_speed"]
    assert frame["p_kw.B03"].equals(pd.Series(d.day.p_kw[:, 2], index=d.day.index, name="p_kw.B03"))


def test_same_seed_same_day_bit_for_bit(desl: Scenario, desl_day: DayInputs) -> None:
    again = build_day(desl)
    for which in ("day", "previous"):
        a, b = getattr(desl_day, which), getattr(again, which)
        for name in SERIES:
            assert np.array_equal(getattr(a, name), getattr(b, name)), (which, name)
        assert a.index.equals(b.index)


def test_different_seed_different_day(desl: Scenario, desl_day: DayInputs) -> None:
    other = build_series(dataclasses.replace(desl, seed=desl.seed + 1), desl.time.date)
    for name in ("p_kw", "q_kvar", "vm_slack_pu"):
        assert not np.array_equal(getattr(other, name), getattr(desl_day.day, name)), name
    # clear sky: the weather does not depend on the seed
    assert np.array_equal(other.ghi, desl_day.day.ghi)
    noon = ["weather.sky=cloudy", "time.start_s=36000", "time.duration_s=10800"]
    c1 = build_series(load_scenario(overrides=noon), desl.time.date)
    c2 = build_series(load_scenario(overrides=[*noon, "seed=1"]), desl.time.date)
    clear = desl_day.day.ghi[36000:46800]
    assert not np.array_equal(c1.ghi, c2.ghi)
    assert c1.ghi.sum() < 0.95 * clear.sum()
    assert np.all(c1.ghi <= clear * 1.16)


def test_the_previous_day_is_built_like_a_day(desl: Scenario, desl_day: DayInputs) -> None:
    # the 'previous' of a scenario dated D+1 is the 'day' of the same scenario dated D
    later = dataclasses.replace(
        desl, time=dataclasses.replace(desl.time, date=dt.date(2022, 7, 19))
    )
    prev = build_series(later, dt.date(2022, 7, 18))
    for name in SERIES:
        assert np.array_equal(getattr(prev, name), getattr(desl_day.day, name)), name
    assert not np.array_equal(desl_day.previous.p_kw, desl_day.day.p_kw)


def test_a_window_is_a_slice_of_the_day(desl: Scenario, desl_day: DayInputs) -> None:
    s = load_scenario(overrides=["time.start_s=39600", "time.duration_s=1800"])
    w = build_series(s, s.time.date)
    sl = slice(39600, 41400)
    assert w.index.equals(desl_day.day.index[sl])
    for name in SERIES:
        assert np.allclose(
            getattr(w, name), getattr(desl_day.day, name)[sl], rtol=1e-12, atol=1e-12
        ), name


def test_adding_a_load_changes_nothing_else(desl: Scenario, desl_day: DayInputs) -> None:
    extra = dataclasses.replace(
        desl, load=(*desl.load, dataclasses.replace(desl.load[0], name="L3", bus="B12"))
    )
    s = build_series(extra, desl.time.date)
    base = desl_day.day
    assert np.array_equal(s.vm_slack_pu, base.vm_slack_pu)
    assert np.array_equal(s.p_kw[:, 2], base.p_kw[:, 2])
    assert np.array_equal(s.p_kw[:, 4], base.p_kw[:, 4])
    assert np.all(s.p_kw[:, 11] < 0)


def test_bus_names_order_is_honoured(desl: Scenario, desl_day: DayInputs) -> None:
    names = tuple(reversed(desl.bus_names))
    s = build_series(desl, desl.time.date, bus_names=names)
    assert np.array_equal(s.p_kw[:, ::-1], desl_day.day.p_kw)
    with pytest.raises(ConfigError, match=r"'B11'.*not in the network's bus_names"):
        build_series(desl, desl.time.date, bus_names=tuple(b for b in names if b != "B11"))


def test_with_pv_adds_at_plant_buses_and_leaves_inputs(desl_day: DayInputs) -> None:
    ser = desl_day.day
    p, q = with_pv(
        ser.p_kw[40000],
        ser.q_kvar[40000],
        p_pv_kw=[5.0, 7.0],
        q_pv_kvar=[0, -2],
        bus_index=desl_day.plant_bus_index,
    )
    assert p[10] == ser.p_kw[40000, 10] + 5 and p[8] == ser.p_kw[40000, 8] + 7
    assert q[8] == ser.q_kvar[40000, 8] - 2 and q[10] == ser.q_kvar[40000, 10]
    assert not ser.p_kw.flags.writeable  # untouched, still read-only


def _check_snapshots(
    inputs: DayInputs,
    net_bus: tuple[Any, dict[str, int]],
    feeder: str,
    hours_high: tuple[float, ...],
    hours_low: tuple[float, ...],
) -> None:
    net, bus = net_bus
    p, q = _open_loop(inputs)
    ser = inputs.day
    k_feeder = inputs.bus_names.index(feeder)
    for h in hours_high:
        t = int(h * 3600)
        vm = snapshot_vm(net, bus, inputs.bus_names, p[t], q[t], float(ser.vm_slack_pu[t]))
        assert vm[k_feeder] > 1.04, (h, vm[k_feeder])
        assert vm.min() > 0.96
    for h in hours_low:
        t = int(h * 3600)
        vm = snapshot_vm(net, bus, inputs.bus_names, p[t], q[t], float(ser.vm_slack_pu[t]))
        assert vm.min() > 0.96 and vm.max() < 1.04, (h, vm)


def test_desl_open_loop_violates_1_04_at_midday_by_pandapower(desl_day: DayInputs) -> None:
    _check_snapshots(
        desl_day,
        desl_net(),
        "B11",
        hours_high=(9.5, 10.5, 11.5, 12.5),
        hours_low=(2.0, 6.0, 17.5, 19.5, 21.0),
    )


def test_cigre_open_loop_violates_1_04_at_midday_by_pandapower(cigre_day: DayInputs) -> None:
    _check_snapshots(
        cigre_day, cigre_net(), "Bus R15", hours_high=(10.0, 11.5, 13.0), hours_low=(2.0, 19.5)
    )


@pytest.mark.slow
@pytest.mark.parametrize("fixture", ["desl_day", "cigre_day"])
def test_open_loop_day_over_1_04_for_hours_never_under_0_96(
    fixture: str, request: pytest.FixtureRequest
) -> None:
    networks = pytest.importorskip("voltsense.networks")
    inputs: DayInputs = request.getfixturevalue(fixture)
    net = networks.desl_microgrid() if fixture == "desl_day" else networks.cigre_lv_residential()
    assert net.bus_names == inputs.bus_names
    for which in ("day", "previous"):
        p, q = _open_loop(inputs, which)
        vm = net.power_flow(p, q, vm_slack_pu=getattr(inputs, which).vm_slack_pu).vm_pu
        above_h = np.sum((vm > 1.04).any(axis=1)) / 3600
        assert above_h > 4.0, (which, above_h)  # a substantial part of the day
        assert vm.min() > 0.96
        assert vm[:, 0].max() < 1.04  # the slack itself stays inside the limits
