"""Regenerate this reference case with pandapower (run from the repository root).

.venv/bin/python tests/data/grid/desl-snapshots/make_reference.py
"""

from __future__ import annotations

import copy
import warnings
from pathlib import Path

import numpy as np
import pandapower as pp
import pandas as pd

from voltsense.networks import desl_pandapower

HERE = Path(__file__).resolve().parent
BUSES = [f"B{k:02d}" for k in range(1, 15)]


def main() -> None:
    rng = np.random.default_rng(20220718)
    rows = []
    results = []
    for snapshot in range(6):
        net = copy.deepcopy(desl_pandapower())
        p = rng.uniform(-25, 25, 14)
        q = rng.uniform(-8, 8, 14)
        p[0] = q[0] = 0.0
        vm0 = float(rng.uniform(0.98, 1.035))
        for k, bus in enumerate(BUSES[1:], start=1):
            pp.create_sgen(net, k, p_mw=p[k] / 1000, q_mvar=q[k] / 1000, name=bus)
        net.ext_grid["vm_pu"] = vm0
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            pp.runpp(net, tolerance_mva=1e-12, numba=False)
        rows.append(
            {
                "snapshot": snapshot,
                "vm_slack_pu": vm0,
                **{f"p_kw.{b}": p[k] for k, b in enumerate(BUSES)},
                **{f"q_kvar.{b}": q[k] for k, b in enumerate(BUSES)},
            }
        )
        results.append(
            {
                "snapshot": snapshot,
                **{f"vm_pu.{b}": net.res_bus.vm_pu.iat[k] for k, b in enumerate(BUSES)},
                **{f"va_degree.{b}": net.res_bus.va_degree.iat[k] for k, b in enumerate(BUSES)},
            }
        )
    pd.DataFrame(rows).to_csv(HERE / "injections.csv", index=False, float_format="%.12g")
    pd.DataFrame(results).to_csv(HERE / "pandapower_result.csv", index=False, float_format="%.15g")


if __name__ == "__main__":
    main()
