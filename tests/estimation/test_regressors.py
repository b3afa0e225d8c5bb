"""Regressors from measurements: differences, gaps, slack feature, layout split/join."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from voltsense.errors import ConfigError, InputDataError
from voltsense.estimation import FeatureLayout, build_regressors, least_squares


def _series(t: int = 6):
    vm = np.array(
        [[1.00, 1.01], [1.01, 1.03], [1.03, 1.04], [1.02, 1.02], [1.05, 1.06], [1.0, 1.0]]
    )
    p = np.array([[1.0], [2.0], [4.0], [3.0], [7.0], [0.0]])
    q = np.array([[0.5], [0.0], [1.0], [1.0], [2.0], [0.0]])
    v0 = np.array([1.02, 1.02, 1.021, 1.019, 1.02, 1.02])
    return vm[:t], p[:t], q[:t], v0[:t]


def test_first_differences_by_hand() -> None:
    vm, p, q, v0 = _series()
    reg = build_regressors(
        vm,
        p,
        q,
        vm_slack_pu=v0,
        output_buses=["B03", "B05"],
        injection_buses=["B03"],
        slack_bus="B01",
    )
    assert reg.feature_names == ["p_kw.B03", "q_kvar.B03", "vm_pu.B01"]
    assert reg.layout.output_names == ["vm_pu.B03", "vm_pu.B05"]
    np.testing.assert_allclose(reg.H[0], [1.0, -0.5, 0.0])
    np.testing.assert_allclose(reg.H[2], [-1.0, 0.0, -0.002], atol=1e-15)
    np.testing.assert_allclose(reg.Gamma[1], [0.02, 0.01], atol=1e-15)
    np.testing.assert_array_equal(reg.index, [1, 2, 3, 4, 5])
    assert not reg.valid[0] and reg.valid[1:].all()


def test_nan_breaks_the_chain_never_interpolates() -> None:
    vm, p, q, v0 = _series()
    vm = vm.copy()
    vm[2, 1] = np.nan  # row 2 missing at one bus: pairs 1→2 and 2→3 dropped
    reg = build_regressors(vm, p, q, vm_slack_pu=v0)
    np.testing.assert_array_equal(reg.index, [1, 4, 5])
    assert reg.n_dropped_nan == 2
    # No row bridges the gap (1 → 3 would be p: 3 − 2 = 1 kW of fake excitation).
    np.testing.assert_allclose(reg.H[:, 0], [1.0, 4.0, -7.0])


def test_time_gaps_break_the_chain() -> None:
    vm, p, q, v0 = _series()
    start = pd.Timestamp("2022-07-18T00:00:00Z")
    ts = start + pd.to_timedelta([0.0, 1.0, 2.1, 3.0, 13.0, 14.0], unit="s")  # 10-s gap before 4
    reg = build_regressors(vm, p, q, vm_slack_pu=v0, timestamps=ts, max_step_s=1.5)
    np.testing.assert_array_equal(reg.index, [1, 2, 3, 5])
    assert reg.n_dropped_gap == 1
    # Default max step: 1.5 × the median step.
    reg2 = build_regressors(vm, p, q, vm_slack_pu=v0, timestamps=ts)
    np.testing.assert_array_equal(reg2.index, reg.index)
    # Seconds as plain numbers work too.
    secs = (ts - ts[0]).total_seconds().to_numpy()
    reg3 = build_regressors(vm, p, q, vm_slack_pu=v0, timestamps=secs)
    np.testing.assert_array_equal(reg3.index, reg.index)
    with pytest.raises(InputDataError, match="strictly increasing"):
        build_regressors(vm, p, q, vm_slack_pu=v0, timestamps=secs[::-1])


def test_slack_regressor_switch() -> None:
    vm, p, q, _v0 = _series()
    reg = build_regressors(vm, p, q, slack_regressor=False)
    assert reg.feature_names == ["p_kw.inj0", "q_kvar.inj0"]
    assert reg.layout.slack_bus is None
    with pytest.raises(ConfigError, match="needs vm_slack_pu"):
        build_regressors(vm, p, q)


def test_excitation_filter() -> None:
    vm, p, q, v0 = _series()
    p = p.copy()
    q = q.copy()
    p[3] = p[2] + 0.05
    q[3] = q[2] - 0.01  # pair 2→3 has |Δp|, |Δq| < 0.1
    reg = build_regressors(vm, p, q, vm_slack_pu=v0, excitation_threshold_kw=0.1)
    np.testing.assert_array_equal(reg.index, [1, 2, 4, 5])
    assert reg.n_dropped_no_excitation == 1


def test_unknown_options_and_shapes() -> None:
    vm, p, q, v0 = _series()
    with pytest.raises(ConfigError, match="unknown option 'slack'"):
        build_regressors(vm, p, q, slack=v0)  # type: ignore[call-arg]
    with pytest.raises(InputDataError, match="rows like vm_pu"):
        build_regressors(vm, p[:-1], q, vm_slack_pu=v0)
    with pytest.raises(InputDataError, match="output_buses"):
        build_regressors(vm, p, q, vm_slack_pu=v0, output_buses=["B03"])


def test_layout_split_orientation_and_join_round_trip() -> None:
    lay = FeatureLayout(("B03", "B05", "B07"), ("B03", "B09"), ("B03", "B09"), "B01")
    assert lay.n_features == 5 and lay.n_outputs == 3
    x = np.arange(15.0).reshape(5, 3)  # X[j, i]
    blocks = lay.split(x)
    # kp[i, j] = ∂v_i/∂p_j = X[j, i]
    assert blocks.kp_pu_per_kw.shape == (3, 2)
    assert blocks.kp_pu_per_kw[2, 1] == x[1, 2]
    assert blocks.kq_pu_per_kvar[0, 1] == x[3, 0]
    np.testing.assert_array_equal(blocks.kv0_pu_per_pu, x[4])
    np.testing.assert_array_equal(
        lay.join(blocks.kp_pu_per_kw, blocks.kq_pu_per_kvar, blocks.kv0_pu_per_pu), x
    )
    stack = np.stack([x, 2 * x])  # a leading time axis
    assert lay.split(stack).kp_pu_per_kw.shape == (2, 3, 2)
    with pytest.raises(InputDataError, match="expected"):
        lay.split(x[:4])
    with pytest.raises(ConfigError, match="more than once"):
        FeatureLayout(("B03", "B03"), ("B03",), ("B03",))


def test_end_to_end_orientation_against_a_known_model() -> None:
    """Noise-free data from known Kp, Kq, kv0: LS on the regressors recovers them."""
    rng = np.random.default_rng(0)
    t, n_out, n_inj = 200, 3, 2
    kp = rng.uniform(1e-4, 3e-3, (n_out, n_inj))
    kq = rng.uniform(1e-4, 1e-3, (n_out, n_inj))
    kv0 = np.array([1.0, 0.98, 1.01])
    p = np.cumsum(rng.normal(size=(t, n_inj)), axis=0)
    q = np.cumsum(rng.normal(size=(t, n_inj)), axis=0)
    v0 = 1.02 + np.cumsum(rng.normal(0, 1e-4, t))
    vm = 1.0 + p @ kp.T + q @ kq.T + np.outer(v0, kv0)
    reg = build_regressors(vm, p, q, vm_slack_pu=v0)
    blocks = reg.layout.split(least_squares(reg.H, reg.Gamma).coef)
    np.testing.assert_allclose(blocks.kp_pu_per_kw, kp, rtol=1e-8)
    np.testing.assert_allclose(blocks.kq_pu_per_kvar, kq, rtol=1e-8)
    np.testing.assert_allclose(blocks.kv0_pu_per_pu, kv0, rtol=1e-8)
