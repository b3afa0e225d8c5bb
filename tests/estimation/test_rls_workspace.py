"""RLS keeps its state in one workspace between updates (issue 13): copies, pickles, restored
states and a new estimate covariance continue exactly as the estimator they came from."""

from __future__ import annotations

import pickle

import numpy as np
import pytest

from voltsense.estimation.rls import RecursiveLeastSquares

N, M = 4, 3


def _blocks(seed: int, count: int = 12) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    rng = np.random.default_rng(seed)
    x_true = rng.normal(size=(N, M))
    out = []
    for _ in range(count):
        h = rng.normal(size=(29, N))
        g = h @ x_true + 0.01 * rng.normal(size=(29, M))
        h[rng.integers(0, 29)] = np.nan if rng.random() < 0.3 else h[0]
        out.append((h, g, rng.random(29) > 0.1))
    return out


def _state(est: RecursiveLeastSquares) -> bytes:
    return (
        b"".join(a.tobytes() for a in (est.coef, est.covariance, est.estimate_covariance))
        + est.noise_variance.tobytes()
    )


@pytest.mark.parametrize(
    "kwargs",
    [
        {"method": "sf", "tau_min": 1e-4, "tau_max": 1.0, "drift": 0.3},
        {"method": "sf", "tau_min": 1e-3, "tau_max": 0.05, "initial_covariance": 10.0 * np.eye(N)},
        {"method": "f", "forgetting": 0.99, "residual_correlation": 0.4},
    ],
)
def test_copies_pickles_and_states_continue_exactly(kwargs: dict[str, object]) -> None:
    blocks = _blocks(1)
    est = RecursiveLeastSquares(N, M, **kwargs)  # type: ignore[arg-type]
    for h, g, c in blocks[:5]:
        est.update(h, g, contiguous=c)
    copy = est.copy()
    pickled = pickle.loads(pickle.dumps(est))
    restored = RecursiveLeastSquares.from_state(est.state())
    for h, g, c in blocks[5:]:
        want = est.update(h, g, contiguous=c)
        for other in (copy, pickled, restored):
            got = other.update(h, g, contiguous=c)
            assert got.tobytes() == want.tobytes()
    for other in (copy, pickled, restored):
        assert _state(other) == _state(est)
    # the copy does not share the original's state: updating it leaves the original alone
    before = _state(est)
    copy.update(*blocks[0][:2])
    assert _state(est) == before and _state(copy) != before


def test_a_new_estimate_covariance_is_the_one_updated() -> None:
    blocks = _blocks(2)
    est = RecursiveLeastSquares(N, M, method="sf", tau_min=1e-4, tau_max=1.0)
    fresh = RecursiveLeastSquares(N, M, method="sf", tau_min=1e-4, tau_max=1.0)
    est.update(*blocks[0][:2])  # builds the workspace
    fresh.update(*blocks[0][:2])
    cov = np.diag([1.0, 2.0, 3.0, 4.0]) * 1e-3
    est.set_estimate_covariance(cov)
    assert np.allclose(est.estimate_covariance, cov, rtol=1e-15, atol=0)
    fresh = pickle.loads(pickle.dumps(fresh))  # a state without a workspace
    fresh.set_estimate_covariance(cov)
    for h, g, c in blocks[1:]:
        assert (
            est.update(h, g, contiguous=c).tobytes() == fresh.update(h, g, contiguous=c).tobytes()
        )
    assert _state(est) == _state(fresh)
