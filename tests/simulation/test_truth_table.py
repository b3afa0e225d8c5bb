"""The truth judged after the run: only the entries judged, equal to the whole inverse's."""

from __future__ import annotations

import numpy as np

from voltsense.simulation.engine import _batched_truth, _TruthTable, prepare


def test_batched_entries_equal_the_whole_inverse_per_snapshot() -> None:
    prep = prepare("desl-2022-07-18", overrides=["time.start_s=43200", "time.duration_s=120"])
    net = prep.network
    day = prep.inputs.day
    res = net.power_flow(day.p_kw, day.q_kvar, vm_slack_pu=day.vm_slack_pu)
    snaps = [(t, res.snapshot(t)) for t in range(0, 120, 7)]
    out_idx, inj = prep.pmu_idx[1:], prep.inj_idx
    table = _batched_truth(net, snaps, outputs=out_idx, inputs=inj)
    whole = _TruthTable.of_sensitivities(
        [(t, net.sensitivities(s)) for t, s in snaps], outputs=out_idx, inputs=inj
    )
    assert table.seconds == whole.seconds == [t for t, _ in snaps]
    assert table.kp.shape == (len(snaps), out_idx.size, inj.size)
    np.testing.assert_allclose(table.kp, whole.kp, rtol=1e-12, atol=0.0)
    np.testing.assert_allclose(table.kq, whole.kq, rtol=1e-12, atol=0.0)
    empty = _batched_truth(net, [], outputs=out_idx, inputs=inj)
    assert empty.kp.shape == (0, out_idx.size, inj.size) and empty.seconds == []
