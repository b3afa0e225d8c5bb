"""Data-driven reference cases: inputs and pandapower's answer in tests/data/grid."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from voltsense.networks import desl_microgrid

DATA = Path(__file__).resolve().parents[1] / "data" / "grid"


@pytest.mark.parametrize("case", ["desl-snapshots"])
def test_reference_case(case):
    folder = DATA / case
    assert (folder / "README.md").exists()
    injections = pd.read_csv(folder / "injections.csv")
    expected = pd.read_csv(folder / "pandapower_result.csv")
    network = desl_microgrid()
    p = injections[[f"p_kw.{b}" for b in network.bus_names]].to_numpy()
    q = injections[[f"q_kvar.{b}" for b in network.bus_names]].to_numpy()
    result = network.power_flow(p, q, vm_slack_pu=injections["vm_slack_pu"].to_numpy())
    vm = expected[[f"vm_pu.{b}" for b in network.bus_names]].to_numpy()
    va = expected[[f"va_degree.{b}" for b in network.bus_names]].to_numpy()
    assert np.max(np.abs(result.vm_pu - vm)) <= 1e-8
    assert np.max(np.abs(result.va_degree - va)) <= 1e-6
