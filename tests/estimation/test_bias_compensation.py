"""Bias-compensated least squares (errors in variables): the noise estimated from the lag-1
products of the rows themselves removes the attenuation and the shared-noise inflation that
plain least squares shows on the same data."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from voltsense.errors import ConfigError
from voltsense.estimation.bias_compensation import (
    BiasCompensatedLS,
    compensated_solve,
    whitened_noise_energy,
)
from voltsense.estimation.least_squares import least_squares
from voltsense.estimation.prewhiten import Prewhitener

TRUE = np.array([[0.5], [-0.3]])  # two regressors, one output


def eiv_levels(rng: np.random.Generator, t_len: int = 20_000):
    """Levels of two step signals (sparse steps, like setpoints: 5 % of the seconds) seen
    through white noise;
    the output's noise shares a part with the first regressor's (the same phasor)."""
    steps = rng.normal(0.0, 1.0, (t_len, 2)) * (rng.random((t_len, 2)) < 0.05)
    x_true = np.cumsum(steps, axis=0)
    a = rng.normal(0.0, 0.3, (t_len, 2))  # regressor noise: 2 × 0.09 per difference
    e = rng.normal(0.0, 0.05, t_len)
    b = 0.4 * a[:, 0] + e  # the output's noise correlates with the first regressor's
    y = x_true @ TRUE[:, 0] + b
    return x_true + a, y[:, None]


def differences(x: np.ndarray, y: np.ndarray):
    h, g = np.diff(x, axis=0), np.diff(y, axis=0)
    contiguous = np.ones(len(h), dtype=bool)
    contiguous[0] = False
    return h, g, contiguous


@pytest.mark.parametrize("theta", [0.0, -0.9])
def test_plain_ls_is_biased_and_the_compensated_one_is_not(theta):
    """Closed form of the bias of plain first differences (θ = 0): the step signals carry
    0.05 per row, the regressor noise 2·0.09 = 0.18 and the shared noise 2·0.4·0.09 = 0.072,
    so LS converges to ``(0.05·K + c)/(0.05 + 0.18)``: 0.42 instead of 0.5 and −0.065
    instead of −0.3. Whitening (θ = −0.9) shrinks the bias but does not remove it. The
    compensated estimate is within 4 standard errors of the truth on every replication."""
    for seed in range(4):
        rng = np.random.default_rng(seed)
        h, g, cont = differences(*eiv_levels(rng))
        white = Prewhitener(theta, 2, 1)
        hw, gw = white.apply(h, g, cont)
        plain = least_squares(hw, gw).coef
        est = BiasCompensatedLS(2, 1, theta=theta, max_noise_share=0.95)
        est.update(h, g, contiguous=cont)
        if theta == 0.0:
            limit = (0.05 * TRUE[:, 0] + np.array([0.072, 0.0])) / 0.23
            assert np.allclose(plain[:, 0], limit, atol=0.03)
        assert abs(plain[1, 0]) < 0.8 * abs(TRUE[1, 0])  # attenuated
        sd = np.sqrt(np.diag(est.estimate_covariance)[:, None] * est.noise_variance)
        z = (est.coef - TRUE) / sd
        assert np.all(np.abs(z) < 4.0), (seed, est.coef, z)
        assert np.all(np.abs(est.coef - TRUE) < 0.5 * np.abs(plain - TRUE) + 0.02)


def test_noise_covariance_is_recovered_from_the_rows():
    rng = np.random.default_rng(7)
    h, g, cont = differences(*eiv_levels(rng, 50_000))
    est = BiasCompensatedLS(2, 1)
    est.update(h, g, contiguous=cont)
    cov = est.level_noise_covariance
    # regressor noise 0.3² each, output noise 0.4²·0.09 + 0.05², shared 0.4·0.09
    assert cov[0, 0] == pytest.approx(0.09, rel=0.05)
    assert cov[1, 1] == pytest.approx(0.09, rel=0.05)
    assert cov[0, 2] == pytest.approx(0.036, rel=0.1)
    assert cov[2, 2] == pytest.approx(0.0169, rel=0.1)
    assert abs(cov[0, 1]) < 0.005


def test_standardised_errors_are_calibrated_over_replications():
    """Over 30 noise draws the standardised errors of both coefficients have RMS near 1."""
    z = []
    for seed in range(30):
        rng = np.random.default_rng(100 + seed)
        h, g, cont = differences(*eiv_levels(rng, 10_000))
        est = BiasCompensatedLS(2, 1, theta=-0.9, max_noise_share=0.95)
        est.update(h, g, contiguous=cont)
        sd = np.sqrt(np.diag(est.estimate_covariance)[:, None] * est.noise_variance)
        z.append(((est.coef - TRUE) / sd).ravel())
    rms = np.sqrt(np.mean(np.square(z), axis=0))
    assert np.all((rms > 0.7) & (rms < 1.4)), rms


def test_without_noise_it_is_least_squares_on_the_whitened_rows():
    rng = np.random.default_rng(3)
    h = rng.normal(size=(500, 3))
    g = h @ rng.normal(size=(3, 2)) + 1e-3 * rng.normal(size=(500, 2))
    cont = np.ones(500, dtype=bool)
    cont[0] = False
    est = BiasCompensatedLS(3, 2, theta=-0.5, max_noise_share=0.0, relative_regularization=0.0)
    est.update(h, g, contiguous=cont)
    hw, gw = Prewhitener(-0.5, 3, 2).apply(h, g, cont)
    ls = least_squares(hw, gw)
    assert np.allclose(est.coef, ls.coef, rtol=1e-9, atol=1e-12)
    assert np.allclose(est.estimate_covariance, ls.covariance, rtol=1e-8)
    assert np.allclose(est.noise_variance, ls.noise_variance, rtol=1e-8)


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 2**31 - 1), st.lists(st.integers(1, 60), min_size=1, max_size=8))
def test_blocks_give_the_same_state_as_one_update(seed, cuts):
    rng = np.random.default_rng(seed)
    h, g, cont = differences(*eiv_levels(rng, 300))
    cont[rng.random(len(cont)) < 0.05] = False
    h[rng.random(len(h)) < 0.01, 0] = np.nan
    h[min(cuts[0], len(h)) - 1, 1] = np.nan  # a skipped row at the end of the first block
    one = BiasCompensatedLS(2, 1, theta=-0.9, forgetting=0.99)
    one.update(h, g, contiguous=cont)
    many = BiasCompensatedLS(2, 1, theta=-0.9, forgetting=0.99)
    edges = np.unique(np.clip(np.cumsum(cuts), 0, len(h)))
    for a, b in zip(np.r_[0, edges], np.r_[edges, len(h)], strict=True):
        if b > a:
            many.update(h[a:b], g[a:b], contiguous=cont[a:b])
    assert many.n_updates == one.n_updates and many.n_skipped == one.n_skipped
    assert np.allclose(many.coef, one.coef, rtol=1e-9, atol=1e-12)
    assert np.allclose(many.half_width(), one.half_width(), rtol=1e-9)


def test_whitened_noise_energy_matches_the_filtered_noise():
    theta = -0.9
    cont = np.ones(200_000, dtype=bool)
    cont[0] = False
    v = whitened_noise_energy(cont, theta)
    assert v[0] == 2.0
    assert v[-1] == pytest.approx(2.0 / (1.0 - theta))
    a = np.random.default_rng(0).normal(size=(200_001, 1))
    d = np.diff(a, axis=0)
    w, _ = Prewhitener(theta, 1, 0).apply(d, np.zeros((len(d), 0)), cont)
    assert np.var(w[1000:, 0]) == pytest.approx(v[-1], rel=0.02)
    # a restart in the chain starts over at a plain difference
    cont[500] = False
    assert whitened_noise_energy(cont, theta)[500] == 2.0


def test_the_guard_keeps_the_corrected_matrix_positive_definite():
    rng = np.random.default_rng(1)
    m = rng.normal(size=(4, 4))
    a = m @ m.T + 4 * np.eye(4)
    b = rng.normal(size=(4, 1))
    # a noise estimate larger than the data's energy in every direction
    sol = compensated_solve(a, b, 1.5 * a, np.zeros((4, 1)), max_noise_share=0.8)
    assert np.allclose(sol.noise_share, 1.5)
    assert np.allclose(sol.applied, 0.8 / 1.5)
    assert sol.n_shrunk == 4
    # what is left is (1 − 0.8) of A: the solution is 5 × the plain one
    assert np.allclose(sol.coef, 5.0 * np.linalg.solve(a, b))
    assert np.all(np.linalg.eigvalsh(np.linalg.inv(sol.inverse)) > 0)
    # no noise: plain solve; negative noise estimate: no correction
    assert np.allclose(compensated_solve(a, b, 0 * a, 0 * b).coef, np.linalg.solve(a, b))
    neg = compensated_solve(a, b, -0.1 * a, 0 * b)
    assert np.allclose(neg.coef, np.linalg.solve(a, b)) and np.all(neg.applied == 0)


def test_options_are_checked():
    with pytest.raises(ConfigError):
        BiasCompensatedLS(2, 1, forgetting=1.5)
    with pytest.raises(ConfigError):
        BiasCompensatedLS(2, 1, max_noise_share=1.0)
    with pytest.raises(ConfigError):
        BiasCompensatedLS(2, 1, drift=2.0)
    with pytest.raises(ConfigError):
        BiasCompensatedLS(2, 1, forgeting=0.9)  # type: ignore[call-arg]


def test_estimate_with_no_options_recovers_the_plants_own_coefficients(tmp_path):
    """Issue 9: ``voltsense estimate`` with its defaults on a ``simulate`` output (six hours
    of the default robust day): the plants' own Kp within 15 % (median over the periods),
    and Kp and PV2's Kq inside their intervals at least 95 % of the time (the whole-day
    figures, Kq included, are in docs/estimation.md)."""
    from voltsense.cli.main import main
    from voltsense.simulation.engine import prepare, simulate
    from voltsense.simulation.outputs import write_run

    prep = prepare("desl-2022-07-18", overrides=["time.start_s=28800", "time.duration_s=21600"])
    write_run(tmp_path / "sim", simulate(prep, "robust"))
    out = tmp_path / "est"
    code = main(["estimate", str(tmp_path / "sim" / "measurements.parquet"), "--out", str(out),
                 "--no-plots", "--no-progress"])  # fmt: skip
    assert code == 0
    import pandas as pd

    est = pd.read_parquet(out / "coefficients.parquet")
    truth = pd.read_parquet(tmp_path / "sim" / "timeseries.parquet")
    for kind, bus in (("p", "B09"), ("p", "B11"), ("q", "B09")):
        rows = est[(est["kind"] == kind) & (est["bus"] == bus) & (est["wrt_bus"] == bus)]
        rows = rows.set_index("timestamp")
        name = f"true.K{kind}[{bus},{bus}]"
        true = truth[name].reindex(rows.index, method="nearest").to_numpy()
        rel = np.abs(rows["coef"].to_numpy() - true) / np.abs(true)
        inside = np.abs(rows["coef"].to_numpy() - true) <= rows["half_width"].to_numpy()
        if kind == "p":
            assert np.median(rel) <= 0.15, (bus, np.median(rel))
        assert inside.mean() >= 0.95, (kind, bus, inside.mean())


def test_unknown_options_of_the_factory_are_config_errors_naming_them() -> None:
    from voltsense.estimation.pipeline import new_bias_compensated

    with pytest.raises(ConfigError, match=r"'forgeting'.*allowed: drift, forgetting"):
        new_bias_compensated(2, 1, forgeting=0.9)
    assert new_bias_compensated(2, 1, model_error=0.01).model_error == 0.01
