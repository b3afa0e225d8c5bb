"""The AR(1) recursion that replaced ``scipy.signal.lfilter``: the same numbers to the bit."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.signal import lfilter

import voltsense._ar1 as ar1


@pytest.fixture(params=["compiled", "numpy"])
def kernel(request, monkeypatch):
    if request.param == "numpy":
        monkeypatch.setattr(ar1, "_kernel", ar1._ar1_rows_numpy)
    else:
        monkeypatch.setattr(ar1, "_kernel", None)
    return request.param


def test_the_prewhitening_filter_equals_lfilter_bit_for_bit(kernel) -> None:
    rng = np.random.default_rng(0)
    x = rng.normal(size=(500, 16))
    theta = -0.61334
    prev = rng.normal(size=16)
    expected = lfilter([1.0], [1.0, theta], x, axis=0)
    assert ar1.ar1_filter(x, -theta).tobytes() == expected.tobytes()
    expected, _ = lfilter([1.0], [1.0, theta], x, axis=0, zi=(-theta * prev)[None, :])
    assert ar1.ar1_filter(x, -theta, prev).tobytes() == expected.tobytes()


def test_the_ornstein_uhlenbeck_filter_equals_lfilter_bit_for_bit(kernel) -> None:
    e = np.random.default_rng(1).normal(size=20_000)
    a = float(np.exp(-1.0 / 60.0))
    expected, _ = lfilter([1.0], [1.0, -a], e, zi=np.zeros(1))
    got = ar1.ar1_filter(e, a)
    assert got.shape == e.shape and got.tobytes() == expected.tobytes()


def test_edge_cases(kernel) -> None:
    assert ar1.ar1_filter(np.zeros((0, 3)), 0.5).shape == (0, 3)
    np.testing.assert_array_equal(ar1.ar1_filter(np.array([2.0]), 0.5, np.array(4.0)), [4.0])
    x = np.array([[1.0, 2.0], [0.0, 0.0]])
    np.testing.assert_array_equal(ar1.ar1_filter(x, -0.5), [[1.0, 2.0], [-0.5, -1.0]])


def test_a_broken_numba_falls_back_to_numpy(monkeypatch, caplog) -> None:
    import voltsense._numba

    def broken(fn):
        raise RuntimeError("no compiler here")

    monkeypatch.setattr(ar1, "_kernel", None)
    monkeypatch.setattr(voltsense._numba, "njit_cached", broken)
    x = np.random.default_rng(2).normal(size=(50, 2))
    got = ar1.ar1_filter(x, 0.3)
    assert ar1._kernel is ar1._ar1_rows_numpy
    assert got.tobytes() == lfilter([1.0], [1.0, -0.3], x, axis=0).tobytes()
    assert "numba unavailable" in caplog.text
