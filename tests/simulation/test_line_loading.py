"""The twin's line loading in a simulated day: result, lines.csv, details and report."""

from __future__ import annotations

import dataclasses

import numpy as np
import pandas as pd
import pytest

from voltsense.grid.loading import SUMMARY_COLUMNS
from voltsense.simulation.engine import prepare, simulate

WINDOW = ["time.start_s=43200", "time.duration_s=600"]


@pytest.fixture(scope="module")
def prep():
    return prepare("desl-2022-07-18", overrides=WINDOW)


def test_every_line_is_reported_and_within_ampacity(prep, tmp_path):
    result = simulate(prep, "robust")
    frame = result.line_loading
    assert tuple(frame.columns) == SUMMARY_COLUMNS
    assert len(frame) == len(prep.network.lines) == 13
    assert frame["max_loading_percent"].is_monotonic_decreasing
    assert np.all(frame["max_loading_percent"] > 0) and np.all(frame["max_loading_percent"] < 100)
    assert frame["seconds_over_100"].sum() == 0
    assert frame["mean_loading_percent"].le(frame["max_loading_percent"]).all()
    assert result.details["lines_over_ampacity"] == 0
    result.save(tmp_path, outputs="light")
    written = pd.read_csv(tmp_path / "lines.csv")
    assert list(written["line"]) == list(frame["line"])
    report = (tmp_path / "report.html").read_text()
    assert "Line loading" in report and "no line of 13 above its ampacity" in report


def test_a_line_over_its_ampacity_is_counted_and_named(prep, tmp_path):
    lines = prep.network.lines.copy()
    weak = lines.index[lines["name"] == "B10-B11"][0]  # the PV plant's feeder at B11
    lines.loc[weak, "max_i_a"] = 1.0
    network = prep.network
    network_weak = type(network).__new__(type(network))
    network_weak.__dict__.update(network.__getstate__())
    network_weak.lines = lines
    result = simulate(dataclasses.replace(prep, network=network_weak), "none")
    frame = result.line_loading.set_index("line")
    assert frame.loc["B10-B11", "seconds_over_100"] == 600
    assert frame.index[0] == "B10-B11"
    assert result.details["lines_over_ampacity"] == 1
    result.save(tmp_path, outputs="light")
    assert "1 of 13 lines above their ampacity" in (tmp_path / "report.html").read_text()
