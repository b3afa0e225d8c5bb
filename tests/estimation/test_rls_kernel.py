"""The compiled RLS kernel agrees with the numpy kernel, its reference (issue 13).

Both kernels do the same arithmetic in another summation order (BLAS against plain loops), so
they agree to rounding, not bit for bit. Each comparison runs one estimator per kernel side by
side (the estimator's ``_kernel`` attribute) and checks the residuals, the whole state and the
counters after every update. The tolerance is 1e-12 relative to the largest magnitude the
compared quantity had in the run, and for the residuals and the noise window (``e²/(1 + h Q
hᵀ)``) 1e-12 of the outputs' magnitude: ``e = γ − h X̂`` cancels, so its rounding is a share
of ``γ``, not of ``e``.

RLS-F runs from ``P₀ = I`` here, not its default prior ``1e3 I``: from that prior the state
shrinks by six orders of magnitude, and either kernel's rounding grows with it (the numpy
kernel differs from itself by 1e-11 of ``Q`` and of the noise window when the rows are
perturbed by one ulp; the compiled one from it by the same).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from voltsense.estimation import rls
from voltsense.estimation.rls import RecursiveLeastSquares

RTOL = 1e-12
Block = tuple[np.ndarray, np.ndarray, np.ndarray | None]
Rows = tuple[np.ndarray, np.ndarray, np.ndarray]


@pytest.fixture(autouse=True, scope="module")
def _compiled_kernel_available() -> None:
    assert rls._compiled() is not None, "numba kernel failed to build (see the log)"


def _pair(**kwargs: object) -> tuple[RecursiveLeastSquares, RecursiveLeastSquares]:
    n, m = int(kwargs.pop("n")), int(kwargs.pop("m"))  # type: ignore[call-overload]
    if kwargs.get("method") == "f":
        kwargs.setdefault("initial_covariance", np.eye(n))  # not the wide prior (see the top)
    ref = RecursiveLeastSquares(n, m, **kwargs)  # type: ignore[arg-type]
    ref._kernel = "numpy"  # type: ignore[attr-defined]
    fast = ref.copy()
    fast._kernel = "numba"  # type: ignore[attr-defined]
    return ref, fast


def _blocks(
    rng: np.random.Generator, n: int, m: int, sizes: list[int], *, gaps: float = 0.0
) -> list[Rows]:
    """Blocks of ``h X + noise`` with a share ``gaps`` of NaN/inf cells and broken chains."""
    x_true = rng.normal(size=(n, m))
    out: list[Rows] = []
    for size in sizes:
        h = rng.normal(size=(size, n)) * rng.uniform(0.1, 10.0, size=n)
        g = h @ x_true + 0.05 * rng.normal(size=(size, m))
        cont = rng.random(size) > 0.2
        if gaps:
            bad = rng.random(size) < gaps
            for i in np.flatnonzero(bad):
                target = h if rng.random() < 0.5 else g
                target[i, rng.integers(target.shape[1])] = np.nan if rng.random() < 0.8 else np.inf
        out.append((h, g, cont))
    return out


class _Scale:
    """The largest magnitude of each compared quantity over a run (the tolerance's base)."""

    def __init__(self) -> None:
        self.top: dict[str, float] = {}
        self.g_top = 0.0  # the largest |γ| fed so far

    def see(self, est: RecursiveLeastSquares) -> None:
        for name, value in _quantities(est).items():
            finite = value[np.isfinite(value)]
            top = float(np.max(np.abs(finite), initial=0.0))
            self.top[name] = max(self.top.get(name, 0.0), top)


def _quantities(est: RecursiveLeastSquares) -> dict[str, np.ndarray]:
    """The state compared relative to its own largest magnitude."""
    return {
        "coef": est._x,
        "covariance": est._p,
        "estimate_covariance": est._q,
        "last_gain": np.zeros(0) if est._g_prev is None else est._g_prev,
    }


def _noise(est: RecursiveLeastSquares) -> dict[str, np.ndarray]:
    """The noise window as standardised residuals ``|e|/sqrt(1 + h Q hᵀ)`` (see the top)."""
    return {
        "noise_buffer": np.sqrt(est._buf),
        "noise_sum": np.sqrt(est._buf_sum),
        "noise_variance": np.sqrt(est.noise_variance),
    }


def _close(a: np.ndarray, b: np.ndarray, top: float, what: str) -> None:
    assert a.shape == b.shape, what
    assert np.array_equal(np.isfinite(a), np.isfinite(b)), what
    ok = np.isfinite(a)
    err = float(np.max(np.abs(a[ok] - b[ok]), initial=0.0))
    assert err <= RTOL * max(top, 1e-300), f"{what}: {err:.3g} against {top:.3g}"


def _assert_same(
    ref: RecursiveLeastSquares, fast: RecursiveLeastSquares, scale: _Scale, g_top: float
) -> None:
    scale.see(ref)
    for name, a in _quantities(ref).items():
        _close(_quantities(fast)[name], a, scale.top[name], name)
    for name, a in _noise(ref).items():
        _close(_noise(fast)[name], a, g_top, name)
    assert (ref._g_prev is None) == (fast._g_prev is None)
    for name in ("n_updates", "n_skipped", "n_repairs", "n_limited", "_since_check", "_fast"):
        assert getattr(fast, name) == getattr(ref, name), name
    assert (fast._buf_pos, fast._buf_filled) == (ref._buf_pos, ref._buf_filled)


def _feed(
    ref: RecursiveLeastSquares,
    fast: RecursiveLeastSquares,
    blocks: Sequence[Block],
    scale: _Scale | None = None,
) -> _Scale:
    scale = scale or _Scale()
    scale.see(ref)
    for h, g, c in blocks:
        scale.g_top = max(scale.g_top, float(np.max(np.abs(g[np.isfinite(g)]), initial=0.0)))
        r_ref = ref.update(h, g, contiguous=c)
        r_fast = fast.update(h, g, contiguous=c)
        _close(r_fast, r_ref, scale.g_top, "residuals")
        _assert_same(ref, fast, scale, scale.g_top)
    return scale


def _numba_used(est: RecursiveLeastSquares) -> bool:
    """The last update went through the compiled kernel (the numpy one keeps a workspace)."""
    return est._work is None


@settings(max_examples=25, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    method=st.sampled_from(["f", "sf"]),
    n=st.integers(1, 7),
    m=st.integers(1, 4),
    sizes=st.lists(st.integers(1, 40), min_size=1, max_size=8),
    rho=st.sampled_from([0.0, -0.5, 0.3]),
    drift=st.sampled_from([0.0, 0.2]),
    window=st.integers(1, 60),
    gaps=st.sampled_from([0.0, 0.15]),
)
def test_blocks_agree_with_the_numpy_kernel(
    seed: int,
    method: str,
    n: int,
    m: int,
    sizes: list[int],
    rho: float,
    drift: float,
    window: int,
    gaps: float,
) -> None:
    rng = np.random.default_rng(seed)
    opts: dict[str, object] = {"forgetting": 0.98} if method == "f" else {"tau_min": 1e-4}
    ref, fast = _pair(
        n=n,
        m=m,
        method=method,
        residual_correlation=rho,
        drift=drift,
        noise_window=window,
        feature_scale=rng.uniform(0.5, 2.0, size=n),
        **opts,
    )
    _feed(ref, fast, _blocks(rng, n, m, sizes, gaps=gaps))
    assert _numba_used(fast) and not _numba_used(ref)


@pytest.mark.parametrize("method", ["f", "sf"])
def test_single_rows_with_carry_gaps_and_broken_chains(method: str) -> None:
    rng = np.random.default_rng(3)
    n, m = 5, 3
    ref, fast = _pair(n=n, m=m, method=method, residual_correlation=-0.5, noise_window=17)
    scale = _Scale()
    for h, g, c in _blocks(rng, n, m, [60, 60], gaps=0.1):
        scale.g_top = max(scale.g_top, float(np.max(np.abs(g[np.isfinite(g)]))))
        for i in range(h.shape[0]):
            # the loop's single-row calls: a scalar ``contiguous`` (or none) per row
            flag = None if i % 7 == 0 else bool(c[i])
            r_ref = ref.update(h[i], g[i], contiguous=flag)
            r_fast = fast.update(h[i], g[i], contiguous=flag)
            assert r_ref.shape == r_fast.shape == (m,)
            _close(r_fast, r_ref, scale.g_top, "residual")
            _assert_same(ref, fast, scale, scale.g_top)
    assert ref.n_skipped > 0  # gaps were met


def test_noise_window_fills_wraps_and_is_replaced() -> None:
    rng = np.random.default_rng(4)
    n, m, window = 3, 2, 7
    ref, fast = _pair(n=n, m=m, noise_window=window, initial_noise_variance=[0.5, 2.0])
    # blocks inside the window, to its end, across its end, longer than it, with gaps
    sizes = [1, 3, 3, 5, 7, 2, 20, 6, 1, 9, 4, 3]
    positions = []
    _feed_each = _Scale()
    for block in _blocks(rng, n, m, sizes, gaps=0.1):
        _feed(ref, fast, [block], _feed_each)
        positions.append(fast._buf_pos)
    assert fast._buf_filled == window
    assert 0 in positions and len(set(positions)) > 3  # it wrapped, and not only at 0


def test_covariance_limit_guard_of_rls_f() -> None:
    rng = np.random.default_rng(5)
    n, m = 4, 2
    ref, fast = _pair(n=n, m=m, method="f", forgetting=0.9, covariance_limit=40.0, drift=0.1)
    blocks = _blocks(rng, n, m, [30, 30, 30])
    for h, _, _ in blocks:
        h[:, 2:] = 0.0  # two directions without excitation: P winds up there
    _feed(ref, fast, blocks)
    assert ref.n_limited > 0
    # and the guard lets go again once the directions are excited
    _feed(ref, fast, _blocks(rng, n, m, [40, 40]))


@pytest.mark.parametrize("method", ["f", "sf"])
def test_repair_of_a_non_positive_innovation_factor(
    method: str, caplog: pytest.LogCaptureFixture
) -> None:
    rng = np.random.default_rng(6)
    n, m = 4, 3
    ref, fast = _pair(n=n, m=m, method=method, residual_correlation=-0.5)
    blocks = _blocks(rng, n, m, [20, 20, 20])
    # an overflowing row (h P hᵀ = inf) in the middle of a block, one as the first row
    blocks[0][0][7] = 1e200
    blocks[1][0][0] = 1e200
    with np.errstate(over="ignore", invalid="ignore"):  # the numpy kernel's h P hᵀ
        scale = _feed(ref, fast, blocks)
    assert ref.n_repairs == 2
    assert caplog.text.count("non-positive innovation factor") == 4  # 2 in each kernel
    # an indefinite covariance (h P hᵀ < −μ): repaired in both, same result
    for est in (ref, fast):
        est._p = est._p - 10.0 * np.eye(n)
        est._work = None
    scale.see(ref)
    _feed(ref, fast, _blocks(rng, n, m, [15, 15]), scale)
    assert ref.n_repairs > 2


def test_sf_slow_path_goes_through_numpy_then_the_kernel() -> None:
    rng = np.random.default_rng(7)
    n, m = 4, 2
    # a covariance started above τ_max: the eigendecomposition (numpy) until it is inside
    ref, fast = _pair(n=n, m=m, tau_min=1e-3, tau_max=0.05, initial_covariance=10 * np.eye(n))
    assert not fast._fast
    fast.update(*_blocks(rng, n, m, [1])[0][:2])
    ref.update(*_blocks(np.random.default_rng(7), n, m, [1])[0][:2])
    assert not _numba_used(fast)  # the first row was the slow path
    scale = _Scale()
    used = []
    for block in _blocks(rng, n, m, [3] * 30):
        _feed(ref, fast, [block], scale)
        used.append(_numba_used(fast))
    assert fast._fast and used[-1]


@pytest.mark.parametrize("method", ["f", "sf"])
def test_state_round_trip_mid_stream_then_the_other_kernel(method: str) -> None:
    rng = np.random.default_rng(8)
    n, m = 5, 3
    kwargs = {"n": n, "m": m, "method": method, "residual_correlation": -0.5, "drift": 0.2}
    blocks = _blocks(rng, n, m, [25] * 8, gaps=0.05)
    for first, second in (("numba", "numpy"), ("numpy", "numba")):
        ref, _ = _pair(**kwargs)  # numpy all the way: the reference
        est = ref.copy()
        est._kernel = first  # type: ignore[attr-defined]
        scale = _Scale()
        _feed(ref, est, blocks[:4], scale)
        restored = RecursiveLeastSquares.from_state(json.loads(json.dumps(est.state())))
        restored._kernel = second  # type: ignore[attr-defined]
        copied = est.copy()
        copied._kernel = second  # type: ignore[attr-defined]
        _feed(ref.copy(), copied, blocks[4:])
        _feed(ref, restored, blocks[4:], scale)
        assert _numba_used(restored) == (second == "numba")


def test_bad_blocks_leave_the_state_alone() -> None:
    rng = np.random.default_rng(9)
    n, m = 3, 2
    ref, fast = _pair(n=n, m=m, method="f")
    scale = _feed(ref, fast, _blocks(rng, n, m, [10]))
    before = fast.state()
    h = np.full((4, n), np.nan)
    _feed(ref, fast, [(h, np.ones((4, m)), None)], scale)
    after = fast.state()
    assert after["coef_scaled"] == before["coef_scaled"]
    assert after["n_skipped"] == before["n_skipped"] + 4
    _feed(ref, fast, [(np.zeros((0, n)), np.zeros((0, m)), None)], scale)


_PROBE = """
import sys
import numpy as np
from voltsense.estimation import rls
est = rls.RecursiveLeastSquares(3, 2, method="f", residual_correlation=-0.5)
ref = est.copy()
ref._kernel = "numpy"
rng = np.random.default_rng(0)
h, g = rng.normal(size=(30, 3)), rng.normal(size=(30, 2))
a, b = est.update(h, g), ref.update(h, g)
assert np.allclose(a, b, rtol=1e-12, atol=0.0) and np.allclose(est.coef, ref.coef, rtol=1e-12)
print(rls.KERNEL, "voltsense.estimation._rls_kernel" in sys.modules, rls._compiled_failed)
"""


def _probe(env: dict[str, str]) -> list[str]:
    full = {**os.environ, **env}
    done = subprocess.run(
        [sys.executable, "-c", _PROBE], env=full, capture_output=True, text=True, timeout=120
    )
    assert done.returncode == 0, done.stderr
    return done.stdout.split()


def test_environment_selects_the_numpy_kernel() -> None:
    # numpy: the compiled module is never even imported
    assert _probe({"VOLTSENSE_RLS_KERNEL": "numpy"}) == ["numpy", "False", "False"]
    assert _probe({"VOLTSENSE_RLS_KERNEL": " NumPy "}) == ["numpy", "False", "False"]
    assert _probe({"VOLTSENSE_RLS_KERNEL": ""}) == ["numba", "True", "False"]


def test_an_unwritable_cache_directory_does_not_crash(tmp_path: Path) -> None:
    blocker = tmp_path / "a-file"
    blocker.write_text("not a directory")
    unwritable = str(blocker / "numba-cache")  # cannot be created, not even by root
    env = {"VOLTSENSE_RLS_KERNEL": "numba", "NUMBA_CACHE_DIR": unwritable}
    # numba falls back to the package's __pycache__
    assert _probe(env) == ["numba", "True", "False"]
    # no writable cache anywhere: compiled in memory (the kernel's own fallback)
    only_user_dir = {**env, "NUMBA_CACHE_LOCATOR_CLASSES": "UserProvidedCacheLocator"}
    assert _probe(only_user_dir) == ["numba", "True", "False"]


def test_a_state_put_in_as_views_or_read_only_still_agrees() -> None:
    rng = np.random.default_rng(10)
    n, m = 4, 3
    ref, fast = _pair(n=n, m=m, residual_correlation=-0.5)
    scale = _feed(ref, fast, _blocks(rng, n, m, [10]))
    wide = np.zeros((n, 2 * n))
    wide[:, ::2] = fast._p
    fast._p = wide[:, ::2]  # a strided view
    fast._q = fast._q.copy()
    fast._q.flags.writeable = False
    fast._buf = np.asfortranarray(fast._buf)
    _feed(ref, fast, _blocks(rng, n, m, [10, 10]), scale)
    assert len(rls._compiled().run_rows.signatures) == 1  # no other specialisation compiled


_LOAD_PROBE = """
import sys
from voltsense.estimation import rls
before = "voltsense.estimation._rls_kernel" in sys.modules
print(rls.KERNEL, before, rls.load_kernel(), "voltsense.estimation._rls_kernel" in sys.modules)
"""


def test_load_kernel_loads_the_selected_kernel_before_any_update() -> None:
    def probe(env: dict[str, str]) -> list[str]:
        done = subprocess.run(
            [sys.executable, "-c", _LOAD_PROBE],
            env={**os.environ, **env},
            capture_output=True,
            text=True,
            timeout=120,
        )
        assert done.returncode == 0, done.stderr
        return done.stdout.split()

    assert probe({"VOLTSENSE_RLS_KERNEL": ""}) == ["numba", "False", "True", "True"]
    assert probe({"VOLTSENSE_RLS_KERNEL": "numpy"}) == ["numpy", "False", "False", "False"]


def test_a_failed_load_is_retried_then_falls_back_to_numpy(monkeypatch, caplog) -> None:
    monkeypatch.setattr(rls, "_compiled_kernel", None)
    monkeypatch.setattr(rls, "_compiled_failed", False)
    monkeypatch.setattr(rls, "_LOAD_RETRY_S", 0.0)
    real = rls._warm_up
    failures = [RuntimeError("cache index being rewritten")]

    def flaky(kernel):
        if failures:
            raise failures.pop()
        real(kernel)

    monkeypatch.setattr(rls, "_warm_up", flaky)
    assert rls._compiled() is not None  # the second attempt loads it
    assert not rls._compiled_failed

    monkeypatch.setattr(rls, "_compiled_kernel", None)

    def broken(kernel):
        raise RuntimeError("no numba here")

    monkeypatch.setattr(rls, "_warm_up", broken)
    with caplog.at_level("WARNING", logger="voltsense.estimation.rls"):
        assert rls._compiled() is None
    assert rls._compiled_failed
    assert "numba kernel unavailable (no numba here)" in caplog.text
