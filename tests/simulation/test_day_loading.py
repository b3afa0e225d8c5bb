"""The line loading computed once after the run equals the twin's blocks one by one."""

from __future__ import annotations

import numpy as np

from voltsense.grid.loading import LineModel
from voltsense.simulation.engine import _day_loading, prepare


def test_after_the_run_equals_block_by_block():
    prep = prepare("desl-2022-07-18", overrides=["time.start_s=43200", "time.duration_s=600"])
    net = prep.network
    rng = np.random.default_rng(3)
    day = prep.inputs.day
    res = net.power_flow(day.p_kw, day.q_kvar, vm_slack_pu=day.vm_slack_pu)
    vm, va = res.vm_pu.copy(), res.va_degree.copy()
    vm[rng.random(vm.shape[0]) < 0.05] = np.nan  # unsolved seconds stay NaN
    lines = LineModel(net.lines, net.bus_names, net.vn_kv)
    blocks = np.full((vm.shape[0], lines.n_line), np.nan, dtype=np.float32)
    for c0 in range(0, vm.shape[0], 30):
        rows = slice(c0, c0 + 30)
        blocks[rows] = lines.loading_percent(vm[rows], va[rows])
    got = _day_loading(lines, vm, va)
    assert got.dtype == np.float32 and got.shape == blocks.shape
    assert got.tobytes() == blocks.tobytes()
    assert np.isnan(got).any() and np.isfinite(got).any()
