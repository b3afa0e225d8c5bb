"""Built-in networks: the DESL microgrid of the paper and the CIGRE LV residential feeder.

pandapower is imported only where a pandapower net is built: importing it costs 2-3 s of a
fresh process (matplotlib, pandera, numba come with it), more than the rest of ``prepare``
(issue 13), and the DESL network is built from its line table directly.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pandas as pd
import scipy.sparse as sp

from voltsense.grid.branches import line_admittance
from voltsense.grid.network import Network

# The published 14-node line table (docs/grid.md): totals (not per km) R [Ω], X [Ω],
# B [S] (pi model), ampacity [A].
DESL_LINES: tuple[tuple[str, str, float, float, float, float], ...] = (
    ("B01", "B02", 0.01904, 0.0083566, 7.037e-6, 207),
    ("B02", "B03", 0.099, 0.00424115, 1.414e-6, 44),
    ("B02", "B04", 0.00952, 0.004178318, 3.519e-6, 207),
    ("B04", "B05", 0.0234, 0.003769911, 1.979e-6, 108),
    ("B04", "B06", 0.12705, 0.013854424, 7.587e-6, 82),
    ("B06", "B07", 0.0363, 0.003958407, 2.168e-6, 82),
    ("B04", "B08", 0.03878, 0.008576548, 5.718e-6, 135),
    ("B08", "B09", 0.00816, 0.003581416, 3.016e-6, 207),
    ("B08", "B10", 0.12705, 0.013854424, 7.587e-6, 82),
    ("B10", "B11", 0.099, 0.00424115, 1.414e-6, 44),
    ("B10", "B12", 0.04235, 0.004618141, 2.529e-6, 82),
    ("B12", "B13", 0.0363, 0.003958407, 2.168e-6, 82),
    ("B07", "B14", 0.02964, 0.004775221, 2.50699e-6, 108),
)
DESL_VN_KV = 0.4
DESL_F_HZ = 50.0


def desl_pandapower() -> Any:
    """The DESL microgrid as a pandapower network (B01 is the ``ext_grid``, 400 V).

    Each line is one 1-km section carrying the table's totals, so that pandapower's per-km
    parameters equal the published totals; the shunt susceptance becomes ``c_nf_per_km``.
    """
    import pandapower as pp

    net = pp.create_empty_network(name="DESL microgrid", f_hz=DESL_F_HZ, sn_mva=1.0)
    buses = {
        f"B{k:02d}": pp.create_bus(net, vn_kv=DESL_VN_KV, name=f"B{k:02d}") for k in range(1, 15)
    }
    pp.create_ext_grid(net, bus=buses["B01"], vm_pu=1.0, va_degree=0.0, name="MV grid (20 kV)")
    for f, t, r, x, b, amp in DESL_LINES:
        pp.create_line_from_parameters(
            net,
            from_bus=buses[f],
            to_bus=buses[t],
            length_km=1.0,
            r_ohm_per_km=r,
            x_ohm_per_km=x,
            c_nf_per_km=b / (2 * math.pi * DESL_F_HZ) * 1e9,
            max_i_ka=amp / 1000.0,
            name=f"{f}-{t}",
        )
    return net


def desl_microgrid() -> Network:
    """The 14-bus DESL microgrid of the paper (docs/grid.md): buses ``B01`` … ``B14``, B01 the
    slack.

    Built from :data:`DESL_LINES` with the arithmetic of
    :meth:`Network.from_pandapower` on :func:`desl_pandapower` (the line's shunt
    susceptance through pandapower's ``c_nf_per_km`` and back, the ampacity through
    ``max_i_ka``), so the two are equal to the last bit (tested), without pandapower.
    """
    names = tuple(f"B{k:02d}" for k in range(1, 15))
    position = {b: k for k, b in enumerate(names)}
    n_bus = len(names)
    vn_kv = np.full(n_bus, float(DESL_VN_KV))
    f = np.array([position[line[0]] for line in DESL_LINES], dtype=np.int64)
    t = np.array([position[line[1]] for line in DESL_LINES], dtype=np.int64)
    ones = np.ones(len(DESL_LINES))  # length_km and parallel
    r = np.array([line[2] for line in DESL_LINES]) * ones / ones
    x = np.array([line[3] for line in DESL_LINES]) * ones / ones
    c_nf = np.array([line[4] / (2 * math.pi * DESL_F_HZ) * 1e9 for line in DESL_LINES])
    b_s = 2 * np.pi * DESL_F_HZ * c_nf * 1e-9 * ones * ones
    g_s = np.zeros(len(DESL_LINES)) * 1e-6 * ones * ones
    max_i = np.array([line[5] / 1000.0 for line in DESL_LINES]) * 1000.0 * ones
    y = line_admittance(r, x, g_s, b_s, vn_kv[f], 1.0)
    rows = [np.array([f[k], f[k], t[k], t[k]]) for k in range(len(f))]
    cols = [np.array([f[k], t[k], f[k], t[k]]) for k in range(len(f))]
    vals = [np.array([y.y_ff[k], y.y_ft[k], y.y_tf[k], y.y_tt[k]]) for k in range(len(f))]
    rows.append(np.arange(n_bus))
    cols.append(np.arange(n_bus))
    vals.append(np.zeros(n_bus, dtype=complex))
    ybus = sp.csr_matrix(
        (np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(n_bus, n_bus)
    )
    ybus.sum_duplicates()
    lines = pd.DataFrame(
        [
            {
                "name": f"{a}-{b}",
                "from_bus": names[f[k]],
                "to_bus": names[t[k]],
                "r_ohm": r[k],
                "x_ohm": x[k],
                "b_s": b_s[k],
                "max_i_a": max_i[k],
            }
            for k, (a, b, *_) in enumerate(DESL_LINES)
        ],
        columns=["name", "from_bus", "to_bus", "r_ohm", "x_ohm", "b_s", "max_i_a"],
    )
    return Network(
        bus_names=names,
        vn_kv=vn_kv,
        ybus=ybus,
        s_base_mva=1.0,
        vm_slack_pu=1.0,
        va_slack_degree=0.0,
        p_kw=np.zeros(n_bus),
        q_kvar=np.zeros(n_bus),
        lines=lines,
        pandapower_bus={k: k for k in range(n_bus)},
        name="desl-microgrid",
        f_hz=DESL_F_HZ,
    )


def cigre_lv_residential_pandapower() -> Any:
    """The residential feeder of pandapower's CIGRE LV network, with its 20/0.4 kV transformer.

    The industrial and commercial feeders (buses ``Bus I*`` and ``Bus C*``) and everything
    attached to them are removed.
    """
    import pandapower.networks as pn
    import pandapower.toolbox as pp_toolbox

    net = pn.create_cigre_network_lv()
    drop = net.bus.index[net.bus["name"].str.match(r"Bus [IC]\d+")]
    pp_toolbox.drop_buses(net, drop, drop_elements=True)
    net.name = "CIGRE LV residential"
    return net


def cigre_lv_residential() -> Network:
    """The CIGRE LV residential feeder; the MV bus ``Bus 0`` (slack) is fused with ``Bus R0``."""
    return Network.from_pandapower(cigre_lv_residential_pandapower(), name="cigre-lv-residential")
