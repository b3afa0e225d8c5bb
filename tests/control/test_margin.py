"""The online disturbance margin: excursions, removal of the plants' own effect, buffer."""

from __future__ import annotations

import numpy as np
import pytest

from voltsense.control import DisturbanceMargin, excursions
from voltsense.errors import ConfigError, InputDataError


def _naive(w: np.ndarray, lag: int, kind: str) -> tuple[np.ndarray, np.ndarray]:
    t_len = w.shape[0]
    up = np.full((t_len - lag, w.shape[1]), np.nan)
    down = up.copy()
    for t in range(t_len - lag):
        window = w[t : t + lag + 1]
        for i in range(w.shape[1]):
            ends = window[[0, -1], i] if kind == "end" else window[:, i]
            if np.isnan(ends).any():
                continue
            if kind == "max":
                up[t, i] = window[1:, i].max() - window[0, i]
                down[t, i] = window[0, i] - window[1:, i].min()
            else:
                up[t, i] = window[-1, i] - window[0, i]
                down[t, i] = -up[t, i]
    return up, down


@pytest.mark.parametrize("kind", ["max", "end"])
@pytest.mark.parametrize("lag", [1, 2, 5, 30])
def test_excursions_match_a_naive_loop(kind: str, lag: int) -> None:
    rng = np.random.default_rng(lag)
    w = np.cumsum(rng.normal(size=(200, 3)), axis=0)
    w[rng.random(w.shape) < 0.02] = np.nan
    up, down = excursions(w, lag, excursion=kind)  # type: ignore[arg-type]
    ref_up, ref_down = _naive(w, lag, kind)
    np.testing.assert_allclose(up, ref_up, equal_nan=True)
    np.testing.assert_allclose(down, ref_down, equal_nan=True)


def test_ramp_margin_is_the_ramp_over_one_period() -> None:
    dm = DisturbanceMargin(2, 1, method="raw", period_s=30.0, min_windows=10)
    t = np.arange(600)
    v = np.stack([1.0 + 1e-5 * t, 1.0 - 2e-5 * t], axis=1)
    dm.update(v, np.zeros((600, 1)), np.zeros((600, 1)))
    m = dm.margin()
    np.testing.assert_allclose(m.upper_pu, [30e-5, 0.0], atol=1e-12)
    np.testing.assert_allclose(m.lower_pu, [0.0, 60e-5], atol=1e-12)
    assert m.n_windows == 570


def test_plants_own_steps_are_removed() -> None:
    """A controller moving its plants by large steps does not inflate the margin: with the
    true coefficients the margin equals that of the disturbance alone; raw changes do not."""
    rng = np.random.default_rng(1)
    n_t, n_meas, n_pv = 3600, 3, 2
    disturbance = np.cumsum(rng.normal(0.0, 2e-5, (n_t, n_meas)), axis=0)
    p = np.repeat(rng.uniform(0.0, 25.0, (n_t // 30, n_pv)), 30, axis=0)  # a step each period
    q = np.repeat(rng.uniform(-5.0, 5.0, (n_t // 30, n_pv)), 30, axis=0)
    kp = rng.uniform(1e-3, 3e-3, (n_meas, n_pv))
    kq = rng.uniform(-1e-4, 5e-4, (n_meas, n_pv))
    v = 1.02 + disturbance + p @ kp.T + q @ kq.T

    def margin(method: str, series: np.ndarray, pp: np.ndarray, qq: np.ndarray):
        dm = DisturbanceMargin(n_meas, n_pv, method=method)  # type: ignore[arg-type]
        for k in range(n_t):  # one sample per second, as the loop feeds it
            dm.update(series[k], pp[k], qq[k])
        return dm.margin(kp, kq)

    zeros = np.zeros_like(p)
    explained = margin("unexplained", v, p, q)
    alone = margin("raw", 1.02 + disturbance, zeros, zeros)
    raw = margin("raw", v, p, q)
    np.testing.assert_allclose(explained.upper_pu, alone.upper_pu, atol=1e-12)
    np.testing.assert_allclose(explained.lower_pu, alone.lower_pu, atol=1e-12)
    assert np.all(raw.upper_pu > 3 * alone.upper_pu)


def test_quantile_of_a_known_distribution() -> None:
    """White noise of σ: the end-of-period change is N(0, 2σ²); its 0.9 quantile ≈ 1.2816·√2σ."""
    rng = np.random.default_rng(2)
    sigma = 1e-4
    v = 1.0 + rng.normal(0.0, sigma, (20000, 1))
    dm = DisturbanceMargin(1, 0, method="raw", excursion="end", quantile=0.9, horizon_s=20000)
    dm.update(v, np.zeros((20000, 0)), np.zeros((20000, 0)))
    m = dm.margin()
    assert m.upper_pu[0] == pytest.approx(1.2816 * np.sqrt(2) * sigma, rel=0.03)
    assert m.lower_pu[0] == pytest.approx(1.2816 * np.sqrt(2) * sigma, rel=0.03)


def test_ring_buffer_keeps_the_horizon_and_blocks_equal_rows() -> None:
    rng = np.random.default_rng(3)
    v = 1.0 + np.cumsum(rng.normal(0, 1e-4, (500, 2)), axis=0)
    p = rng.uniform(0, 10, (500, 1))
    q = np.zeros((500, 1))
    kp, kq = np.full((2, 1), 1e-3), np.zeros((2, 1))
    a = DisturbanceMargin(2, 1, horizon_s=120, period_s=10, min_windows=5)
    for k in range(500):
        a.update(v[k], p[k], q[k])
    b = DisturbanceMargin(2, 1, horizon_s=120, period_s=10, min_windows=5)
    b.update(v[:250], p[:250], q[:250])
    b.update(v[250:], p[250:], q[250:])
    c = DisturbanceMargin(2, 1, horizon_s=120, period_s=10, min_windows=5)
    c.update(v[-130:], p[-130:], q[-130:])
    for other in (b, c):
        np.testing.assert_array_equal(a.history()[0], other.history()[0])
        np.testing.assert_array_equal(a.margin(kp, kq).upper_pu, other.margin(kp, kq).upper_pu)
    assert a.history()[0].shape == (130, 2)
    np.testing.assert_array_equal(a.history()[0], v[-130:])


def test_off_is_zero_and_initial_margin_before_enough_windows() -> None:
    off = DisturbanceMargin(2, 1, method="off")
    off.update(np.ones((100, 2)) * 1.05, np.ones((100, 1)), np.ones((100, 1)))
    np.testing.assert_array_equal(off.margin().upper_pu, [0.0, 0.0])
    young = DisturbanceMargin(2, 1, initial_margin_pu=0.002, min_windows=60)
    young.update(np.ones((50, 2)), np.ones((50, 1)), np.ones((50, 1)))
    m = young.margin(np.zeros((2, 1)), np.zeros((2, 1)))
    np.testing.assert_array_equal(m.upper_pu, [0.002, 0.002])
    assert m.n_windows == 20


def test_margin_is_capped_and_nan_windows_skipped() -> None:
    dm = DisturbanceMargin(1, 0, method="raw", max_margin_pu=0.001, min_windows=5)
    v = np.concatenate([np.full(100, 1.0), np.full(100, 1.1)])[:, None]
    v[50] = np.nan
    dm.update(v, np.zeros((200, 0)), np.zeros((200, 0)))
    m = dm.margin()
    assert m.upper_pu[0] == 0.001
    assert m.n_windows == 200 - 30 - 31  # windows touching sample 50 dropped


def test_missing_or_nan_coefficients_fall_back_to_raw(caplog: pytest.LogCaptureFixture) -> None:
    dm = DisturbanceMargin(1, 1, min_windows=1)
    dm.update(np.ones((100, 1)), np.ones((100, 1)), np.ones((100, 1)))
    dm.margin()
    dm.margin(np.full((1, 1), np.nan), np.zeros((1, 1)))
    assert caplog.text.count("raw changes") == 2


def test_bad_arguments() -> None:
    with pytest.raises(ConfigError) as info:
        DisturbanceMargin(0, 1, method="magic", quantile=1.5, period_s=-1)  # type: ignore[arg-type]
    assert len(info.value.problems) == 4
    dm = DisturbanceMargin(2, 1)
    with pytest.raises(InputDataError, match="expected"):
        dm.update(np.ones(3), np.ones(1), np.ones(1))
    with pytest.raises(InputDataError, match="coefficients"):
        dm.update(np.ones(2), np.ones(1), np.ones(1))
        dm.margin(np.ones((3, 1)), np.ones((3, 1)))


# ----------------------------------------------------------------- the fast paths (issue 13)
@pytest.mark.parametrize("lag", [1, 2, 3, 7, 16, 30, 45])
def test_excursions_by_row_are_the_excursions_bit_for_bit(lag: int) -> None:
    from voltsense.control.margin import _max_excursions_by_row

    rng = np.random.default_rng(lag)
    w = np.cumsum(rng.normal(size=(300, 4)), axis=0)
    w[100:140, 1] = 2.0  # ties
    up, down = excursions(w, lag)
    scratch = tuple(np.full((10, 400), np.nan) for _ in range(3))  # larger than needed
    both = _max_excursions_by_row(w, lag, scratch)  # type: ignore[arg-type]
    assert np.array_equal(both, np.concatenate([up, down], axis=1).T)
    assert np.array_equal(_max_excursions_by_row(w, lag), both)


@pytest.mark.parametrize("q", [0.5, 0.9, 0.99, 0.995, 0.999, 1.0])
def test_upper_quantile_is_numpys_quantile_bit_for_bit(q: float) -> None:
    from voltsense.control.margin import _upper_quantile

    rng = np.random.default_rng(int(q * 1000))
    for trial in range(60):
        n = int(rng.integers(2, 5000))
        x = rng.normal(size=(int(rng.integers(1, 13)), n))
        if trial % 3 == 0:
            x = np.round(x, 1)  # many ties
        if trial % 4 == 0:
            x = np.sort(x, axis=1)  # ascending rows: the strided sample sees the top
        if trial % 5 == 0:
            x[:, : n // 2] = 10.0  # half the row at the maximum
        assert np.array_equal(_upper_quantile(x, q), np.quantile(x, q, axis=1)), (trial, n)


def test_margin_of_a_full_ring_equals_the_excursions_path() -> None:
    """The margin from the fast path (history without gaps, wrapped ring) equals the one
    computed from :func:`excursions` and ``np.quantile`` directly."""
    rng = np.random.default_rng(9)
    dm = DisturbanceMargin(3, 2, horizon_s=600.0, quantile=0.995, min_windows=10)
    n_t = 1000  # more than the ring holds: the history wraps
    v = 1.0 + np.cumsum(rng.normal(0.0, 1e-4, (n_t, 3)), axis=0)
    p = rng.uniform(0.0, 20.0, (n_t, 2))
    q = rng.uniform(-5.0, 5.0, (n_t, 2))
    for start in range(0, n_t, 30):
        dm.update(v[start : start + 30], p[start : start + 30], q[start : start + 30])
    kp = rng.uniform(0.0, 1e-3, (3, 2))
    kq = rng.uniform(0.0, 5e-4, (3, 2))
    m = dm.margin(kp, kq)
    hv, hu = dm.history()
    up, down = excursions(hv - hu @ np.concatenate([kp, kq], axis=1).T, dm.lag)
    assert m.n_windows == up.shape[0] == 600
    np.testing.assert_array_equal(m.upper_pu, np.clip(np.quantile(up, 0.995, axis=0), 0, 0.01))
    np.testing.assert_array_equal(m.lower_pu, np.clip(np.quantile(down, 0.995, axis=0), 0, 0.01))
