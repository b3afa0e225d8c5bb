"""Speed work keeps the results (issue 13): the midday window's metrics against recorded ones.

The reference values were recorded on main at 2003f82, before the cycle's speed-ups (the
RLS kernel, the margin, the forecast, the controller's fast paths). A change that moves
them on purpose (another issue's) records new ones here and says so in its commit.
Re-recorded for the interval defaults of issue 9 (``estimation.drift`` 0.3 -> 0.1,
``estimation.model_error`` 0.02): robust's metrics and both PINAWs moved; non-robust's
estimates and voltages did not (the defaults touch the intervals only).
Re-recorded for probing on by default (``control.probe_share`` 0 -> 0.05) with
``estimation.drift`` 0.1 -> 0.05: robust's and non-robust's setpoints, voltages and
estimates moved; the oracle's did not (it is never probed). Re-recorded for the separate
Kp, Kq of the loads reported as the segment their combination and the physical signs allow
(``sign_bounded``): only ``Kp[B11,B03]``'s RMSE moved (the loads' buses are not a plant's,
so the setpoints, voltages and the plants' estimates are the same to the bit).
Re-recorded for the interval defaults chosen after the sign bound (``estimation.drift``
0.05 -> 0.005, ``estimation.model_error`` 0.02 -> 0.03): robust's setpoints moved (its
intervals did); non-robust's voltages and estimates did not, only its PINAW and the loads'
segment (which the combination's interval sets).
Re-recorded for the decoupled regressors (``estimation.decouple`` true, ``drift`` 0.0025,
``model_error`` 0.01) and the nominal floor's weight 1e3 -> 1: every controller's estimates
moved, robust's and non-robust's setpoints with them; the oracle's voltages and curtailment
did not (true coefficients, never probed, no floor).
Re-recorded for the reactive probes (``control.probe_q_depth`` 0 -> 0.4): robust's and
non-robust's setpoints, voltages and estimates moved (PV2's Q is probed); the oracle's did
not (it is never probed).
Re-recorded for the seed day's reactive probes (``estimation.seed_probe_q_depth`` 0 -> 0.8):
the seed moved, so every controller's estimates did, robust's and non-robust's setpoints
and voltages with them; the oracle's voltages and curtailment did not (true coefficients).

The tolerances are the solver's noise, not zero: a reordered floating-point sum in the
estimator moves the QP's answers by ~1e-6 kW, the voltages by ~1e-10 pu and the
estimates' RMSE by ~1e-6 relative; a real change of behaviour moves them by far more.
"""

from __future__ import annotations

import pytest

from voltsense.simulation.engine import prepare, simulate

MIDDAY = ["time.start_s=41400", "time.duration_s=1800"]  # 11:30-12:00 UTC

RECORDED = {
    "robust": {
        "voltage.max_pu": 1.0414675265485767,
        "voltage.min_pu": 0.9937820866668353,
        "voltage.seconds_above_max": 31.0,
        "voltage.violation_pu_s": 0.0427706723390755,
        "curtailment.delivered_kwh": 14.116669813817706,
        "curtailment.curtailed_kwh": 3.451430404129285,
        "estimation.Kp[B09,B09].rmse": 0.029868501484236976,
        "estimation.Kp[B09,B09].pinaw": 0.3135327173795226,
        "estimation.Kp[B11,B03].rmse": 0.1825884249666083,
    },
    "nonrobust": {
        "voltage.max_pu": 1.0414675265485767,
        "voltage.min_pu": 0.9938006538034612,
        "voltage.seconds_above_max": 31.0,
        "voltage.violation_pu_s": 0.04277964899013087,
        "curtailment.delivered_kwh": 14.17113174733112,
        "curtailment.curtailed_kwh": 3.396968470615871,
        "estimation.Kp[B09,B09].rmse": 0.031165259560135994,
        "estimation.Kp[B09,B09].pinaw": 0.30930852886878796,
        "estimation.Kp[B11,B03].rmse": 0.1845900940364344,
    },
    "oracle": {
        "voltage.min_pu": 0.9937884126642073,
        "voltage.violation_pu_s": 0.042776955733184074,
        "curtailment.curtailed_kwh": 3.3882941408320217,
        "estimation.Kp[B09,B09].rmse": 0.024362399107255604,
    },
}
#: Relative tolerance per metric family (see the module docstring).
RTOL = {"voltage": 1e-8, "curtailment": 1e-6, "estimation": 1e-5}


@pytest.fixture(scope="module")
def midday():
    return prepare("desl-2022-07-18", overrides=MIDDAY)


def _get(metrics: dict[str, object], dotted: str) -> float:
    family, rest = dotted.split(".", 1)
    if family == "estimation":
        name, field = rest.rsplit(".", 1)
        return float(metrics[family][name][field])  # type: ignore[index]
    return float(metrics[family][rest])  # type: ignore[index]


@pytest.mark.parametrize("controller", sorted(RECORDED))
def test_midday_metrics_equal_the_recorded_ones(midday, controller: str) -> None:
    metrics = simulate(midday, controller).metrics
    for dotted, expected in RECORDED[controller].items():
        got = _get(metrics, dotted)
        rtol = RTOL[dotted.split(".", 1)[0]]
        assert got == pytest.approx(expected, rel=rtol, abs=0.0), dotted
