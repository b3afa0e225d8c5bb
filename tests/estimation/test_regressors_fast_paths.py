"""build_regressors' per-cycle shortcuts (issue 13): a cached layout, float seconds read as
they are, no copy when every pair is kept; the same regressors as the general paths."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from voltsense.errors import InputDataError
from voltsense.estimation.regressors import build_regressors

RNG = np.random.default_rng(4)
V = 1 + 0.01 * RNG.normal(size=(31, 3))
P = RNG.normal(size=(31, 2))
Q = RNG.normal(size=(31, 2))
VS = 1 + 0.001 * RNG.normal(size=31)
NAMES = {"output_buses": ["B2", "B3", "B4"], "injection_buses": ["B3", "B4"], "slack_bus": "B1"}


def test_float_seconds_and_datetimes_give_the_same_regressors() -> None:
    seconds = 1.7e9 + np.arange(31.0)
    stamps = pd.to_datetime(seconds, unit="s", utc=True)
    a = build_regressors(V, P, Q, vm_slack_pu=VS, timestamps=seconds, max_step_s=1.5, **NAMES)
    b = build_regressors(V, P, Q, vm_slack_pu=VS, timestamps=stamps, max_step_s=1.5, **NAMES)
    assert a.H.tobytes() == b.H.tobytes() and a.Gamma.tobytes() == b.Gamma.tobytes()
    assert a.layout is b.layout  # built once for these names
    assert np.array_equal(seconds, 1.7e9 + np.arange(31.0))  # read, not written


def test_kept_pairs_are_the_general_paths_rows() -> None:
    full = build_regressors(V, P, Q, vm_slack_pu=VS, deadband_kw=0.5, **NAMES)
    assert full.H.flags.c_contiguous and full.n_samples == 30
    v = V.copy()
    v[10, 1] = np.nan  # drops the pairs 9-10 and 10-11
    gappy = build_regressors(v, P, Q, vm_slack_pu=VS, deadband_kw=0.5, **NAMES)
    keep = np.ones(30, dtype=bool)
    keep[[9, 10]] = False
    assert gappy.H.flags.c_contiguous
    assert gappy.H.tobytes() == np.ascontiguousarray(full.H[keep]).tobytes()
    assert gappy.Gamma.tobytes() == np.ascontiguousarray(full.Gamma[keep]).tobytes()


def test_a_cached_layout_still_checks_the_counts() -> None:
    with pytest.raises(InputDataError, match="injection_buses"):
        build_regressors(V, P, Q, vm_slack_pu=VS, **(NAMES | {"injection_buses": ["B3"]}))
