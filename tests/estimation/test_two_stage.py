"""Two-stage seeding and periodic tracking."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from voltsense.errors import ConfigError, InputDataError
from voltsense.estimation import (
    FeatureLayout,
    feature_scale_from,
    least_squares,
    seed_from_previous_period,
)
from voltsense.estimation.series import track_coefficients


def _data(seed: int = 0, m: int = 500, n: int = 5, k: int = 2):
    rng = np.random.default_rng(seed)
    scales = np.array([3.0, 1.0, 0.5, 0.2, 1e-4])[:n]
    h = rng.normal(size=(m, n)) * scales
    x = rng.normal(size=(n, k)) * 1e-3 / scales[:, None]
    return h, h @ x + 1e-4 * rng.normal(size=(m, k)), x


def test_seed_starts_rls_from_the_ls_solution() -> None:
    h, g, _ = _data()
    two = seed_from_previous_period(h, g, method="f", forgetting=0.99)
    ls = least_squares(h, g)
    np.testing.assert_allclose(two.estimator.coef, ls.coef, rtol=1e-12)
    np.testing.assert_allclose(two.estimator.covariance, ls.covariance, rtol=1e-9)
    np.testing.assert_allclose(two.estimator.noise_variance, ls.noise_variance, rtol=1e-12)
    np.testing.assert_allclose(two.feature_scale, np.sqrt((h**2).mean(axis=0)))
    assert two.estimator.forgetting == 0.99


def test_sf_seed_covariance_is_mapped_into_the_bounds() -> None:
    h, g, _ = _data(m=40)  # a short seed: large covariance in some directions
    h[:, 1] *= 1e-3  # one barely excited direction
    two = seed_from_previous_period(h, g, method="sf", tau_min=1e-3, tau_max=0.05)
    w = two.estimator.scaled_eigenvalues()
    assert w[0] >= 1e-3 * (1 - 1e-9) and w[-1] <= 0.05 * (1 + 1e-9)
    # Directions already inside the bounds are untouched: the mapped covariance agrees
    # with the LS one on the eigenvectors whose eigenvalues were inside.
    d = two.feature_scale
    p_ls = two.seed.covariance * np.outer(d, d)
    wl, vl = np.linalg.eigh(p_ls)
    inside = (wl > 1e-3) & (wl < 0.05)
    p_sf = two.estimator.scaled_covariance
    for j in np.flatnonzero(inside):
        np.testing.assert_allclose(p_sf @ vl[:, j], wl[j] * vl[:, j], rtol=1e-6, atol=1e-12)


def test_relative_regularization_solves_an_unexcited_seed() -> None:
    h, g, _ = _data()
    h[:, 2] = 0.0
    with pytest.raises(InputDataError, match=r"q_kvar\.B03"):
        seed_from_previous_period(
            h, g, feature_names=["p_kw.B03", "p_kw.B05", "q_kvar.B03", "q_kvar.B05", "vm_pu.B01"]
        )
    two = seed_from_previous_period(h, g, relative_regularization=1e-6)
    assert np.all(np.isfinite(two.estimator.coef))
    assert two.feature_scale[2] == pytest.approx(np.median(two.feature_scale[[0, 1, 3, 4]]))
    # The unexcited direction starts at the SF upper bound (maximum uncertainty).
    assert two.estimator.scaled_covariance[2, 2] == pytest.approx(1.0)


def test_seed_options_are_checked() -> None:
    h, g, _ = _data()
    with pytest.raises(ConfigError, match="unknown option 'mu'"):
        seed_from_previous_period(h, g, mu=0.9)  # type: ignore[call-arg]
    with pytest.raises(ConfigError, match="method='f' only"):
        seed_from_previous_period(h, g, method="sf", forgetting=0.9)
    with pytest.raises(ConfigError, match="feature_scale"):
        seed_from_previous_period(h, g, feature_scale="rms")  # type: ignore[arg-type]


def test_feature_scale_from_handles_empty_columns() -> None:
    h = np.array([[1.0, 0.0, np.nan], [-1.0, 0.0, 2.0]])
    np.testing.assert_allclose(feature_scale_from(h), [1.0, 1.5, 2.0])
    np.testing.assert_allclose(feature_scale_from(np.zeros((3, 2))), [1.0, 1.0])


def test_track_coefficients_snapshots_per_period() -> None:
    h, g, _x = _data(m=400)
    lay = FeatureLayout(("B03", "B05"), ("B03", "B05"), ("B03", "B05"), "B01")
    two = seed_from_previous_period(h[:100], g[:100])
    t = pd.Timestamp("2022-07-18T00:00:00Z") + pd.to_timedelta(np.arange(100, 400), unit="s")
    hole = slice(141, 231)  # t = 241..330 s: the periods ending 04:30, 05:00, 05:30 are empty
    t = t.delete(hole)
    hs, gs = np.delete(h[100:], hole, 0), np.delete(g[100:], hole, 0)
    ref = two.estimator.copy()
    done: list[int] = []
    series = track_coefficients(
        two.estimator, hs, gs, t, layout=lay, every="30s", progress=done.append
    )
    assert series.timestamp[0] == pd.Timestamp("2022-07-18T00:02:00Z")
    assert (series.timestamp.asi8 % 30_000_000_000 == 0).all()
    assert len(series.timestamp) == 11 - 3  # 02:00 ... 07:00 without the empty periods
    assert series.n_samples.sum() == len(t) == sum(done)
    # The last snapshot is the estimator after every row.
    ref.update(hs, gs)
    np.testing.assert_array_equal(series.coef[-1], ref.coef)
    np.testing.assert_allclose(series.half_width[-1], ref.half_width(0.99), rtol=1e-12)
    frame = series.to_frame()
    assert list(frame.columns) == ["timestamp", "bus", "wrt_bus", "kind", "coef", "half_width"]
    assert len(frame) == 8 * 5 * 2
    assert str(frame["timestamp"].dt.tz) == "UTC"
    assert set(frame["kind"]) == {"p", "q", "vm"}
    last = frame[frame["timestamp"] == series.timestamp[-1]]
    row = last[(last["bus"] == "B05") & (last["wrt_bus"] == "B03") & (last["kind"] == "q")]
    assert row["coef"].item() == series.coef[-1, 2, 1]  # feature q_kvar.B03, output B05
    kp = lay.split(series.coef[-1]).kp_pu_per_kw
    row = last[(last["bus"] == "B03") & (last["wrt_bus"] == "B05") & (last["kind"] == "p")]
    assert row["coef"].item() == kp[0, 1]


def test_track_coefficients_checks_inputs() -> None:
    h, g, _ = _data(m=50)
    lay = FeatureLayout(("B03",), ("B03",), ("B03",), "B01")
    est = seed_from_previous_period(h, g).estimator
    t = pd.date_range("2022-07-18", periods=50, freq="1s", tz="UTC")
    with pytest.raises(InputDataError, match="layout"):
        track_coefficients(est, h, g, t, layout=lay)
    with pytest.raises(ConfigError, match="unknown option 'period'"):
        track_coefficients(est, h, g, t, layout=lay, period="30s")  # type: ignore[call-arg]
