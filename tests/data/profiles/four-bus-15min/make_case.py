"""Write the four-bus reference case: net.json, profiles.csv, scenario.toml, expected.json.

Run from this folder: ``python make_case.py``. The expected injections are computed here by
hand from the pandapower tables and the multipliers (p_mw x scaling x multiplier, generator
sign), independently of voltsense.
"""

from __future__ import annotations

import json

import numpy as np
import pandapower as pp
import pandas as pd

net = pp.create_empty_network(name="four-bus", sn_mva=1.0)
b = [pp.create_bus(net, vn_kv=0.4, name=f"N{k}") for k in range(4)]
pp.create_ext_grid(net, bus=b[0], vm_pu=1.0)
for f, t in ((0, 1), (1, 2), (2, 3)):
    pp.create_line_from_parameters(
        net,
        b[f],
        b[t],
        length_km=0.1,
        r_ohm_per_km=0.3,
        x_ohm_per_km=0.08,
        c_nf_per_km=200.0,
        max_i_ka=0.15,
        name=f"N{f}-N{t}",
    )
pp.create_load(net, b[1], p_mw=0.010, q_mvar=0.003, scaling=0.5, name="L1")
pp.create_load(net, b[2], p_mw=0.004, q_mvar=0.001, name="L2")
pp.create_load(net, b[3], p_mw=0.050, q_mvar=0.0, name="L3", in_service=False)
pp.create_sgen(net, b[3], p_mw=0.020, q_mvar=0.0, sn_mva=0.022, type="PV", name="S1")
pp.create_sgen(net, b[2], p_mw=0.003, q_mvar=0.0, type="CHP", name="CHP")
pp.create_storage(net, b[1], p_mw=0.002, max_e_mwh=0.01, q_mvar=0.0, name="ST")
pp.to_json(net, "net.json")

# 15-min multipliers over the previous day and the day (UTC), for L1, L2 and CHP; the
# storage ST has no column: it stays at its p_mw all day (and a warning names it).
stamps = pd.date_range("2022-07-17", "2022-07-19", freq="15min", tz="UTC")
hours = (stamps - stamps[0]).total_seconds().to_numpy() / 3600.0
mult = pd.DataFrame(
    {
        "timestamp": stamps.strftime("%Y-%m-%dT%H:%M:%SZ"),
        "load.L1": np.round(0.6 + 0.4 * np.sin(2 * np.pi * hours / 24.0), 6),
        "load.L2": np.round(1.0 + 0.5 * np.cos(2 * np.pi * hours / 12.0), 6),
        "sgen.CHP": np.round(np.where((hours % 24) < 12, 1.0, 0.5), 6),
    }
)
mult.to_csv("profiles.csv", index=False)

day0 = pd.Timestamp("2022-07-18", tz="UTC")
rows = mult.assign(t=pd.to_datetime(mult["timestamp"]))
instants = [0, 900, 6 * 3600, 43200, 43200 + 900, 86400 - 900]
expected = []
for s in instants:
    r = rows[rows["t"] == day0 + pd.Timedelta(seconds=s)].iloc[0]
    expected.append(
        {
            "second": s,
            "p_kw": {
                "N1": -10.0 * 0.5 * r["load.L1"] - 2.0,
                "N2": -4.0 * r["load.L2"] + 3.0 * r["sgen.CHP"],
            },
            # N3: only the uncontrollable plant S1 (its pvlib MPP) and the out-of-service L3
            "q_kvar": {"N1": -3.0 * 0.5 * r["load.L1"], "N2": -1.0 * r["load.L2"], "N3": 0.0},
        }
    )
# Half-way between two samples (07:07:30 UTC), without the 1-s fluctuation: linear.
a = rows[rows["t"] == day0 + pd.Timedelta(hours=7)].iloc[0]
c = rows[rows["t"] == day0 + pd.Timedelta(hours=7, minutes=15)].iloc[0]
mid = 7 * 3600 + 450
expected_mid = {
    "second": mid,
    "p_kw": {"N1": -5.0 * (a["load.L1"] + c["load.L1"]) / 2 - 2.0},
}
case = {
    "scenario": "scenario.toml",
    "at_samples": expected,
    "between_samples_without_variability": expected_mid,
    "plants": [{"name": "S1", "bus": "N3", "kwp": 20.0, "s_kva": 22.0, "controllable": False}],
    "tolerance_kw": 1e-9,
}
with open("expected.json", "w") as fh:
    json.dump(case, fh, indent=2)
