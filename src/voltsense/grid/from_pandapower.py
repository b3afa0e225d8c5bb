"""Conversion of a balanced pandapower network into the arrays of a :class:`Network`.

Supported: lines, two-winding transformers (tap position and phase shift), shunts, loads,
static generators and storage (as injections, not network elements), closed bus-bus switches
(fused), open line/transformer switches (the branch stays connected at its other end, as in
pandapower), out-of-service elements (skipped). Everything else that is in service is
reported, all at once, as a :class:`~voltsense.errors.ConfigError`: a network that would be
solved wrongly is refused rather than approximated.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

import numpy as np
import pandas as pd
import scipy.sparse as sp
from numpy.typing import NDArray

from voltsense.errors import ConfigError
from voltsense.grid.branches import (
    BranchAdmittance,
    line_admittance,
    open_end_shunt,
    transformer_admittance,
)

# Element tables that would change the power flow but are not modelled here.
_UNSUPPORTED_TABLES = (
    "gen",
    "trafo3w",
    "impedance",
    "ward",
    "xward",
    "dcline",
    "motor",
    "asymmetric_load",
    "asymmetric_sgen",
    "svc",
    "ssc",
    "tcsc",
    "vsc",
    "line_dc",
    "source_dc",
    "load_dc",
)


@dataclass(frozen=True)
class ImportedNetwork:
    """Everything :class:`~voltsense.grid.network.Network` needs, taken from a pandapower net."""

    bus_names: tuple[str, ...]
    vn_kv: NDArray[np.float64]
    ybus: sp.csr_matrix
    s_base_mva: float
    f_hz: float
    vm_slack_pu: float
    va_slack_degree: float
    p_kw: NDArray[np.float64]
    q_kvar: NDArray[np.float64]
    pandapower_bus: dict[int, int]
    line_table: pd.DataFrame


def _in_service(df: pd.DataFrame) -> pd.DataFrame:
    if "in_service" not in df:
        return df
    return df[df["in_service"].astype(bool)]


def _describe(table: str, df: pd.DataFrame) -> list[str]:
    names = df["name"] if "name" in df else pd.Series([None] * len(df), index=df.index)
    return [
        f"{table} {idx}" + (f" ({name})" if isinstance(name, str) and name else "")
        for idx, name in names.items()
    ]


class _UnionFind:
    def __init__(self, items: Iterable[int]) -> None:
        self.parent = {i: i for i in items}

    def find(self, i: int) -> int:
        root = i
        while self.parent[root] != root:
            root = self.parent[root]
        while self.parent[i] != root:
            self.parent[i], i = root, self.parent[i]
        return root

    def union(self, a: int, b: int) -> None:
        ra, rb = self.find(a), self.find(b)
        if ra != rb:
            self.parent[max(ra, rb)] = min(ra, rb)


def _as_float(df: pd.DataFrame, column: str, default: float) -> NDArray[np.float64]:
    if column not in df:
        return np.full(len(df), default)
    return pd.to_numeric(df[column], errors="coerce").fillna(default).to_numpy(dtype=float)


def _tap_adjusted_voltages(
    trafo: pd.DataFrame, problems: list[str]
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """Rated voltages and phase shift with the tap changers in position (pandapower's rules)."""
    vn_hv = trafo["vn_hv_kv"].to_numpy(dtype=float).copy()
    vn_lv = trafo["vn_lv_kv"].to_numpy(dtype=float).copy()
    shift = _as_float(trafo, "shift_degree", 0.0).copy()
    for prefix in ("tap", "tap2"):
        if f"{prefix}_pos" not in trafo:
            continue
        kind = trafo.get(
            f"{prefix}_changer_type", pd.Series([None] * len(trafo), index=trafo.index)
        )
        side = trafo.get(f"{prefix}_side", pd.Series([None] * len(trafo), index=trafo.index))
        pos = _as_float(trafo, f"{prefix}_pos", np.nan)
        neutral = _as_float(trafo, f"{prefix}_neutral", np.nan)
        step_pct = _as_float(trafo, f"{prefix}_step_percent", 0.0)
        step_deg = _as_float(trafo, f"{prefix}_step_degree", 0.0)
        table = trafo.get(f"{prefix}_dependency_table", pd.Series(False, index=trafo.index))
        for k, (idx, kind_k) in enumerate(kind.items()):
            if pd.isna(kind_k) or kind_k in ("", None):
                continue  # pandapower applies no tap without a tap changer type
            if bool(table.iloc[k]) if not pd.isna(table.iloc[k]) else False:
                problems.append(
                    f"trafo {idx}: tabular tap characteristics ({prefix}_dependency_table) "
                    "are not supported"
                )
                continue
            if side.iloc[k] not in ("hv", "lv"):
                problems.append(
                    f"trafo {idx}: {prefix}_side must be 'hv' or 'lv', not {side.iloc[k]!r}"
                )
                continue
            diff = pos[k] - neutral[k]
            if not np.isfinite(diff):
                continue
            direction = 1.0 if side.iloc[k] == "hv" else -1.0
            vn = vn_hv if side.iloc[k] == "hv" else vn_lv
            if kind_k == "Ideal":
                if step_deg[k] != 0.0:
                    shift[k] += direction * diff * step_deg[k]
                else:
                    shift[k] += direction * 2.0 * np.rad2deg(np.arcsin(diff * step_pct[k] / 200.0))
            elif kind_k in ("Ratio", "Symmetrical"):
                du = vn[k] * step_pct[k] * diff / 100.0
                angle = np.deg2rad(step_deg[k])
                real = vn[k] + du * np.cos(angle)
                imag = du * np.sin(angle)
                shift[k] += np.rad2deg(np.arctan(direction * imag / real))
                vn[k] = np.hypot(real, imag)
            else:
                problems.append(
                    f"trafo {idx}: {prefix}_changer_type {kind_k!r} is not supported; "
                    "supported: 'Ratio', 'Symmetrical', 'Ideal'"
                )
    return vn_hv, vn_lv, shift


def import_pandapower(net: Any) -> ImportedNetwork:
    """Read a pandapower network; raise :class:`ConfigError` listing every unsupported element."""
    problems: list[str] = []
    source = (
        f"pandapower network {net.name!r}" if getattr(net, "name", "") else "pandapower network"
    )

    for table in _UNSUPPORTED_TABLES:
        if table in net and len(net[table]) and len(_in_service(net[table])):
            for element in _describe(table, _in_service(net[table])):
                problems.append(f"{element}: element type {table!r} is not supported")

    bus = net.bus[net.bus["in_service"].astype(bool)] if len(net.bus) else net.bus
    active = set(int(i) for i in bus.index)

    ext = _in_service(net.ext_grid)
    ext = ext[ext["bus"].isin(active)]
    if len(ext) != 1:
        problems.append(
            f"exactly one in-service ext_grid is required (the slack), found {len(ext)}"
            + (f": {', '.join(_describe('ext_grid', ext))}" if len(ext) else "")
        )

    loads = _in_service(net.load)
    for col in (
        "const_z_p_percent",
        "const_i_p_percent",
        "const_z_q_percent",
        "const_i_q_percent",
        "const_z_percent",
        "const_i_percent",
    ):
        if col in loads:
            bad = loads[pd.to_numeric(loads[col], errors="coerce").fillna(0.0) != 0.0]
            problems += [
                f"{e}: voltage-dependent load ({col}) is not supported"
                for e in _describe("load", bad)
            ]

    # Fuse buses joined by closed bus-bus switches.
    uf = _UnionFind(active)
    switch = net.switch if "switch" in net else pd.DataFrame()
    open_branch_ends: dict[tuple[str, int], set[int]] = {}
    if len(switch):
        for _, sw in switch.iterrows():
            closed = bool(sw["closed"])
            b = int(sw["bus"])
            if sw["et"] == "b":
                e = int(sw["element"])
                if closed and b in active and e in active:
                    uf.union(b, e)
            elif sw["et"] in ("l", "t") and not closed:
                key = ("line" if sw["et"] == "l" else "trafo", int(sw["element"]))
                open_branch_ends.setdefault(key, set()).add(b)

    groups: dict[int, list[int]] = {}
    for b in sorted(active):
        groups.setdefault(uf.find(b), []).append(b)

    slack_root = uf.find(int(ext["bus"].iloc[0])) if len(ext) == 1 else None
    roots = sorted(groups)
    if slack_root is not None:
        roots.remove(slack_root)
        roots.insert(0, slack_root)
    position = {root: k for k, root in enumerate(roots)}
    pp_to_pos = {b: position[uf.find(b)] for b in active}
    n_bus = len(roots)

    vn_kv = np.array([float(net.bus.at[root, "vn_kv"]) for root in roots])
    for root in roots:
        kvs = {float(net.bus.at[b, "vn_kv"]) for b in groups[root]}
        if len(kvs) > 1:
            problems.append(
                f"buses {groups[root]} are joined by closed bus-bus switches but have different "
                f"vn_kv {sorted(kvs)}"
            )

    raw_names = []
    for root in roots:
        name = net.bus.at[root, "name"] if "name" in net.bus else None
        if slack_root is not None and root == slack_root:
            name = net.bus.at[int(ext["bus"].iloc[0]), "name"]
        raw_names.append(name if isinstance(name, str) and name else None)
    unique = len(set(raw_names)) == len(raw_names) and all(raw_names)
    names = tuple(
        str(raw_names[k])
        if unique or (raw_names[k] and raw_names.count(raw_names[k]) == 1)
        else str(roots[k])
        for k in range(n_bus)
    )
    if len(set(names)) != len(names):
        names = tuple(str(root) for root in roots)

    s_base = float(net.sn_mva)
    f_hz = float(getattr(net, "f_hz", 50.0))
    rows: list[NDArray[np.int64]] = []
    cols: list[NDArray[np.int64]] = []
    vals: list[NDArray[np.complex128]] = []
    shunt = np.zeros(n_bus, dtype=complex)

    def add_branches(
        kind: str,
        idx: pd.Index,
        f: NDArray[np.int64],
        t: NDArray[np.int64],
        pp_f: NDArray[np.int64],
        pp_t: NDArray[np.int64],
        y: BranchAdmittance,
    ) -> None:
        for k, element in enumerate(idx):
            opened = open_branch_ends.get((kind, int(element)), set())
            f_open, t_open = int(pp_f[k]) in opened, int(pp_t[k]) in opened
            if f_open and t_open:
                continue
            one = BranchAdmittance(
                y.y_ff[k : k + 1], y.y_ft[k : k + 1], y.y_tf[k : k + 1], y.y_tt[k : k + 1]
            )
            if t_open:
                shunt[f[k]] += open_end_shunt(one, open_at="to")[0]
            elif f_open:
                shunt[t[k]] += open_end_shunt(one, open_at="from")[0]
            else:
                rows.append(np.array([f[k], f[k], t[k], t[k]]))
                cols.append(np.array([f[k], t[k], f[k], t[k]]))
                vals.append(np.array([y.y_ff[k], y.y_ft[k], y.y_tf[k], y.y_tt[k]]))

    line = _in_service(net.line)
    line = line[line["from_bus"].isin(active) & line["to_bus"].isin(active)]
    line_rows = []
    if len(line):
        pp_f = line["from_bus"].to_numpy(dtype=np.int64)
        pp_t = line["to_bus"].to_numpy(dtype=np.int64)
        f = np.array([pp_to_pos[b] for b in pp_f], dtype=np.int64)
        t = np.array([pp_to_pos[b] for b in pp_t], dtype=np.int64)
        length = line["length_km"].to_numpy(dtype=float)
        parallel = _as_float(line, "parallel", 1.0)
        r = line["r_ohm_per_km"].to_numpy(dtype=float) * length / parallel
        x = line["x_ohm_per_km"].to_numpy(dtype=float) * length / parallel
        b_s = 2 * np.pi * f_hz * _as_float(line, "c_nf_per_km", 0.0) * 1e-9 * length * parallel
        g_s = _as_float(line, "g_us_per_km", 0.0) * 1e-6 * length * parallel
        self_loop = f == t
        for loop_k in np.flatnonzero(self_loop):
            problems.append(
                f"line {line.index[loop_k]} connects bus {pp_f[loop_k]} to itself "
                "after switch fusion"
            )
        zero = ~(np.abs(r + 1j * x) > 0) & ~self_loop
        for z in np.flatnonzero(zero):
            problems.append(
                f"line {line.index[z]} ({pp_f[z]} to {pp_t[z]}) has zero series impedance "
                f"(length_km={float(length[z])}, "
                f"r_ohm_per_km={float(line['r_ohm_per_km'].iloc[z])}, "
                f"x_ohm_per_km={float(line['x_ohm_per_km'].iloc[z])}): give it a length and an "
                "impedance, or replace it by a bus-bus switch"
            )
        r = np.where(zero, 1.0, r)  # placeholders; the problems above stop the import
        y = line_admittance(r, x, g_s, b_s, vn_kv[f], s_base)
        add_branches(
            "line",
            line.index[~self_loop],
            f[~self_loop],
            t[~self_loop],
            pp_f[~self_loop],
            pp_t[~self_loop],
            BranchAdmittance(
                y.y_ff[~self_loop], y.y_ft[~self_loop], y.y_tf[~self_loop], y.y_tt[~self_loop]
            ),
        )
        max_i = _as_float(line, "max_i_ka", np.nan) * 1000.0 * parallel
        for k, element in enumerate(line.index):
            line_rows.append(
                {
                    "name": line.at[element, "name"] if "name" in line else str(element),
                    "from_bus": names[f[k]],
                    "to_bus": names[t[k]],
                    "r_ohm": r[k],
                    "x_ohm": x[k],
                    "b_s": b_s[k],
                    "max_i_a": max_i[k],
                }
            )

    trafo = _in_service(net.trafo)
    trafo = trafo[trafo["hv_bus"].isin(active) & trafo["lv_bus"].isin(active)]
    if len(trafo):
        pp_hv = trafo["hv_bus"].to_numpy(dtype=np.int64)
        pp_lv = trafo["lv_bus"].to_numpy(dtype=np.int64)
        hv = np.array([pp_to_pos[b] for b in pp_hv], dtype=np.int64)
        lv = np.array([pp_to_pos[b] for b in pp_lv], dtype=np.int64)
        vn_hv_t, vn_lv_t, shift = _tap_adjusted_voltages(trafo, problems)
        parallel = _as_float(trafo, "parallel", 1.0)
        sn = trafo["sn_mva"].to_numpy(dtype=float)
        vk = trafo["vk_percent"].to_numpy(dtype=float)
        vkr = trafo["vkr_percent"].to_numpy(dtype=float)
        base_lv = vn_kv[lv]
        scale = np.square(vn_lv_t / base_lv) * s_base
        z_abs = vk / 100.0 / sn * scale
        r_pu = vkr / 100.0 / sn * scale
        x_pu = np.sign(z_abs) * np.sqrt(np.maximum(z_abs**2 - r_pu**2, 0.0))
        z_series = (r_pu + 1j * x_pu) / parallel
        pfe_mw = _as_float(trafo, "pfe_kw", 0.0) / 1000.0
        i0 = _as_float(trafo, "i0_percent", 0.0)
        b_mva = -np.sqrt(np.maximum((i0 / 100.0 * sn) ** 2 - pfe_mw**2, 0.0))
        factor = np.square(base_lv) / s_base * parallel / np.square(vn_lv_t)
        y_m = (pfe_mw + 1j * b_mva) * factor
        hv_share = _as_float(trafo, "leakage_resistance_ratio_hv", 0.5)
        ratio = (vn_hv_t / vn_lv_t) / (vn_kv[hv] / vn_kv[lv])
        y = transformer_admittance(
            z_series_pu=z_series,
            y_magnetising_pu=y_m,
            hv_share=hv_share,
            ratio=ratio,
            shift_degree=shift,
        )
        add_branches("trafo", trafo.index, hv, lv, pp_hv, pp_lv, y)

    if "shunt" in net and len(net.shunt):
        sh = _in_service(net.shunt)
        sh = sh[sh["bus"].isin(active)]
        for element, row in sh.iterrows():
            pos = pp_to_pos[int(row["bus"])]
            vn = float(row["vn_kv"]) if pd.notna(row.get("vn_kv", np.nan)) else vn_kv[pos]
            step = float(row.get("step", 1.0))
            ratio_v = (vn_kv[pos] / vn) ** 2
            shunt[pos] += (float(row["p_mw"]) - 1j * float(row["q_mvar"])) * step * ratio_v / s_base
            del element

    rows.append(np.arange(n_bus))
    cols.append(np.arange(n_bus))
    vals.append(shunt)
    ybus = sp.csr_matrix(
        (np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(n_bus, n_bus)
    )
    ybus.sum_duplicates()

    # Every bus must reach the slack through the branches that are connected.
    if slack_root is not None:
        adjacency = sp.csr_matrix(abs(ybus) > 0)
        _, labels = sp.csgraph.connected_components(adjacency, directed=False)
        isolated = [names[k] for k in range(n_bus) if labels[k] != labels[0]]
        if isolated:
            problems.append(
                "buses not connected to the slack (isolated by open switches or missing "
                f"branches): {', '.join(isolated)}"
            )

    p_kw = np.zeros(n_bus)
    q_kvar = np.zeros(n_bus)
    for table, sign in (("load", -1.0), ("sgen", 1.0), ("storage", -1.0)):
        if table not in net or not len(net[table]):
            continue
        el = _in_service(net[table])
        el = el[el["bus"].isin(active)]
        scaling = _as_float(el, "scaling", 1.0)
        where = np.array([pp_to_pos[int(b)] for b in el["bus"]], dtype=np.int64)
        np.add.at(p_kw, where, sign * el["p_mw"].to_numpy(dtype=float) * scaling * 1000.0)
        np.add.at(q_kvar, where, sign * _as_float(el, "q_mvar", 0.0) * scaling * 1000.0)

    if problems:
        raise ConfigError(problems, source=source)

    return ImportedNetwork(
        bus_names=names,
        vn_kv=vn_kv,
        ybus=ybus,
        s_base_mva=s_base,
        f_hz=f_hz,
        vm_slack_pu=float(ext["vm_pu"].iloc[0]),
        va_slack_degree=float(ext["va_degree"].iloc[0]) if "va_degree" in ext else 0.0,
        p_kw=p_kw,
        q_kvar=q_kvar,
        pandapower_bus=pp_to_pos,
        line_table=pd.DataFrame(
            line_rows,
            columns=["name", "from_bus", "to_bus", "r_ohm", "x_ohm", "b_s", "max_i_a"],
        ),
    )


#: Columns of :func:`injection_elements`.
ELEMENT_COLUMNS = ("table", "element", "name", "bus", "p_kw", "q_kvar", "sn_kva", "profile", "type")


def injection_elements(
    net: Any, *, pandapower_bus: dict[int, int], bus_names: tuple[str, ...]
) -> pd.DataFrame:
    """The net's own in-service loads, static generators and storage, one row each.

    Columns: ``table`` (``load``, ``sgen``, ``storage``), ``element`` (pandapower index),
    ``name`` (the element's name, or ``"<table> <index>"`` when it has none or shares it),
    ``bus`` (the voltsense bus name after switch fusion), ``p_kw`` and ``q_kvar`` (generator
    sign, ``scaling`` applied: a load of ``p_mw = 0.008`` is ``p_kw = -8``), ``sn_kva``
    (``sn_mva`` times scaling [kVA], NaN when absent), ``profile`` (the
    SimBench profile name, ``""`` when absent) and ``type`` (pandapower's ``type``, ``""``).
    Elements out of service or at an out-of-service bus are left out, as pandapower does.
    ``pandapower_bus`` and ``bus_names`` are those of the :class:`Network` built from ``net``.
    """
    rows: list[dict[str, Any]] = []
    for table, sign in (("load", -1.0), ("sgen", 1.0), ("storage", -1.0)):
        if table not in net or not len(net[table]):
            continue
        el = _in_service(net[table])
        el = el[el["bus"].isin(list(pandapower_bus))]
        if not len(el):
            continue
        scaling = _as_float(el, "scaling", 1.0)
        p = el["p_mw"].to_numpy(dtype=float) * scaling * 1000.0 * sign
        q = _as_float(el, "q_mvar", 0.0) * scaling * 1000.0 * sign
        sn = _as_float(el, "sn_mva", np.nan) * scaling * 1000.0
        raw = el["name"] if "name" in el else pd.Series([None] * len(el), index=el.index)
        counts = raw.value_counts(dropna=True)
        profile = el["profile"] if "profile" in el else pd.Series([""] * len(el), index=el.index)
        kind = el["type"] if "type" in el else pd.Series([""] * len(el), index=el.index)
        for k, idx in enumerate(el.index):
            name = raw.loc[idx]
            good = isinstance(name, str) and name.strip() and counts.get(name, 0) == 1
            rows.append(
                {
                    "table": table,
                    "element": int(idx),
                    "name": str(name) if good else f"{table} {int(idx)}",
                    "bus": bus_names[pandapower_bus[int(el.at[idx, "bus"])]],
                    "p_kw": float(p[k]),
                    "q_kvar": float(q[k]),
                    "sn_kva": float(sn[k]),
                    "profile": str(profile.loc[idx]) if isinstance(profile.loc[idx], str) else "",
                    "type": str(kind.loc[idx]) if isinstance(kind.loc[idx], str) else "",
                }
            )
    return pd.DataFrame(rows, columns=list(ELEMENT_COLUMNS))
