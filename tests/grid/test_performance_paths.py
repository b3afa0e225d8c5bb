"""The fast paths of issue 13 give the answers of the plain ones."""

from __future__ import annotations

import numpy as np
import pytest

from voltsense.grid import powerflow
from voltsense.grid.threads import _blas_controllers, single_threaded
from voltsense.networks import desl_microgrid


def _injections(n_t: int, n_bus: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    p = rng.uniform(-15.0, 20.0, (n_t, n_bus))
    q = rng.uniform(-5.0, 5.0, (n_t, n_bus))
    return p, q


def test_blocks_do_not_change_a_snapshot(monkeypatch: pytest.MonkeyPatch) -> None:
    """Cut into blocks of 7 (so the blocks' edges fall anywhere), a batch gives what one
    block gives: each snapshot's iterations are its own (the same count; the values differ
    only by the matrix product's rounding, which depends on the block's shape)."""
    network = desl_microgrid()
    p, q = _injections(50, network.n_bus)
    vm0 = np.linspace(0.98, 1.04, 50)
    whole = network.power_flow(p, q, vm_slack_pu=vm0)
    monkeypatch.setattr(powerflow, "_chunk_rows", lambda n_l: 7)
    blocks = network.power_flow(p, q, vm_slack_pu=vm0)
    assert np.array_equal(whole.iterations, blocks.iterations)
    assert np.array_equal(whole.converged, blocks.converged)
    assert np.max(np.abs(whole.vm_pu - blocks.vm_pu)) < 1e-14
    assert np.max(np.abs(whole.va_degree - blocks.va_degree)) < 1e-11
    np.testing.assert_allclose(whole.p_kw, blocks.p_kw, rtol=1e-12, atol=1e-9)
    # and a snapshot alone has the batch's iteration count
    one = network.power_flow(p[17], q[17], vm_slack_pu=vm0[17])
    assert one.iterations == whole.iterations[17]
    assert np.max(np.abs(one.vm_pu - whole.vm_pu[17])) < 1e-14


def test_block_size_fits_the_cache_and_stays_in_bounds() -> None:
    assert powerflow._chunk_rows(13) == 504  # DESL
    assert powerflow._chunk_rows(1) == 4096
    assert powerflow._chunk_rows(400) == 64
    for n_l in (1, 13, 43, 58, 128, 399):
        rows = powerflow._chunk_rows(n_l)
        assert 64 <= rows <= 4096
        assert rows * n_l * 160 <= (1 << 20) or rows == 64


def test_single_threaded_pins_and_restores() -> None:
    libs = _blas_controllers()
    if not libs:
        pytest.skip("no BLAS library that threadpoolctl can drive")
    before = [lib.num_threads for lib in libs]
    with single_threaded():
        assert all(lib.num_threads == 1 for lib in libs)
        with single_threaded():  # re-entrant
            assert all(lib.num_threads == 1 for lib in libs)
        assert all(lib.num_threads == 1 for lib in libs)
    assert [lib.num_threads for lib in libs] == before
    with single_threaded(False):
        assert [lib.num_threads for lib in libs] == before


def test_one_snapshot_coefficients_equal_the_batched_ones() -> None:
    network = desl_microgrid()
    p, q = _injections(5, network.n_bus, seed=1)
    batch = network.power_flow(p, q)
    together = network.sensitivities(batch)
    for t in range(5):
        alone = network.sensitivities(batch.snapshot(t))
        np.testing.assert_allclose(alone.kp_pu_per_kw, together.kp_pu_per_kw[t], rtol=1e-12)
        np.testing.assert_allclose(alone.kq_pu_per_kvar, together.kq_pu_per_kvar[t], rtol=1e-12)
        np.testing.assert_allclose(alone.kv0_pu_per_pu, together.kv0_pu_per_pu[t], rtol=1e-12)


@pytest.mark.parametrize("sparse_buses", [1000, 2])
def test_needed_coefficients_equal_the_full_ones(
    monkeypatch: pytest.MonkeyPatch, sparse_buses: int
) -> None:
    """``coefficients_at`` (dense and sparse factorisation) picks the same entries as the
    whole inverse, slack rows and columns 0, NaN for a snapshot that did not converge."""
    from voltsense.grid import sensitivity

    monkeypatch.setattr(sensitivity, "SPARSE_BUSES", sparse_buses)
    network = desl_microgrid()
    p, q = _injections(4, network.n_bus, seed=2)
    batch = network.power_flow(p, q)
    full = network.sensitivities(batch)
    outs = np.array([0, 3, 5, 13])
    ins = np.array([2, 0, 8, 10])
    kp, kq = sensitivity.coefficients_at(
        network.ybus, batch, s_base_mva=network.s_base_mva, outputs=outs, inputs=ins
    )
    np.testing.assert_allclose(kp, full.kp_pu_per_kw[:, outs][:, :, ins], rtol=1e-10, atol=1e-16)
    np.testing.assert_allclose(kq, full.kq_pu_per_kvar[:, outs][:, :, ins], rtol=1e-10, atol=1e-16)
    assert np.all(kp[:, 0] == 0) and np.all(kp[:, :, 1] == 0)
    one_p, _ = sensitivity.coefficients_at(
        network.ybus, batch.snapshot(1), s_base_mva=network.s_base_mva, outputs=outs, inputs=ins
    )
    np.testing.assert_allclose(one_p, kp[1], rtol=1e-12)
    p_bad = p.copy()
    p_bad[2] = 1e6  # collapse
    bad = network.power_flow(p_bad, q)
    kp_bad, _ = sensitivity.coefficients_at(
        network.ybus, bad, s_base_mva=network.s_base_mva, outputs=outs, inputs=ins
    )
    assert np.all(np.isnan(kp_bad[2])) and np.all(np.isfinite(kp_bad[[0, 1, 3]]))
