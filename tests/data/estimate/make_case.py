"""Regenerate ``measurements.csv`` and ``expected.json`` of this reference case.

Run from the repository root: ``.venv/bin/python tests/data/estimate/make_case.py``.
The data follow the linear voltage model exactly (known coefficients), with white
measurement noise on the voltage levels, and then get a known set of defects
(see README.md). Deterministic: seed 20220718.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd

HERE = Path(__file__).resolve().parent
SEED = 20220718
N_ROWS = 1800  # 30 min at 1 s
START = pd.Timestamp("2022-07-18T10:00:00Z")

# True coefficients, oriented [output, injection]: outputs B03, B05; injections B03, B05.
KP_PU_PER_KW = np.array([[2.0e-3, 0.8e-3], [0.8e-3, 3.0e-3]])
KQ_PU_PER_KVAR = np.array([[0.6e-3, 0.2e-3], [0.2e-3, 0.9e-3]])
KV0_PU_PER_PU = np.array([1.0, 1.0])
NOISE_VM_PU = 5e-5  # white noise on each measured voltage level


def main() -> None:
    rng = np.random.default_rng(SEED)
    t = START + pd.to_timedelta(np.arange(N_ROWS), unit="s")
    p = np.cumsum(rng.normal(0.0, 1.0, (N_ROWS, 2)), axis=0) + np.array([-5.0, 8.0])
    q = np.cumsum(rng.normal(0.0, 0.5, (N_ROWS, 2)), axis=0) + np.array([-1.0, 0.5])
    v0 = 1.02 + np.cumsum(rng.normal(0.0, 2e-5, N_ROWS))
    v0[900:] += 0.00625  # an upstream tap step
    v = (
        np.array([1.01, 1.015])
        + (p - p[0]) @ KP_PU_PER_KW.T
        + (q - q[0]) @ KQ_PU_PER_KVAR.T
        + np.outer(v0 - v0[0], KV0_PU_PER_PU)
    )
    vm01 = v0 + rng.normal(0.0, NOISE_VM_PU, N_ROWS)
    vm = v + rng.normal(0.0, NOISE_VM_PU, (N_ROWS, 2))
    frame = pd.DataFrame(
        {
            "timestamp": t.strftime("%Y-%m-%dT%H:%M:%SZ"),
            "vm_pu.B01": [f"{x:.7f}" for x in vm01],
            "vm_pu.B03": [f"{x:.7f}" for x in vm[:, 0]],
            "vm_pu.B05": [f"{x:.7f}" for x in vm[:, 1]],
            "p_kw.B03": [f"{x:.4f}" for x in p[:, 0]],
            "p_kw.B05": [f"{x:.4f}" for x in p[:, 1]],
            "q_kvar.B03": [f"{x:.4f}" for x in q[:, 0]],
            "q_kvar.B05": [f"{x:.4f}" for x in q[:, 1]],
            "operator_note": "",
        }
    ).astype(object)

    # Defects, each at a fixed row of the clean series (before rows are inserted).
    gap = list(range(1200, 1260))  # 60 s missing
    garbage = {
        (300, "vm_pu.B03"): "ERR",
        (410, "p_kw.B05"): "--",
        (520, "q_kvar.B03"): "1.0.3",
        (1400, "vm_pu.B05"): "n/a?",
        (1500, "p_kw.B03"): "12,5",
    }
    empty = [(610, "vm_pu.B01"), (700, "q_kvar.B05"), (1600, "p_kw.B05")]
    out_of_range = [(800, "vm_pu.B05")]  # a -999 sentinel
    for (r, c), text in garbage.items():
        frame.loc[r, c] = text
    for r, c in empty:
        frame.loc[r, c] = ""
    for r, c in out_of_range:
        frame.loc[r, c] = "-999"
    frame.loc[100, "operator_note"] = "maintenance"
    rows = [frame.iloc[i].tolist() for i in range(N_ROWS) if i not in gap]
    index = [i for i in range(N_ROWS) if i not in gap]

    def insert_after(clean_row: int, row: list[object]) -> None:
        rows.insert(index.index(clean_row) + 1, row)
        index.insert(index.index(clean_row) + 1, -1)

    duplicates = [150, 151, 990, 1700]  # repeated right after the original
    for r in duplicates:
        insert_after(r, frame.iloc[r].tolist())
    late = [(500, 480), (1000, 995)]  # (after row, copy of an earlier row's time)
    for after, earlier in late:
        row = frame.iloc[after].tolist()
        row[0] = frame.iloc[earlier, 0]
        row[0] = (pd.Timestamp(row[0]) + pd.Timedelta("0.5s")).strftime("%Y-%m-%dT%H:%M:%S.%fZ")
        insert_after(after, row)
    bad_times = [250, 1300, 1750]
    for r in bad_times:
        row = frame.iloc[r].tolist()
        row[0] = "not-a-time"
        insert_after(r, row)
    pd.DataFrame(rows, columns=frame.columns).to_csv(HERE / "measurements.csv", index=False)

    expected = {
        "rows_read": N_ROWS - len(gap) + len(duplicates) + len(late) + len(bad_times),
        "rows_usable": N_ROWS - len(gap),
        "unparsable_timestamps": len(bad_times),
        "duplicate_timestamps": len(duplicates),
        "out_of_order": len(late),
        "unparsable_cells": len(garbage),
        "nan_cells": len(empty),
        "out_of_range_cells": len(out_of_range),
        "gaps": 1,
        "gap_seconds": float(len(gap)),
        "ignored_columns": ["operator_note"],
        "slack_bus": "B01",
        "output_buses": ["B03", "B05"],
        "kp_pu_per_kw": KP_PU_PER_KW.tolist(),
        "kq_pu_per_kvar": KQ_PU_PER_KVAR.tolist(),
        "kv0_pu_per_pu": KV0_PU_PER_PU.tolist(),
        "noise_vm_pu": NOISE_VM_PU,
    }
    (HERE / "expected.json").write_text(json.dumps(expected, indent=2) + "\n")


if __name__ == "__main__":
    main()
