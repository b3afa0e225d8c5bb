"""Outcome metrics on hand-computed cases."""

from __future__ import annotations

import numpy as np
import pytest

from voltsense.simulation.outcome import curtailment_metrics, timing_metrics, voltage_metrics


def test_voltage_metrics_hand_case():
    v = np.array([[1.00, 1.03], [1.05, 1.041], [0.95, 1.0], [np.nan, 1.0]])
    m = voltage_metrics(v, v_min_pu=0.96, v_max_pu=1.04)
    assert m["max_pu"] == pytest.approx(1.05)
    assert m["min_pu"] == pytest.approx(0.95)
    assert m["seconds_above_max"] == 1.0
    assert m["seconds_below_min"] == 1.0
    # Worst bus each second: 0.01 above at t=1, 0.01 below at t=2.
    assert m["violation_pu_s"] == pytest.approx(0.02)


def test_curtailment_metrics_hand_case():
    avail = np.full((3600, 2), 10.0)  # two plants, 10 kW for an hour
    delivered = avail.copy()
    delivered[:, 0] = 5.0
    m = curtailment_metrics(avail, delivered)
    assert m["available_kwh"] == pytest.approx(20.0)
    assert m["delivered_kwh"] == pytest.approx(15.0)
    assert m["curtailed_kwh"] == pytest.approx(5.0)
    assert m["curtailed_share"] == pytest.approx(0.25)


def test_timing_metrics_ignore_nan():
    m = timing_metrics([1.0, 2.0, np.nan, 3.0], fallbacks=1, wall_s=2.5)
    assert m["cycles"] == 3 and m["cycle_ms_max"] == 3.0 and m["cycle_ms_p50"] == 2.0
    assert m["fallbacks"] == 1 and m["wall_s"] == 2.5
