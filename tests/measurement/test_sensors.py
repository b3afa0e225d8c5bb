"""Sensor model: class statistics, P and Q from V and I errors, increments, dropouts."""

from __future__ import annotations

import dataclasses
import datetime as dt
import itertools

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from voltsense.errors import ConfigError, InputDataError
from voltsense.measurement.sensors import SensorModel
from voltsense.scenario import MeasurementSettings, load_scenario

MIN = np.pi / (180 * 60)  # one minute of arc [rad]
N_BUS = 301
BUSES = tuple(f"N{k:03d}" for k in range(N_BUS))  # N000 is the slack


def _model(
    *, pmu: int = 300, inj: int = 300, seed: int = 1, key: str = "d", **changes: object
) -> SensorModel:
    base = MeasurementSettings()
    nested = {k: v for k, v in changes.items() if k in ("voltage", "current", "weather")}
    flat = {k: v for k, v in changes.items() if k not in nested}
    settings_ = dataclasses.replace(base, **flat, **nested)
    return SensorModel(
        bus_names=BUSES,
        pmu_buses=BUSES[1 : pmu + 1],
        injection_buses=BUSES[1 : inj + 1],
        settings=settings_,
        seed=seed,
        key=key,
    )


def _true(t: int, *, p_kw: float = 10.0, q_kvar: float = 0.0) -> tuple[np.ndarray, ...]:
    rng = np.random.default_rng(0)
    vm = 1.0 + 0.02 * rng.random((t, N_BUS))
    va = -2.0 * rng.random((t, N_BUS))
    p = np.full((t, N_BUS), p_kw)
    q = np.full((t, N_BUS), q_kvar)
    return vm, va, p, q


def _share(share: float) -> dict[str, object]:
    return {
        "voltage": dataclasses.replace(MeasurementSettings().voltage, noise_share=share),
        "current": dataclasses.replace(MeasurementSettings().current, noise_share=share),
    }


@pytest.mark.parametrize("reporting", ["average", "decimate"])
def test_voltage_errors_have_the_class_statistics(reporting: str) -> None:
    m = _model(reporting=reporting, **_share(0.5))
    vm, va, p, q = _true(2000)
    out = m.measure(vm, va, p, q)
    ratio = out.vm_pu / vm[:, 1:] - 1.0
    phase = np.radians(out.va_degree - va[:, 1:])
    sigma_r, sigma_p = 0.002 / 3, 10 * MIN / 3  # class 0.2: 0.2 %, 10 min at 3 sigma
    reduce = np.sqrt(10) if reporting == "average" else 1.0
    # white part: within each sensor, over time
    assert np.mean(ratio.std(axis=0)) == pytest.approx(sigma_r * np.sqrt(0.5) / reduce, rel=0.03)
    assert np.mean(phase.std(axis=0)) == pytest.approx(sigma_p * np.sqrt(0.5) / reduce, rel=0.03)
    # fixed part: across sensors
    assert ratio.mean(axis=0).std() == pytest.approx(sigma_r * np.sqrt(0.5), rel=0.12)
    assert phase.mean(axis=0).std() == pytest.approx(sigma_p * np.sqrt(0.5), rel=0.12)
    assert np.allclose(ratio.mean(axis=0), m.biases.voltage_ratio[:300], atol=5 * sigma_r / 40)


def test_three_sigma_at_the_class_limit_per_report() -> None:
    # decimation keeps one 100-ms report: its total error is the class's
    m = _model(reporting="decimate", **_share(0.5))
    vm, va, p, q = _true(400)
    out = m.measure(vm, va, p, q)
    ratio = (out.vm_pu / vm[:, 1:] - 1.0).ravel()
    assert ratio.std() == pytest.approx(0.002 / 3, rel=0.1)
    assert np.mean(np.abs(ratio) > 0.002) == pytest.approx(0.0027, abs=0.002)
    # current transducers: class 0.5 (0.5 %, 30 min) shows in P at unity power factor
    p_err = (out.p_kw / p[:, 1:] - 1.0).ravel()
    assert p_err.std() == pytest.approx(np.hypot(0.002, 0.005) / 3, rel=0.1)


def test_p_and_q_follow_from_the_v_and_i_errors_exactly() -> None:
    m = _model(**_share(0.0))  # biases only: the errors are known exactly
    vm, va, p, q = _true(3, p_kw=8.0, q_kvar=-3.0)
    out = m.measure(vm, va, p, q)
    b = m.biases
    s_true = p[:, 1:] + 1j * q[:, 1:]
    factor = (
        (1 + b.voltage_ratio)
        * (1 + b.current_ratio)
        * np.exp(1j * (b.voltage_phase_rad - b.current_phase_rad))
    )
    s_expected = s_true * factor
    assert np.allclose(out.p_kw, s_expected.real, rtol=0, atol=1e-12)
    assert np.allclose(out.q_kvar, s_expected.imag, rtol=0, atol=1e-12)
    assert np.allclose(out.vm_pu, vm[:, 1:] * (1 + b.voltage_ratio), rtol=0, atol=1e-14)


def test_p_and_q_error_statistics_from_v_and_i_classes() -> None:
    m = _model(**_share(1.0), reporting="decimate")  # white noise only
    vm, va, p, q = _true(3000, p_kw=10.0, q_kvar=0.0)
    out = m.measure(vm, va, p, q)
    p_rel = out.p_kw / 10.0 - 1.0
    q_rel = out.q_kvar / 10.0
    # first order: dP/P = eps_V + eps_I, dQ/P = delta_V - delta_I
    assert p_rel.std() == pytest.approx(np.hypot(0.002, 0.005) / 3, rel=0.03)
    assert q_rel.std() == pytest.approx(np.hypot(10 * MIN, 30 * MIN) / 3, rel=0.03)
    assert abs(p_rel.mean()) < 1e-4 and abs(q_rel.mean()) < 1e-4
    # a pure reactive injection: the phase error leaks into P
    out_q = _model(**_share(1.0), reporting="decimate").measure(*_true(3000, p_kw=0.0, q_kvar=10.0))
    assert (out_q.p_kw / 10.0).std() == pytest.approx(np.hypot(10 * MIN, 30 * MIN) / 3, rel=0.03)


@settings(max_examples=25, deadline=None)
@given(
    cuts=st.lists(st.integers(1, 199), max_size=12, unique=True),
    singles=st.lists(st.integers(0, 199), max_size=5, unique=True),
)
def test_increments_give_the_same_numbers_as_all_at_once(
    cuts: list[int], singles: list[int]
) -> None:
    kw = {"dropout_rate": 0.05, "dropout_mean_s": 3.0}
    vm, va, p, q = _true(200)
    vm, va, p, q = (a[:, :12] for a in (vm, va, p, q))
    names = BUSES[:12]

    def model() -> SensorModel:
        return SensorModel(
            bus_names=names,
            pmu_buses=names[:7],
            injection_buses=names[4:12],
            settings=dataclasses.replace(MeasurementSettings(), **kw),
            seed=9,
            key="x",
        )

    whole = model().measure(vm, va, p, q)
    inc = model()
    edges = sorted({0, 200, *cuts, *singles, *[s + 1 for s in singles if s < 199]})
    rows: list[tuple[np.ndarray, ...]] = []
    for a, b in itertools.pairwise(edges):
        if b - a == 1 and a in singles:  # one second as 1-D rows
            r = inc.measure(vm[a], va[a], p[a], q[a])
            assert r.vm_pu.shape == (7,) and r.start == a
            rows.append(tuple(x[None, :] for x in (r.vm_pu, r.va_degree, r.p_kw, r.q_kvar)))
        else:
            r = inc.measure(vm[a:b], va[a:b], p[a:b], q[a:b])
            assert r.start == a and r.n_steps == b - a
            rows.append((r.vm_pu, r.va_degree, r.p_kw, r.q_kvar))
    assert inc.position == 200
    for k, name in enumerate(("vm_pu", "va_degree", "p_kw", "q_kvar")):
        got = np.vstack([r[k] for r in rows])
        assert np.array_equal(got, getattr(whole, name), equal_nan=True), name


def test_true_arrays_are_never_altered() -> None:
    vm, va, p, q = _true(50)
    copies = [a.copy() for a in (vm, va, p, q)]
    for a in (vm, va, p, q):
        a.flags.writeable = False  # read-only inputs are fine
    out = _model(dropout_rate=0.2).measure(vm, va, p, q)
    for a, c in zip((vm, va, p, q), copies, strict=True):
        assert np.array_equal(a, c)
    assert not out.vm_pu.flags.writeable and not np.shares_memory(out.vm_pu, vm)


def test_dropouts_rate_bursts_and_whole_devices() -> None:
    m = _model(pmu=100, inj=100, dropout_rate=0.05, dropout_mean_s=4.0)
    vm, va, p, q = _true(4000)
    out = m.measure(vm, va, p, q)
    lost = np.isnan(out.vm_pu)
    assert lost.mean() == pytest.approx(0.05, abs=0.01)
    # a device loses all its channels at once
    assert np.array_equal(lost, np.isnan(out.p_kw)) and np.array_equal(lost, np.isnan(out.q_kvar))
    assert np.array_equal(lost, np.isnan(out.va_degree))
    # bursts: mean run length near the configured mean (overlaps make runs a bit longer)
    runs = []
    for col in lost.T:
        edges = np.diff(np.r_[0, col.astype(int), 0])
        runs += list(np.flatnonzero(edges == -1) - np.flatnonzero(edges == 1))
    assert 3.5 < np.mean(runs) < 5.0


def test_ideal_sensors_measure_the_truth() -> None:
    m = _model(errors=False, dropout_rate=0.3)
    vm, va, p, q = _true(20, p_kw=5.0, q_kvar=2.0)
    out = m.measure(vm, va, p, q)
    assert np.allclose(out.vm_pu, vm[:, 1:], rtol=0, atol=1e-14)
    assert np.allclose(out.va_degree, va[:, 1:], rtol=0, atol=1e-12)
    assert np.allclose(out.p_kw, 5.0, atol=1e-12) and np.allclose(out.q_kvar, 2.0, atol=1e-12)


def test_days_share_biases_not_noise() -> None:
    s = load_scenario()
    day = SensorModel.from_scenario(s)
    prev = SensorModel.from_scenario(s, date=dt.date(2022, 7, 17))
    other_seed = SensorModel.from_scenario(dataclasses.replace(s, seed=1))
    assert np.array_equal(day.biases.voltage_ratio, prev.biases.voltage_ratio)
    assert not np.array_equal(day.biases.voltage_ratio, other_seed.biases.voltage_ratio)
    assert day.voltage_buses == ("B01", "B03", "B05", "B07", "B09", "B11", "B13", "B14")
    vm = np.ones((10, 14))
    zeros = np.zeros((10, 14))
    a = day.measure(vm, zeros, zeros + 1, zeros)
    b = prev.measure(vm, zeros, zeros + 1, zeros)
    assert a.vm_pu.shape == (10, 7) and a.p_kw.shape == (10, 5)
    assert not np.array_equal(a.vm_pu, b.vm_pu)
    again = SensorModel.from_scenario(s).measure(vm, zeros, zeros + 1, zeros)
    assert np.array_equal(a.vm_pu, again.vm_pu)


def test_weather_measurements() -> None:
    m = _model()
    ghi = np.full(20000, 800.0)
    w = m.measure_weather(ghi, np.full(20000, 25.0))
    rel = w.ghi / 800 - 1
    assert rel.std() == pytest.approx(0.02 / 3 * np.sqrt(0.5), rel=0.05)
    assert w.temp_air.std() == pytest.approx(0.3 / 3 * np.sqrt(0.5), rel=0.05)
    night = m.measure_weather(np.zeros(5), np.zeros(5))
    assert np.all(night.ghi == 0) and night.start == 20000
    # the weather stream is independent of the electrical one
    m2 = _model()
    m2.measure(*_true(7))
    assert np.array_equal(m2.measure_weather(ghi, np.full(20000, 25.0)).ghi, w.ghi)


def test_bad_input_is_rejected_with_shapes() -> None:
    m = _model()
    vm, va, p, q = _true(4)
    with pytest.raises(InputDataError, match=r"p_kw: expected shape \(T, 301\)"):
        m.measure(vm, va, p[:, :5], q)
    with pytest.raises(InputDataError, match="same shape"):
        m.measure(vm, va[:3], p, q)
    with pytest.raises(ConfigError, match="'X1'"):
        SensorModel(
            bus_names=BUSES,
            pmu_buses=("X1",),
            injection_buses=(),
            settings=MeasurementSettings(),
            seed=0,
        )
