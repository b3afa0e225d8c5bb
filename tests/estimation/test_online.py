"""Either online estimator behind one interface: state round trips and the dispatch back."""

from __future__ import annotations

import json

import numpy as np
import pytest

from voltsense.errors import ConfigError
from voltsense.estimation import BiasCompensatedLS, RecursiveLeastSquares
from voltsense.estimation.online import estimator_from_state, estimator_kind


def _rows(seed: int = 0, n: int = 600) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    h = rng.normal(size=(n, 4))
    x = rng.normal(size=(4, 2))
    return h, h @ x + 0.1 * rng.normal(size=(n, 2))


def test_bias_compensated_state_continues_bit_for_bit() -> None:
    h, g = _rows()
    chain = np.ones(len(h), dtype=bool)
    chain[[0, 250]] = False
    h[100, 1] = np.nan  # a skipped row inside the first part
    a = BiasCompensatedLS(
        4, 2, theta=-0.97, theta_limit=0.97, forgetting=0.999, max_noise_share=0.95, drift=1
    )
    a.update(h[:300], g[:300], contiguous=chain[:300])
    b = estimator_from_state(json.loads(json.dumps(a.state())))
    assert isinstance(b, BiasCompensatedLS)
    c = a.copy()
    for est in (a, b, c):
        est.update(h[300:], g[300:], contiguous=chain[300:])
    for other in (b, c):
        np.testing.assert_array_equal(a.coef, other.coef)
        np.testing.assert_array_equal(a.half_width(0.99), other.half_width(0.99))
        np.testing.assert_array_equal(a.estimate_covariance, other.estimate_covariance)
        assert (other.n_updates, other.n_skipped) == (a.n_updates, a.n_skipped)


def test_a_state_that_ended_on_a_skipped_row_breaks_the_next_chain() -> None:
    h, g = _rows(1)
    h[299] = np.nan
    a = BiasCompensatedLS(4, 2, theta=-0.9)
    a.update(h[:300], g[:300])
    b = BiasCompensatedLS.from_state(a.state())
    a.update(h[300:], g[300:])
    b.update(h[300:], g[300:])
    np.testing.assert_array_equal(a.coef, b.coef)


def test_the_dispatch_knows_both_kinds_and_names_the_bad_one() -> None:
    h, g = _rows(2)
    rls = RecursiveLeastSquares(4, 2, method="sf")
    rls.update(h, g)
    assert estimator_kind(rls.state()) == "rls"
    assert isinstance(estimator_from_state(rls.state()), RecursiveLeastSquares)
    bc = BiasCompensatedLS(4, 2)
    assert estimator_kind(bc.state()) == "bc"
    with pytest.raises(ConfigError, match="format 'nonsense'"):
        estimator_from_state({"format": "nonsense"})


def test_a_truncated_state_names_every_missing_key() -> None:
    state = BiasCompensatedLS(4, 2).state()
    del state["lag"], state["energy"]
    with pytest.raises(ConfigError) as err:
        BiasCompensatedLS.from_state(state)
    assert "'lag'" in str(err.value) and "'energy'" in str(err.value)
    state = BiasCompensatedLS(4, 2).state()
    state["a"] = [1.0, 2.0]
    with pytest.raises(ConfigError, match="wrong size"):
        BiasCompensatedLS.from_state(state)


def test_the_model_error_widens_every_interval_in_quadrature() -> None:
    h, g = _rows(3)
    plain = BiasCompensatedLS(4, 2, theta=-0.9)
    wide = BiasCompensatedLS(4, 2, theta=-0.9, model_error=0.01)
    plain.update(h, g)
    wide.update(h, g)
    np.testing.assert_array_equal(plain.coef, wide.coef)
    expected = np.hypot(plain.half_width(0.95), 1.959963984540054 * 0.01 * plain.coef)
    np.testing.assert_allclose(wide.half_width(0.95), expected, rtol=1e-12)
    assert BiasCompensatedLS.from_state(wide.state()).model_error == 0.01
    with pytest.raises(ConfigError, match="model_error"):
        BiasCompensatedLS(4, 2, model_error=-0.1)


def _jackknifed(n_features: int = 4, n_outputs: int = 2, **kw: float) -> BiasCompensatedLS:
    return BiasCompensatedLS(
        n_features, n_outputs, jackknife_blocks=6, jackknife_block_rows=200, **kw
    )


def test_the_jackknife_state_continues_bit_for_bit_and_a_long_call_is_cut_in_blocks() -> None:
    h, g = _rows(4, n=3000)
    a = _jackknifed()
    a.update(h[:1700], g[:1700])
    # 1 700 rows in blocks of 200, the last 6 kept: the older rows are the 7th group
    assert [blk.rows for blk in a._blocks] == [200] * 5 + [100]
    b = BiasCompensatedLS.from_state(json.loads(json.dumps(a.state())))
    for est in (a, b):
        for start in range(1700, 3000, 30):  # the loop's cycles
            est.update(h[start : start + 30], g[start : start + 30])
    np.testing.assert_array_equal(a.half_width(), b.half_width())
    assert a.jackknife_variance() is not None
    one = BiasCompensatedLS(4, 2)
    one.update(h, g)
    np.testing.assert_allclose(a.coef, one.coef, rtol=1e-10)  # blocks change no estimate


def test_the_jackknife_counts_a_coefficient_that_moves() -> None:
    rng = np.random.default_rng(5)
    n = 4000
    h = rng.normal(size=(n, 2))
    steady = np.array([[1.0], [0.5]])
    drift = np.linspace(0.8, 1.2, n)  # the first coefficient moves by 40 % over the rows
    noise = 0.05 * rng.normal(size=(n, 1))
    still, moving = (_jackknifed(2, 1, forgetting=0.9995) for _ in range(2))
    still.update(h, h @ steady + noise)
    moving.update(h, h[:, :1] * drift[:, None] + 0.5 * h[:, 1:] + noise)
    for est in (still, moving):
        var = est.jackknife_variance()
        assert var is not None and np.all(var > 0)
    sandwich = still.estimate_covariance[0, 0] * still.noise_variance[0]
    # data that follow the model: the jackknife agrees with the sandwich within its noise
    assert 0.3 < still.jackknife_variance()[0, 0] / sandwich < 3.0
    # a moving coefficient: the stretches disagree and the interval widens
    assert moving.jackknife_variance()[0, 0] > 5 * still.jackknife_variance()[0, 0]
    assert moving.half_width()[0, 0] > still.half_width()[0, 0]
