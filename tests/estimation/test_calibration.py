"""Standardised errors of coefficient intervals (``voltsense.estimation.calibration``)."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from voltsense.errors import ConfigError, InputDataError
from voltsense.estimation.calibration import standardized_errors
from voltsense.estimation.intervals import z_score


def test_hand_case():
    z = z_score(0.99)
    frame = pd.DataFrame(
        {
            "name": ["Kp[B09,B09]", "Kp[B09,B09]", "Kp[B11,B11]"],
            "coef": [1.0, 3.0, 0.5],
            "true": [0.0, 0.0, 1.0],
            "half_width": [z, z, 2 * z],
        }
    )
    out = standardized_errors(frame, 0.99)
    assert list(out.index) == ["Kp[B09,B09]", "Kp[B11,B11]"]
    assert out.loc["Kp[B09,B09]", "rms"] == pytest.approx(np.sqrt(5.0))
    assert out.loc["Kp[B09,B09]", "mean"] == pytest.approx(2.0)
    assert out.loc["Kp[B09,B09]", "outside"] == pytest.approx(0.5)  # |3| > 2.576, |1| not
    assert out.loc["Kp[B11,B11]", "rms"] == pytest.approx(0.25)
    assert out.loc["Kp[B11,B11]", "mean"] == pytest.approx(-0.25)
    assert list(out["n"]) == [2, 1]


@pytest.mark.parametrize(("scale", "expected"), [(1.0, 1.0), (2.0, 0.5), (0.5, 2.0)])
def test_calibrated_too_wide_too_narrow(scale, expected):
    """Draws with known σ: RMS 1 when the half-width is z·σ, 1/2 when twice as wide."""
    rng = np.random.default_rng(0)
    sigma = rng.uniform(0.1, 2.0, 20_000)
    frame = pd.DataFrame(
        {
            "kind": "p",
            "bus": "B09",
            "wrt_bus": "B09",
            "true": 1.0,
            "coef": 1.0 + sigma * rng.normal(size=sigma.size),
            "half_width": scale * z_score(0.95) * sigma,
        }
    )
    out = standardized_errors(frame, confidence=0.95)
    assert list(out.index) == ["Kp[B09,B09]"]
    assert out["rms"].iloc[0] == pytest.approx(expected, rel=0.03)
    if scale == 1.0:
        assert out["outside"].iloc[0] == pytest.approx(0.05, abs=0.01)


def test_unusable_rows_are_not_counted():
    frame = pd.DataFrame(
        {
            "name": ["a", "a", "a", "b"],
            "coef": [1.0, np.nan, 2.0, 1.0],
            "true": [0.0, 0.0, 0.0, 0.0],
            "half_width": [z_score(0.99), 1.0, 0.0, 0.0],
        }
    )
    out = standardized_errors(frame)
    assert out.loc["a", "n"] == 1 and out.loc["a", "rms"] == pytest.approx(1.0)
    assert out.loc["b", "n"] == 0 and np.isnan(out.loc["b", "rms"])


def test_errors():
    with pytest.raises(InputDataError, match="true"):
        standardized_errors(pd.DataFrame({"name": ["a"], "coef": [1.0], "half_width": [1.0]}))
    with pytest.raises(InputDataError, match="kind"):
        standardized_errors(pd.DataFrame({"coef": [1.0], "half_width": [1.0], "true": [1.0]}))
    with pytest.raises(ConfigError):
        standardized_errors(
            pd.DataFrame({"name": ["a"], "coef": [1.0], "half_width": [1.0], "true": [1.0]}),
            confidence=1.0,
        )
