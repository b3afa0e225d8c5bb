"""The paper's estimation metrics on hand-computed cases (docs/method.md)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from voltsense.errors import ConfigError, InputDataError
from voltsense.metrics import cwc, picp, pinaw, rmse


def test_rmse_by_hand() -> None:
    # ‖(0, 1, −2)‖ / ‖(1, 2, 2)‖ = sqrt(5) / 3
    assert rmse([1.0, 2.0, 2.0], [1.0, 1.0, 4.0]) == pytest.approx(math.sqrt(5) / 3)
    assert rmse([1.0, -1.0], [1.0, -1.0]) == 0.0


def test_picp_by_hand_with_inclusive_bounds() -> None:
    x = [1.0, 2.0, 3.0, 4.0]
    lo = [0.5, 2.0, 3.5, 3.0]
    hi = [1.5, 2.5, 4.0, 4.0]  # 2.0 and 4.0 sit on a bound: inside; 3.0 is outside
    assert picp(x, lo, hi) == 0.75


def test_pinaw_by_hand() -> None:
    # widths 0.2, 0.4, 0.6; R = max |x| = 2 → 1.2 / (3 · 2) = 0.2
    lo = np.array([0.9, -2.2, 0.7])
    hi = np.array([1.1, -1.8, 1.3])
    assert pinaw(lo, hi, [1.0, -2.0, 1.0]) == pytest.approx(0.2)


def test_cwc_eta_cases() -> None:
    # η = 0 when PICP ≥ α: CWC = PINAW (the paper's Table II has CWC = PINAW at PICP = 1)
    assert cwc(1.0, 11.75) == 11.75
    assert cwc(0.99, 0.3) == 0.3
    # η = 1 when PICP < α: PINAW (1 + e^{−ν(PICP − α)}) = 0.1 (1 + e^{2})
    assert cwc(0.95, 0.1) == pytest.approx(0.1 * (1 + math.exp(2.0)))
    assert cwc(0.9, 0.1, alpha=0.95, nu=10.0) == pytest.approx(0.1 * (1 + math.exp(0.5)))
    out = cwc(np.array([1.0, 0.95]), np.array([0.2, 0.1]))
    assert isinstance(out, np.ndarray)
    np.testing.assert_allclose(out, [0.2, 0.1 * (1 + math.exp(2.0))])


def test_nan_samples_are_ignored() -> None:
    x = np.array([1.0, np.nan, 2.0, 2.0])
    e = np.array([1.0, 5.0, 1.0, np.nan])
    assert rmse(x, e) == pytest.approx(1 / math.sqrt(5))
    lo = np.array([0.0, 0.0, np.nan, 3.0])
    hi = np.array([2.0, 2.0, 3.0, 4.0])
    # valid samples: 0 (inside) and 3 (outside) → 0.5
    assert picp(x, lo, hi) == 0.5
    # widths 2 and 1 over M = 2, R = max(1, 2) = 2 → 3 / 4
    assert pinaw(lo, hi, x) == 0.75
    assert math.isnan(picp([np.nan], [0.0], [1.0]))  # type: ignore[arg-type]


def test_reduces_over_time_axis() -> None:
    x = np.array([[1.0, 10.0], [2.0, 20.0]])
    e = np.array([[1.0, 12.0], [2.0, 18.0]])
    out = rmse(x, e)
    assert isinstance(out, np.ndarray) and out.shape == (2,)
    np.testing.assert_allclose(out, [0.0, math.sqrt(8) / math.sqrt(500)])
    np.testing.assert_allclose(rmse(x.T, e.T, axis=1), out)
    np.testing.assert_allclose(picp(x, x - 1, x + 1), [1.0, 1.0])


def test_degenerate_and_bad_inputs() -> None:
    assert math.isnan(rmse([0.0, 0.0], [1.0, 1.0]))  # type: ignore[arg-type]
    assert math.isnan(pinaw([0.0], [1.0], [0.0]))  # type: ignore[arg-type]
    with pytest.raises(InputDataError, match="same shape"):
        picp([1.0, 2.0], [0.0], [3.0, 3.0])
    with pytest.raises(InputDataError, match="arrays over time"):
        rmse(1.0, 1.0)
    with pytest.raises(ConfigError, match="unknown option 'eta'"):
        cwc(1.0, 1.0, eta=1)  # type: ignore[call-arg]
    with pytest.raises(ConfigError, match="unknown option"):
        rmse([1.0], [1.0], norm=2)  # type: ignore[call-arg]
