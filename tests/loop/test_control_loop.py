"""The control loop on a synthetic linear grid: estimation, control, fallbacks, checkpoints."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from voltsense import ConfigError
from voltsense.control import PlantSpec, make_controller
from voltsense.estimation import build_regressors, seed_from_previous_period
from voltsense.loop import ControlLoop, LoopSettings, MeasurementWindow

PMU = ("S", "A", "B")
INJ = ("A", "B")
# True coefficients: voltage at A and B w.r.t. injections at A and B [pu/kW].
KP = np.array([[0.0010, 0.0006], [0.0006, 0.0015]])
KQ = KP * 0.3


def _grid(p: np.ndarray, q: np.ndarray, v0: np.ndarray) -> np.ndarray:
    """Linear twin: |v| = v0 + Kp p + Kq q at A and B; slack row first."""
    v = v0[:, None] + p @ KP.T + q @ KQ.T
    return np.column_stack([v0, v])


def _seed(p: np.ndarray, q: np.ndarray, v0: np.ndarray, rng: np.random.Generator, model_error=0.0):
    """The LS seed of a previous period on the linear twin, and its regressor layout."""
    vm = _grid(p, q, v0) + rng.normal(0, 1e-5, (len(v0), 3))
    reg = build_regressors(
        vm[:, 1:],
        p,
        q,
        vm_slack_pu=vm[:, 0],
        output_buses=PMU[1:],
        injection_buses=INJ,
        slack_bus="S",
    )
    seed = seed_from_previous_period(reg.H, reg.Gamma, method="sf", model_error=model_error)
    return seed, reg.layout


def _seeded_loop(
    controller="robust", *, settings=None, clock=None, model_error=0.0, shared_a=False
):
    rng = np.random.default_rng(0)
    n = 3000
    p = np.cumsum(rng.normal(0, 0.5, (n, 2)), axis=0)
    q = np.cumsum(rng.normal(0, 0.3, (n, 2)), axis=0)
    v0 = 1.0 + np.cumsum(rng.normal(0, 1e-5, n))
    seed, layout = _seed(p, q, v0, rng, model_error)
    plants = [
        PlantSpec("PV_A", "A", s_kva=30.0, pf_min=0.9, q_control=True, shared_bus=shared_a),
        PlantSpec("PV_B", "B", s_kva=30.0, q_control=False),
    ]
    kwargs = {"xi": 2.0} if controller == "robust" else {}
    loop = ControlLoop(
        plants=plants,
        pmu_buses=PMU,
        injection_buses=INJ,
        controller=make_controller(controller, plants, 2, **kwargs),
        estimator=seed.estimator,
        layout=layout,
        mpp_forecaster=lambda ghi, temp, second: np.array([25.0, 25.0]),
        settings=settings or LoopSettings(period_s=30, window_s=300, v_max_pu=1.04),
        **({"clock": clock} if clock else {}),
    )
    return loop


def _feed(loop, seconds, p, q, v0=1.02, noise=1e-5, seed=1):
    rng = np.random.default_rng(seed)
    n = len(seconds)
    v0s = np.full(n, v0)
    vm = _grid(p, q, v0s) + rng.normal(0, noise, (n, 3))
    loop.ingest(seconds, vm, p, q, np.full(n, 800.0), np.full(n, 25.0))


def test_loop_curtails_to_keep_voltage_below_limit():
    loop = _seeded_loop()
    rng = np.random.default_rng(2)
    p_set = np.array([25.0, 25.0])
    second = 0
    for _ in range(20):
        secs = np.arange(second, second + 30)
        p = np.minimum(p_set, 25.0) + rng.normal(0, 0.3, (30, 2))
        q = np.column_stack([np.full(30, loop.setpoint_q_kvar[0]), np.zeros(30)])
        _feed(loop, secs, p, q)
        second += 30
        record = loop.cycle(second)
        assert not record.fallback
        p_set = record.p_kw
    # At the setpoints the true voltage respects 1.04 pu (the robust margin covers noise).
    v = _grid(p_set[None], np.array([[loop.setpoint_q_kvar[0], 0.0]]), np.array([1.02]))[0, 1:]
    assert np.all(v <= 1.04 + 1e-4)
    # Without control both plants at 25 kW would give 1.02 + 0.04 = 1.06 pu at A: it curtailed.
    assert p_set.sum() < 50.0
    assert loop.counters.cycles == 20 and loop.counters.fallbacks == 0
    # 600 rows: 599 pairs, minus the newest row held back for the next cycle, minus one pair
    # per bridged control sample (19: the last cycle's sample is still held back).
    assert loop.counters.rls_updates == 599 - 1 - 19


def test_stale_data_falls_back_and_keeps_setpoints():
    loop = _seeded_loop()
    secs = np.arange(0, 30)
    _feed(loop, secs, np.full((30, 2), 20.0), np.zeros((30, 2)))
    first = loop.cycle(30)
    assert not first.fallback
    # No data for a minute: the next cycle is stale.
    record = loop.cycle(90)
    assert record.fallback and record.reason == "stale"
    np.testing.assert_array_equal(record.p_kw, first.p_kw)
    assert loop.counters.fallback_reasons == {"stale": 1}


def test_late_cycle_counts_as_deadline_fallback():
    ticks = itertools.count(step=5.0)  # every clock read advances 5 s
    loop = _seeded_loop(settings=LoopSettings(deadline_s=1.0), clock=lambda: next(ticks))
    _feed(loop, np.arange(30), np.full((30, 2), 20.0), np.zeros((30, 2)))
    before = loop.setpoint_p_kw.copy()
    record = loop.cycle(30)
    assert record.fallback and record.reason == "deadline"
    np.testing.assert_array_equal(record.p_kw, before)


def test_nan_dropouts_are_skipped_not_interpolated():
    loop = _seeded_loop()
    p = np.full((30, 2), 20.0)
    p[10:15] = np.nan
    _feed(loop, np.arange(30), p, np.zeros((30, 2)))
    record = loop.cycle(30)
    # 29 differences, minus the newest row (held back: it is this cycle's control sample),
    # minus the 6 that touch the NaN rows.
    assert record.rls_updates == 29 - 1 - 6


def test_duplicates_and_late_rows_are_counted_once():
    window = MeasurementWindow(10, 2, 1)
    ones = np.ones((3, 2))
    assert window.append([1, 2, 3], ones, np.ones((3, 1)), np.ones((3, 1)), 1.0, 1.0) == 3
    assert window.append([3], ones[:1], [[1.0]], [[1.0]], 1.0, 1.0) == 0
    assert window.append([2], ones[:1], [[1.0]], [[1.0]], 1.0, 1.0) == 0
    assert (window.duplicates, window.late, window.n_rows) == (1, 1, 3)


def test_state_restores_estimator_and_setpoints():
    loop = _seeded_loop()
    _feed(loop, np.arange(30), np.full((30, 2), 20.0), np.zeros((30, 2)))
    loop.cycle(30)
    state = loop.state()
    other = _seeded_loop()
    other.restore(state)
    np.testing.assert_allclose(other.estimator.coef, loop.estimator.coef)
    np.testing.assert_array_equal(other.setpoint_p_kw, loop.setpoint_p_kw)


def test_plant_bus_must_be_measured():
    loop = _seeded_loop()
    with pytest.raises(ConfigError, match="injection"):
        ControlLoop(
            plants=[PlantSpec("X", "Z", s_kva=10.0)],
            pmu_buses=PMU,
            injection_buses=INJ,
            controller=loop.controller,
            estimator=loop.estimator,
            layout=loop.layout,
            mpp_forecaster=loop.mpp_forecaster,
            settings=loop.settings,
        )


def test_settings_list_every_problem():
    with pytest.raises(ConfigError) as info:
        LoopSettings(period_s=0, window_s=-1, v_min_pu=1.1, v_max_pu=1.0, confidence=2.0)
    assert len(info.value.problems) == 4


def test_state_carries_the_margin_history():
    from voltsense.control import DisturbanceMargin

    def with_margin():
        loop = _seeded_loop()
        loop.margin = DisturbanceMargin(2, 2, period_s=30.0, min_windows=1)
        return loop

    loop = with_margin()
    rng = np.random.default_rng(3)
    for k in range(6):
        secs = np.arange(30 * k, 30 * (k + 1))
        _feed(loop, secs, 20.0 + rng.normal(0, 2.0, (30, 2)), np.zeros((30, 2)), seed=k)
        loop.cycle(30 * (k + 1))
    other = with_margin()
    other.restore(loop.state())
    kp = np.full((2, 2), 1e-3)
    a = loop.margin.margin(kp, kp * 0.3)
    b = other.margin.margin(kp, kp * 0.3)
    np.testing.assert_allclose(b.upper_pu, a.upper_pu)
    assert b.n_windows == a.n_windows > 0


def test_the_sensor_margin_tightens_both_limits():
    """An allowance for the transducers' ratio error: the loop holds the voltage it
    measures that much inside the limits (the margins it passes on include it)."""
    results = {}
    for margin in (0.0, 0.002):
        loop = _seeded_loop(
            settings=LoopSettings(period_s=30, window_s=300, v_max_pu=1.04, sensor_margin_pu=margin)
        )
        rng = np.random.default_rng(2)
        p_set = np.array([25.0, 25.0])
        second = 0
        for _ in range(10):
            secs = np.arange(second, second + 30)
            p = np.minimum(p_set, 25.0) + rng.normal(0, 0.3, (30, 2))
            q = np.column_stack([np.full(30, loop.setpoint_q_kvar[0]), np.zeros(30)])
            _feed(loop, secs, p, q)
            second += 30
            record = loop.cycle(second)
            p_set = record.p_kw
        results[margin] = (record, p_set, loop.setpoint_q_kvar[0])
    rec0, p0, _ = results[0.0]
    rec2, p2, q2 = results[0.002]
    np.testing.assert_allclose(rec2.margin_upper_pu - rec0.margin_upper_pu, 0.002, atol=5e-4)
    np.testing.assert_allclose(rec2.margin_lower_pu - rec0.margin_lower_pu, 0.002, atol=5e-4)
    v = _grid(p2[None], np.array([[q2, 0.0]]), np.array([1.02]))[0, 1:]
    assert np.all(v <= 1.038 + 1e-4) and p2.sum() < p0.sum()
    with pytest.raises(ConfigError, match="sensor_margin_pu"):
        LoopSettings(sensor_margin_pu=-0.001)


def test_building_a_loop_loads_the_rls_kernel(monkeypatch) -> None:
    import voltsense.loop.control_loop as control_loop

    calls: list[int] = []
    monkeypatch.setattr(control_loop, "load_kernel", lambda: calls.append(1) or True)
    _seeded_loop()
    assert calls == [1]  # when it is built, not in its first cycle


def _loop_with_constant_pf_at_b(plant_at_b: bool):
    """A seed in which B's P and Q move in a fixed ratio (a load at constant power factor):
    the seed cannot tell B's Kp from its Kq."""
    rng = np.random.default_rng(4)
    n = 3000
    p = np.cumsum(rng.normal(0, 0.5, (n, 2)), axis=0)
    q = np.cumsum(rng.normal(0, 0.3, (n, 2)), axis=0)
    q[:, 1] = 0.33 * p[:, 1] + rng.normal(0, 0.01, n)
    seed, layout = _seed(p, q, np.full(n, 1.0), rng)
    plants = [PlantSpec("PV_A", "A", s_kva=30.0, pf_min=0.9, q_control=True)]
    if plant_at_b:
        plants.append(PlantSpec("PV_B", "B", s_kva=30.0, q_control=False))
    return ControlLoop(
        plants=plants,
        pmu_buses=PMU,
        injection_buses=INJ,
        controller=make_controller("robust", plants, len(plants), xi=float(len(plants))),
        estimator=seed.estimator,
        layout=layout,
        mpp_forecaster=lambda ghi, temp, second: np.full(len(plants), 25.0),
        settings=LoopSettings(period_s=30, window_s=300, v_max_pu=1.04),
    )


@pytest.mark.parametrize("plant_at_b", [False, True])
def test_sign_bound_leaves_a_controllable_plants_bus_to_the_estimator(plant_at_b: bool) -> None:
    loop = _loop_with_constant_pf_at_b(plant_at_b)
    assert [pair.wrt_bus for pair in loop.collinear] == ["B"]
    rng = np.random.default_rng(5)
    p = np.column_stack([np.full(30, 20.0), 10.0 + rng.normal(0, 0.5, 30)])
    q = np.column_stack([np.zeros(30), 0.33 * p[:, 1]])
    _feed(loop, np.arange(30), p, q)
    record = loop.cycle(30)
    b = loop.layout.p_buses.index("B")
    kp, kp_hw = record.kp_pu_per_kw[:, b], record.dkp_pu_per_kw[:, b]
    if plant_at_b:
        # the loop moves its own plant: the controller gets the estimator's separate Kp
        assert loop.collinear_bounded == ()
        assert not np.allclose(kp, kp_hw)
    else:
        # a load's bus: the segment [0, c+] of its combination, midpoint ± half
        assert [pair.wrt_bus for pair in loop.collinear_bounded] == ["B"]
        np.testing.assert_allclose(kp, kp_hw)
        assert np.all(kp > 0)


def test_decoupled_readout_carries_the_model_error() -> None:
    """The loop reads a decoupled estimator out in the power basis; its half-widths carry the
    estimator's model error there, as the estimator's own ``half_width`` does."""
    records = {}
    for eps in (0.0, 0.05):
        loop = _seeded_loop(model_error=eps)
        assert loop.decoupling.active
        rng = np.random.default_rng(4)
        p = 20.0 + rng.normal(0, 0.5, (30, 2))
        q = rng.normal(0, 0.3, (30, 2))
        _feed(loop, np.arange(30), p, q)
        records[eps] = loop.cycle(30)
    z = 2.5758293035489004
    base, wide = records[0.0], records[0.05]
    np.testing.assert_allclose(wide.kp_pu_per_kw, base.kp_pu_per_kw)
    expected = np.hypot(base.dkp_pu_per_kw, z * 0.05 * base.kp_pu_per_kw)
    np.testing.assert_allclose(wide.dkp_pu_per_kw, expected, rtol=1e-9)


class _Recording:
    """A controller wrapper that keeps the inputs of every solve."""

    def __init__(self, inner):
        self.inner = inner
        self.inputs = []

    def __getattr__(self, name):
        return getattr(self.inner, name)

    def solve(self, inputs):
        self.inputs.append(inputs)
        return self.inner.solve(inputs)


def _run_with_generator_at_a(shared_a: bool, cycles: int = 20):
    """Closed loop on the linear twin with an uncontrolled 12-kW generator beside PV_A: the
    PMU at A measures the sum. Returns the loop, its recorded inputs and the true voltages
    at the last setpoints."""
    loop = _seeded_loop("nonrobust", shared_a=shared_a)
    loop.controller = recording = _Recording(loop.controller)
    rng = np.random.default_rng(2)
    other = np.array([12.0, 0.0])
    second = 0
    records = []
    for _ in range(cycles):
        secs = np.arange(second, second + 30)
        plant = np.minimum(loop.setpoint_p_kw, 25.0) + rng.normal(0, 0.05, (30, 2))
        q = np.column_stack([np.full(30, loop.setpoint_q_kvar[0]), np.zeros(30)])
        _feed(loop, secs, plant + other, q)
        second += 30
        records.append(loop.cycle(second))
        assert not records[-1].fallback
    plant = np.minimum(loop.setpoint_p_kw, 25.0)
    q_set = np.array([[loop.setpoint_q_kvar[0], 0.0]])
    v = _grid((plant + other)[None], q_set, np.array([1.02]))[0, 1:]
    return records, recording.inputs, v


def test_a_shared_bus_plant_starts_from_its_setpoint_not_the_bus_measurement() -> None:
    records, inputs, v = _run_with_generator_at_a(shared_a=True)
    # PV_A's output is the setpoint in force (below the 25-kW forecast here), not the
    # bus's 12 kW more; PV_B, alone on its bus, is its measurement (setpoint + noise).
    first = inputs[0]
    assert first.p_meas_kw[0] == 25.0 and first.q_meas_kvar[0] == 0.0  # uncurtailed start
    for before, now in zip(records[:-1], inputs[1:], strict=True):
        assert before.p_kw[0] < 25.0
        assert now.p_meas_kw[0] == before.p_kw[0]
        assert now.q_meas_kvar[0] == before.q_kvar[0]
        assert now.p_meas_kw[1] != before.p_kw[1]
        assert abs(now.p_meas_kw[1] - min(25.0, before.p_kw[1])) < 0.3
    # The loop holds the limit at the true voltages (0.6e-4 pu below it here).
    assert v.max() <= 1.04


def test_a_shared_bus_read_as_the_plant_overshoots_the_limit() -> None:
    """The same grid with the bus's measurement taken as the plant's output: the 12 kW of
    the other generator look like curtailment already made, and the voltage stays above the
    limit (what rural feeders showed before PlantSpec.shared_bus)."""
    _, inputs, v = _run_with_generator_at_a(shared_a=False)
    assert inputs[-1].p_meas_kw[0] > 12.0
    assert v.max() > 1.04 + 2e-3


class _RecordingOut(_Recording):
    def solve(self, inputs):
        out = super().solve(inputs)
        self.outputs = [*getattr(self, "outputs", []), out]
        return out


def test_reactive_probes_move_a_four_quadrant_plant_towards_absorption() -> None:
    settings = LoopSettings(
        period_s=30, window_s=300, v_max_pu=1.04, probe_share=0.5, probe_q_depth=0.3, probe_seed=3
    )
    loop = _seeded_loop("nonrobust", settings=settings)
    loop.controller = recording = _RecordingOut(loop.controller)
    rng = np.random.default_rng(2)
    second, records = 0, []
    for _ in range(30):
        secs = np.arange(second, second + 30)
        p = np.minimum(loop.setpoint_p_kw, 25.0) + rng.normal(0, 0.05, (30, 2))
        q = np.column_stack([np.full(30, loop.setpoint_q_kvar[0]), np.zeros(30)])
        _feed(loop, secs, p, q)
        second += 30
        records.append(loop.cycle(second))
    plant = loop.plants[0]
    moved = 0
    for rec, out in zip(records, recording.outputs, strict=True):
        assert rec.q_kvar[1] == 0.0  # a P-only plant is never probed in Q
        p = min(rec.p_kw[0], 25.0)
        cap = min(plant.zeta * p, np.sqrt(plant.s_kva**2 - p**2))
        assert rec.q_kvar[0] >= -cap - 1e-9  # never beyond the capability
        if rec.q_kvar[0] != out.q_kvar[0]:
            moved += 1
            expected = max(out.q_kvar[0] - 0.3 * cap, -cap)
            assert rec.q_kvar[0] == pytest.approx(min(out.q_kvar[0], expected))
            assert rec.q_kvar[0] < out.q_kvar[0]  # towards absorption only
    assert moved == loop.counters.q_probes > 5
    with pytest.raises(ConfigError, match="probe_q_depth"):
        LoopSettings(probe_q_depth=1.5)
