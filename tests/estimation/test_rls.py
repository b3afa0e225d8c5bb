"""RLS-F and RLS-SF: equivalence with batch LS, eigenvalue bounds, windup, robustness."""

from __future__ import annotations

import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from voltsense.errors import ConfigError, InputDataError
from voltsense.estimation import RecursiveLeastSquares, least_squares


def _model(rng: np.random.Generator, m: int, n: int, k: int, sigma: float = 1e-3):
    scales = 10.0 ** rng.uniform(-2, 1, size=n)
    h = rng.normal(size=(m, n)) * scales
    x = rng.normal(size=(n, k)) * 1e-2 / scales[:, None]
    g = h @ x + sigma * rng.normal(size=(m, k))
    return h, g, x


# ----------------------------------------------------------------- reference implementations
def _reference_f(p, x, h, g, mu):
    """The paper's RLS-F equations, written literally."""
    e = g - h @ x
    gain = p @ h / (mu + h @ p @ h)
    x = x + np.outer(gain, e)
    p = (np.eye(len(h)) - np.outer(gain, h)) @ p / mu
    return p, x


def _reference_sf(p, x, h, g, tau_min, tau_max):
    """The RLS-SF of docs/method.md with an eigendecomposition at every step."""
    e = g - h @ x
    gain = p @ h / (1.0 + h @ p @ h)
    x = x + np.outer(gain, e)
    pbar = (np.eye(len(h)) - np.outer(gain, h)) @ p
    w, u = np.linalg.eigh(0.5 * (pbar + pbar.T))
    f = np.where(w > tau_max, w, tau_min + (1.0 - tau_min / tau_max) * w)
    return (u * f) @ u.T, x


# ----------------------------------------------------------------- equivalences
@settings(max_examples=15, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    n=st.integers(1, 6),
    k=st.integers(1, 4),
    steps=st.integers(1, 25),
)
def test_rls_f_mu1_seeded_by_ls_equals_batch_ls_at_every_step(
    seed: int, n: int, k: int, steps: int
) -> None:
    rng = np.random.default_rng(seed)
    m0 = 2 * n + 3
    h, g, _ = _model(rng, m0 + steps, n, k)
    ls = least_squares(h[:m0], g[:m0])
    est = RecursiveLeastSquares(
        n,
        k,
        method="f",
        forgetting=1.0,
        initial_coef=ls.coef,
        initial_covariance=ls.covariance,
        feature_scale=rng.uniform(0.1, 10.0, size=n),
    )
    for t in range(m0, m0 + steps):
        est.update(h[t], g[t])
        batch = least_squares(h[: t + 1], g[: t + 1])
        tol = 1e-7 * np.abs(batch.coef).max()
        np.testing.assert_allclose(est.coef, batch.coef, rtol=1e-6, atol=tol)
        np.testing.assert_allclose(
            est.covariance, batch.covariance, rtol=1e-6, atol=1e-7 * np.abs(batch.covariance).max()
        )


@settings(max_examples=20, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), mu=st.sampled_from([0.9, 0.99, 0.999]))
def test_rls_f_matches_the_paper_equations(seed: int, mu: float) -> None:
    rng = np.random.default_rng(seed)
    n, k = 4, 3
    h, g, _ = _model(rng, 80, n, k)
    p0 = np.eye(n) * 10.0
    est = RecursiveLeastSquares(n, k, method="f", forgetting=mu, initial_covariance=p0)
    p, x = p0, np.zeros((n, k))
    for t in range(80):
        est.update(h[t], g[t])
        p, x = _reference_f(p, x, h[t], g[t], mu)
    np.testing.assert_allclose(est.coef, x, rtol=1e-7, atol=1e-12)
    np.testing.assert_allclose(est.covariance, p, rtol=1e-7, atol=1e-12 * np.abs(p).max())


@settings(max_examples=20, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), above=st.booleans())
def test_rls_sf_matches_the_design_eigen_map(seed: int, above: bool) -> None:
    """The fast affine path and the eigendecomposition path give docs/method.md's map exactly."""
    rng = np.random.default_rng(seed)
    n, k = 5, 2
    tau_min, tau_max = 1e-3, 2.0
    h, g, _ = _model(rng, 150, n, k)
    q, _ = np.linalg.qr(rng.normal(size=(n, n)))
    eig = rng.uniform(tau_min, tau_max, size=n)
    if above:  # some eigenvalues start above τ_max: the exact map keeps them until excited
        eig[:2] = [50.0, 7.0]
    p0 = (q * eig) @ q.T
    est = RecursiveLeastSquares(
        n, k, method="sf", tau_min=tau_min, tau_max=tau_max, initial_covariance=p0
    )
    p, x = p0, np.zeros((n, k))
    for t in range(150):
        est.update(h[t], g[t])
        p, x = _reference_sf(p, x, h[t], g[t], tau_min, tau_max)
        np.testing.assert_allclose(est.covariance, p, rtol=1e-7, atol=1e-10)
    np.testing.assert_allclose(est.coef, x, rtol=1e-7, atol=1e-12)


@settings(max_examples=40, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    magnitude=st.sampled_from([0.0, 1e-8, 1.0, 1e3, 1e6]),
    sparse=st.booleans(),
    tau=st.sampled_from([(1e-6, 1.0), (1e-3, 0.1), (0.5, 2.0)]),
)
def test_rls_sf_eigenvalues_stay_in_bounds(
    seed: int, magnitude: float, sparse: bool, tau: tuple[float, float]
) -> None:
    rng = np.random.default_rng(seed)
    n, k = 6, 2
    tau_min, tau_max = tau
    q, _ = np.linalg.qr(rng.normal(size=(n, n)))
    p0 = (q * rng.uniform(tau_min, tau_max, size=n)) @ q.T
    est = RecursiveLeastSquares(
        n, k, method="sf", tau_min=tau_min, tau_max=tau_max, initial_covariance=p0
    )
    h = rng.normal(size=(200, n)) * magnitude
    if sparse:  # excitation in one direction only, the others idle
        h[:, 1:] = 0.0
    g = rng.normal(size=(200, k))
    for t in range(200):
        est.update(h[t], g[t])
        w = est.scaled_eigenvalues()
        assert w[0] >= tau_min * (1 - 1e-9) - 1e-15
        assert w[-1] <= tau_max * (1 + 1e-9)


# ----------------------------------------------------------------- windup
def test_no_excitation_winds_up_rls_f_but_not_rls_sf() -> None:
    n, k, steps = 4, 2, 5000
    # drift=1: the intervals follow the forgetting's own covariance (the Kalman view), so
    # they show what forgetting does without excitation.
    rls_f = RecursiveLeastSquares(
        n, k, method="f", forgetting=0.995, initial_covariance=np.eye(n), drift=1.0
    )
    rls_sf = RecursiveLeastSquares(
        n, k, method="sf", tau_min=1e-5, tau_max=1.0, initial_covariance=0.01 * np.eye(n), drift=1.0
    )
    h = np.zeros((steps, n))
    g = 1e-3 * np.random.default_rng(0).normal(size=(steps, k))  # noise only
    rls_f.update(h, g)
    rls_sf.update(h, g)
    # RLS-F: P grows like μ^-k until the anti-overflow guard (trace 1e8) holds it.
    assert np.trace(rls_f.covariance) > 1e7
    assert rls_f.n_limited > 0
    assert np.all(np.isfinite(rls_f.covariance))
    # RLS-SF: bounded by τ_max, approaching it.
    w = rls_sf.scaled_eigenvalues()
    assert w[-1] <= 1.0 + 1e-12 and w[0] > 0.04
    # Windup means RLS-F's intervals explode; RLS-SF's stay bounded.
    assert rls_f.half_width().max() > 100 * rls_sf.half_width().max()
    # Without drift the estimate's covariance counts the noise only: no data, no change.
    still = RecursiveLeastSquares(n, k, method="f", forgetting=0.995, initial_covariance=np.eye(n))
    still.update(h, g)
    np.testing.assert_allclose(still.estimate_covariance, np.eye(n), rtol=1e-12)


def test_rls_f_windup_follows_mu_power_before_the_guard() -> None:
    est = RecursiveLeastSquares(2, 1, method="f", forgetting=0.99, initial_covariance=np.eye(2))
    est.update(np.zeros((500, 2)), np.zeros((500, 1)))
    np.testing.assert_allclose(est.covariance, np.eye(2) * 0.99**-500, rtol=1e-9)


# ----------------------------------------------------------------- robustness
@pytest.mark.parametrize("method", ["f", "sf"])
def test_covariance_stays_symmetric_positive_definite(method: str) -> None:
    """50 000 updates alternating rich, poor and no excitation."""
    rng = np.random.default_rng(11)
    n, k, steps = 11, 6, 50_000
    h, g, _ = _model(rng, steps, n, k)
    h[10_000:20_000, 3:] = 0.0  # poor excitation: winds RLS-F up in 8 directions
    h[30_000:32_000] = 0.0  # none
    h[40_000:41_000] *= 1e4  # a burst
    kw = {"forgetting": 0.995} if method == "f" else {}
    est = RecursiveLeastSquares(n, k, method=method, **kw)  # type: ignore[arg-type]
    for block in range(0, steps, 5000):
        est.update(h[block : block + 5000], g[block : block + 5000])
        p = est.scaled_covariance
        assert np.array_equal(p, p.T)
        np.linalg.cholesky(p)
        assert np.all(np.isfinite(est.coef))


@pytest.mark.slow
@pytest.mark.parametrize("method", ["f", "sf"])
def test_a_million_updates(method: str) -> None:
    rng = np.random.default_rng(12)
    n, k = 11, 6
    x = rng.normal(size=(n, k)) * 1e-3
    kw = {"forgetting": 0.999} if method == "f" else {}
    est = RecursiveLeastSquares(n, k, method=method, **kw)  # type: ignore[arg-type]
    for block in range(20):
        h = rng.normal(size=(50_000, n)) * np.r_[np.ones(8), 1e-3, 1e-4, 1e-5]
        if block % 4 == 3:
            h[:, 4:] = 0.0
        g = h @ x + 1e-4 * rng.normal(size=(50_000, k))
        est.update(h, g)
        p = est.scaled_covariance
        assert np.array_equal(p, p.T)
        np.linalg.cholesky(p)
    assert est.n_updates == 1_000_000
    np.testing.assert_allclose(est.coef[:8], x[:8], atol=1e-5)


def test_block_update_equals_row_by_row() -> None:
    rng = np.random.default_rng(3)
    h, g, _ = _model(rng, 700, 5, 3)
    a = RecursiveLeastSquares(5, 3, method="sf")
    b = a.copy()
    res_a = a.update(h, g)
    res_b = np.array([b.update(h[t], g[t]) for t in range(700)])
    np.testing.assert_array_equal(a.coef, b.coef)
    np.testing.assert_array_equal(a.covariance, b.covariance)
    np.testing.assert_array_equal(res_a, res_b)
    np.testing.assert_allclose(a.noise_variance, b.noise_variance, rtol=1e-12)


def test_nan_rows_are_skipped() -> None:
    rng = np.random.default_rng(4)
    h, g, _ = _model(rng, 50, 3, 2)
    a = RecursiveLeastSquares(3, 2, method="f", forgetting=0.99)
    b = a.copy()
    h2, g2 = h.copy(), g.copy()
    h2[7, 1] = np.nan
    g2[20, 0] = np.inf
    res = a.update(h2, g2)
    keep = np.ones(50, bool)
    keep[[7, 20]] = False
    b.update(h[keep], g[keep])
    np.testing.assert_array_equal(a.coef, b.coef)
    assert a.n_skipped == 2 and a.n_updates == 48
    assert np.isnan(res[7]).all() and np.isnan(res[20]).all()


def test_state_round_trip_through_json_continues_bit_for_bit() -> None:
    rng = np.random.default_rng(5)
    h, g, _ = _model(rng, 900, 6, 3)
    for method in ("f", "sf"):
        est = RecursiveLeastSquares(6, 3, method=method, noise_window=50)  # type: ignore[arg-type]
        est.update(h[:437], g[:437])
        clone = RecursiveLeastSquares.from_state(json.loads(json.dumps(est.state())))
        est.update(h[437:], g[437:])
        clone.update(h[437:], g[437:])
        np.testing.assert_array_equal(est.coef, clone.coef)
        np.testing.assert_array_equal(est.covariance, clone.covariance)
        np.testing.assert_array_equal(est.noise_variance, clone.noise_variance)
        assert clone.n_updates == est.n_updates == 900


def test_from_state_reports_every_missing_key() -> None:
    state = RecursiveLeastSquares(2, 1).state()
    del state["coef_scaled"], state["noise_buffer"]
    with pytest.raises(ConfigError) as err:
        RecursiveLeastSquares.from_state(state)
    assert "coef_scaled" in str(err.value) and "noise_buffer" in str(err.value)


def test_copy_is_independent() -> None:
    est = RecursiveLeastSquares(3, 1)
    twin = est.copy()
    est.update(np.ones(3), np.ones(1))
    assert twin.n_updates == 0 and np.all(twin.coef == 0) and not np.all(est.coef == 0)


def test_noise_variance_from_standardised_a_priori_residuals() -> None:
    """Right after a seed on few samples, raw residuals overestimate σ²; ours do not."""
    rng = np.random.default_rng(6)
    n, k, sigma = 10, 4, 2e-3
    ratios, raw_ratios = [], []
    for _ in range(40):
        h, g, _ = _model(rng, 3 * n + 150, n, k, sigma=sigma)
        ls = least_squares(h[: 3 * n], g[: 3 * n])
        est = RecursiveLeastSquares(
            n,
            k,
            method="f",
            forgetting=1.0,
            initial_coef=ls.coef,
            initial_covariance=ls.covariance,
            noise_window=150,
        )
        res = est.update(h[3 * n :], g[3 * n :])
        ratios.append(est.noise_variance / sigma**2)
        raw_ratios.append((res**2).mean(axis=0) / sigma**2)
    assert np.mean(ratios) == pytest.approx(1.0, abs=0.05)
    assert np.mean(raw_ratios) > 1.08  # the naive estimate: biased by E[1 + h P hᵀ] ≈ 1.13


def test_noise_variance_before_the_window_fills() -> None:
    est = RecursiveLeastSquares(1, 1, noise_window=10, initial_noise_variance=4.0)
    assert est.noise_variance[0] == 4.0
    est2 = RecursiveLeastSquares(1, 1, noise_window=10)
    assert np.isnan(est2.noise_variance[0])
    assert np.isnan(est2.half_width()).all()


def test_options_are_checked() -> None:
    with pytest.raises(ConfigError, match="unknown option 'forget'"):
        RecursiveLeastSquares(2, 1, forget=0.9)  # type: ignore[call-arg]
    with pytest.raises(ConfigError, match="method='f' only"):
        RecursiveLeastSquares(2, 1, method="sf", forgetting=0.9)
    with pytest.raises(ConfigError, match="method='sf' only"):
        RecursiveLeastSquares(2, 1, method="f", tau_min=1e-3)
    with pytest.raises(ConfigError, match="method"):
        RecursiveLeastSquares(2, 1, method="kalman")  # type: ignore[arg-type]
    with pytest.raises(ConfigError) as err:
        RecursiveLeastSquares(2, 1, method="f", forgetting=1.5, noise_window=0)
    assert len(err.value.problems) == 2
    with pytest.raises(ConfigError, match="tau_min < tau_max"):
        RecursiveLeastSquares(2, 1, tau_min=1.0, tau_max=0.5)
    with pytest.raises(ConfigError, match="positive semi-definite"):
        RecursiveLeastSquares(2, 1, initial_covariance=-np.eye(2))
    with pytest.raises(ConfigError, match="initial_coef"):
        RecursiveLeastSquares(2, 1, initial_coef=np.zeros(3))
    est = RecursiveLeastSquares(2, 3)
    with pytest.raises(InputDataError, match="h must have shape"):
        est.update(np.zeros(3), np.zeros(3))
    with pytest.raises(InputDataError, match="gamma must have shape"):
        est.update(np.zeros((4, 2)), np.zeros((4, 2)))


def test_half_width_shape_and_formula() -> None:
    rng = np.random.default_rng(7)
    h, g, _ = _model(rng, 400, 4, 3)
    est = RecursiveLeastSquares(4, 3, method="sf", feature_scale=[1.0, 2.0, 3.0, 4.0])
    est.update(h, g)
    hw = est.half_width(0.99)
    assert hw.shape == (4, 3)
    ref = 2.5758293035489 * np.sqrt(np.outer(np.diag(est.estimate_covariance), est.noise_variance))
    np.testing.assert_allclose(hw, ref, rtol=1e-10)


def test_model_error_adds_a_relative_term_in_quadrature() -> None:
    rng = np.random.default_rng(8)
    h, g, _ = _model(rng, 400, 4, 3)
    plain = RecursiveLeastSquares(4, 3, method="sf")
    widened = RecursiveLeastSquares(4, 3, method="sf", model_error=0.05)
    plain.update(h, g)
    widened.update(h, g)
    # the relative term touches the intervals only, never the estimate or its covariance
    np.testing.assert_array_equal(widened.coef, plain.coef)
    np.testing.assert_array_equal(widened.estimate_covariance, plain.estimate_covariance)
    z = 2.5758293035489
    expected = np.hypot(plain.half_width(0.99), z * 0.05 * plain.coef)
    np.testing.assert_allclose(widened.half_width(0.99), expected, rtol=1e-12)
    assert np.all(widened.half_width(0.99) >= plain.half_width(0.99))
    clone = RecursiveLeastSquares.from_state(json.loads(json.dumps(widened.state())))
    assert clone.model_error == 0.05
    np.testing.assert_array_equal(clone.half_width(0.99), widened.half_width(0.99))
    assert widened.copy().model_error == 0.05


@pytest.mark.parametrize("bad", [-0.01, 1.0, float("inf")])
def test_model_error_out_of_range_is_rejected(bad: float) -> None:
    with pytest.raises(ConfigError, match="model_error"):
        RecursiveLeastSquares(2, 1, model_error=bad)


def _reference_joseph(q, p_before, h, gain, *, c_prev, drift_add):
    """The estimate's covariance, written literally: ``(I − g hᵀ) Q (I − g hᵀ)ᵀ + g gᵀ``,
    the MA(1) cross term of ``c_prev = ρ g_{t−1}`` and the drift allowance; returns the new
    ``Q`` and the a-priori residual's variance factor."""
    a = np.eye(len(h)) - np.outer(gain, h)
    var = 1.0 + h @ q @ h
    q = a @ q @ a.T + np.outer(gain, gain)
    if c_prev is not None:
        var -= 2.0 * (h @ c_prev)
        ac = a @ c_prev
        q = q + np.outer(ac, gain) + np.outer(gain, ac)
    return q + drift_add(p_before), var


@pytest.mark.parametrize(
    ("method", "rho", "start_above"),
    [("sf", 0.0, False), ("sf", -0.4, False), ("sf", 0.3, True), ("f", -0.5, False)],
)
def test_block_kernel_follows_the_written_out_equations(method, rho, start_above) -> None:
    """The fused block update (one ``[X̂ | P | Q]`` array, one rank-3 product per row) gives
    the estimator's equations written out with matrix products: coefficients, ``P``, ``Q``,
    residuals and noise variance, to rounding; the MA(1) chain breaks where a row is not
    contiguous, and RLS-SF started above ``τ_max`` goes through the exact eigen map."""
    rng = np.random.default_rng(21)
    n, k, steps = 4, 3, 60
    h, g, _ = _model(rng, steps, n, k)
    cont = rng.random(steps) > 0.2
    tau_min, tau_max, mu, drift = 1e-4, 1.0, 0.98, 0.3
    opts = {"tau_min": tau_min, "tau_max": tau_max} if method == "sf" else {"forgetting": mu}
    p0 = (3.0 if start_above else 0.2) * np.eye(n)
    est = RecursiveLeastSquares(
        n,
        k,
        method=method,
        initial_covariance=p0,
        drift=drift,
        residual_correlation=rho,
        noise_window=1000,
        **opts,
    )
    res = est.update(h, g, contiguous=cont)

    p, q, x = p0.copy(), p0.copy(), np.zeros((n, k))
    g_prev = None
    ref_res, w2 = [], []
    for t in range(steps):
        hr = h[t]
        if t == 0 or not cont[t]:
            g_prev = None
        e = g[t] - hr @ x
        s = (mu if method == "f" else 1.0) + hr @ p @ hr
        gain = p @ hr / s
        if method == "f":
            q, var = _reference_joseph(
                q,
                p,
                hr,
                gain,
                c_prev=None if g_prev is None else rho * g_prev,
                drift_add=lambda pb: drift * (1.0 / mu - 1.0) * pb,
            )
            p, x = _reference_f(p, x, hr, g[t], mu)
        else:
            q, var = _reference_joseph(
                q,
                p,
                hr,
                gain,
                c_prev=None if g_prev is None else rho * g_prev,
                drift_add=lambda pb: drift * tau_min * np.eye(n),
            )
            p, x = _reference_sf(p, x, hr, g[t], tau_min, tau_max)
        g_prev = gain if rho else None
        ref_res.append(e)
        w2.append(e**2 / var)
    np.testing.assert_allclose(res, np.array(ref_res), rtol=1e-9, atol=1e-15)
    np.testing.assert_allclose(est.coef, x, rtol=1e-9, atol=1e-15)
    np.testing.assert_allclose(est.covariance, p, rtol=1e-9, atol=1e-15)
    np.testing.assert_allclose(est.estimate_covariance, q, rtol=1e-9, atol=1e-15)
    np.testing.assert_allclose(est.noise_variance, np.mean(w2, axis=0), rtol=1e-9)
    p_now = est.scaled_covariance
    assert np.array_equal(p_now, p_now.T)


def test_a_skipped_single_row_breaks_the_ma1_chain() -> None:
    """Row by row, a NaN row between two contiguous rows leaves no MA(1) cross term for the
    next one (as a block does): the state equals that of a chain restarted there."""
    rng = np.random.default_rng(8)
    h, g, _ = _model(rng, 6, 3, 2)
    a = RecursiveLeastSquares(3, 2, residual_correlation=-0.4)
    b = a.copy()
    for t in range(3):
        a.update(h[t], g[t])
        b.update(h[t], g[t])
    a.update(np.full(3, np.nan), g[3])  # skipped
    b.update(h[4], g[4], contiguous=False)
    a.update(h[4], g[4])
    np.testing.assert_array_equal(a.estimate_covariance, b.estimate_covariance)
    np.testing.assert_array_equal(a.coef, b.coef)
