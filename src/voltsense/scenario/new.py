"""A complete scenario for a user's own grid (``voltsense scenario new``).

``new_scenario(network_file, pv=["BUS=KWP:pq", ...], pmu="auto", profiles="simbench",
date=...)`` starts from the default scenario's settings for everything that does not depend
on the network (site, weather, slack, sensors, control, estimation), drops what does (the DESL
plants, loads, prosumer and PMU lists), adds the given controllable plants, places the PMUs
and returns the validated :class:`Scenario`; :func:`write_new_scenario` writes it as a
complete, commented TOML file whose ``grid.network`` is relative to the file.

PMUs with ``pmu="auto"``: the slack, the slack's LV side (the buses joined to the slack by a
transformer), every plant's bus and every feeder end (a bus with one neighbour).
"""

from __future__ import annotations

import datetime as dt
import os
import tomllib
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import scipy.sparse as sp

from voltsense.errors import ConfigError
from voltsense.grid.catalog import load_network
from voltsense.grid.network import Network
from voltsense.scenario.config import Scenario
from voltsense.scenario.loader import DEFAULT_SCENARIO, builtin_text
from voltsense.scenario.validate import parse_scenario

__all__ = ["feeder_ends", "lv_side_of_slack", "new_scenario", "parse_pv", "write_new_scenario"]


def _adjacency(network: Network) -> sp.csr_matrix:
    y = sp.csr_matrix(network.ybus, copy=True)
    y.setdiag(0)
    y.eliminate_zeros()
    return sp.csr_matrix(abs(y) > 0)


def feeder_ends(network: Network) -> tuple[str, ...]:
    """Buses with exactly one neighbour (the ends of radial feeders), slack excluded."""
    degree = np.asarray(_adjacency(network).sum(axis=1)).ravel()
    return tuple(b for k, b in enumerate(network.bus_names) if k > 0 and degree[k] == 1)


def lv_side_of_slack(network: Network) -> tuple[str, ...]:
    """Neighbours of the slack at another nominal voltage (the substation transformer's LV)."""
    row = _adjacency(network)[0]
    return tuple(
        network.bus_names[k]
        for k in row.indices
        if k != 0 and not np.isclose(network.vn_kv[k], network.vn_kv[0])
    )


def parse_pv(items: Sequence[str], network: Network) -> list[dict[str, Any]]:
    """``BUS=KWP[:p|:pq]`` items as ``[[pv]]`` tables (controllable; ``pq``: four-quadrant).

    Every bad item is reported at once.
    """
    out: list[dict[str, Any]] = []
    problems: list[str] = []
    for item in items:
        bus, sep, rest = item.rpartition("=")
        kwp_text, _, mode = rest.partition(":")
        mode = mode or "p"
        if not sep or not bus:
            problems.append(f"--pv {item!r}: expected BUS=KWP[:p|:pq]")
            continue
        if bus not in network.bus_names:
            problems.append(
                f"--pv {item!r}: unknown bus {bus!r}; buses: {', '.join(network.bus_names)}"
            )
            continue
        if bus == network.slack:
            problems.append(f"--pv {item!r}: {bus!r} is the slack bus")
            continue
        try:
            kwp = float(kwp_text)
        except ValueError:
            problems.append(f"--pv {item!r}: {kwp_text!r} is not a number [kWp]")
            continue
        if not kwp > 0:
            problems.append(f"--pv {item!r}: kWp must be positive")
            continue
        if mode not in ("p", "pq"):
            problems.append(f"--pv {item!r}: mode {mode!r}; allowed: p, pq")
            continue
        out.append(
            {
                "name": f"PV-{bus}",
                "bus": bus,
                "kwp": kwp,
                "s_kva": round(1.05 * kwp, 3),
                "controllable": True,
                "q_control": mode == "pq",
                "pf_min": 0.85 if mode == "pq" else 0.9,
            }
        )
    if problems:
        raise ConfigError(problems)
    return out


def new_scenario(
    network_file: str | Path,
    *,
    pv: Sequence[str] = (),
    pmu: str | Sequence[str] = "auto",
    profiles: str = "",
    date: dt.date | str | None = None,
    base_dir: str | Path | None = None,
    name: str | None = None,
) -> Scenario:
    """A validated scenario for the pandapower JSON ``network_file``.

    Parameters
    ----------
    network_file : path
        A network written by ``pandapower.to_json``.
    pv : sequence of "BUS=KWP[:p|:pq]"
        Controllable plants to add (``p``: P only, the default; ``pq``: four-quadrant).
    pmu : "auto" or sequence of bus names
        PMU buses; ``auto``: slack, its LV side, the plants' buses, the feeder ends.
    profiles : str
        ``grid.profiles``; default ``simbench`` when the net carries SimBench profiles,
        else ``constant``.
    date : date or ISO string, optional
        The simulated day (default: the default scenario's).
    base_dir : path, optional
        Directory the written file will be in (``grid.network`` is made relative to it);
        default the network file's directory.
    name : str, optional
        Scenario name (default: the network file's stem).
    """
    path = Path(network_file).expanduser().resolve()
    network = load_network(str(path))
    folder = Path(base_dir).resolve() if base_dir is not None else path.parent
    data = tomllib.loads(builtin_text(DEFAULT_SCENARIO))
    for key in ("pv", "load", "prosumer"):
        data.pop(key, None)
    data["name"] = name or path.stem
    data["description"] = f"{path.stem}: {network.n_bus} buses (scenario new)"
    data["grid"] = {"network": os.path.relpath(path, folder)}
    plants = parse_pv(pv, network)
    data["pv"] = plants
    if not profiles:
        from voltsense.grid.catalog import network_source

        profiles = "simbench" if network_source(str(path)).profiles else "constant"
    data["grid"]["profiles"] = profiles
    if date is not None:
        data["time"]["date"] = dt.date.fromisoformat(str(date))
    meas = dict(data.get("measurement", {}))
    if isinstance(pmu, str) and pmu == "auto":
        chosen = [
            network.slack,
            *lv_side_of_slack(network),
            *(p["bus"] for p in plants),
            *feeder_ends(network),
        ]
        meas["pmu_buses"] = list(dict.fromkeys(chosen))
    else:
        meas["pmu_buses"] = list(pmu)
    meas.pop("injection_buses", None)  # automatic: every bus with a plant, load or prosumer
    data["measurement"] = meas
    n_ctrl = len(plants)
    control = dict(data["control"])
    if n_ctrl and float(control.get("xi", 2.0)) > 2 * n_ctrl:
        control["xi"] = float(2 * n_ctrl)
    data["control"] = control
    return parse_scenario(data, source=str(folder / f"{data['name']}.toml"), base_dir=folder)


HEADER = """\
# A scenario for {network} written by `voltsense scenario new`: every key with its value,
# units and meanings as comments. Settings that do not depend on the network (site, weather,
# slack, sensors, control, estimation) are the default scenario's; change what you need.
# Keys written commented out ("# drift = ...") are tuned defaults of voltsense (the estimator
# and the probing): the file follows them, also when a release re-tunes them; uncomment a
# key to pin its value.
# The net's own loads and generators are part of the day ([grid] loads, sgens, storage,
# profiles); its PV sgens appear below as [[pv]] plants named after them (controllable = false:
# set true to let the controller steer one). Check with `voltsense scenario show FILE`.
"""


def write_new_scenario(
    out: str | Path,
    network_file: str | Path,
    *,
    pv: Sequence[str] = (),
    pmu: str | Sequence[str] = "auto",
    profiles: str = "",
    date: dt.date | str | None = None,
    name: str | None = None,
) -> Path:
    """Write :func:`new_scenario` to ``out`` as commented TOML; return the path."""
    out_path = Path(out)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    scenario = new_scenario(
        network_file,
        pv=pv,
        pmu=pmu,
        profiles=profiles,
        date=date,
        base_dir=out_path.parent,
        name=name or out_path.stem,
    )
    text = HEADER.format(network=Path(network_file).name) + scenario.to_toml(
        comments=True, follow_tuned=True
    )
    out_path.write_text(text, encoding="utf-8")
    return out_path


# ----------------------------------------------------------------------------------------
# Command line: ``voltsense scenario new`` (cli/scenario.py calls add_new_parser(actions))
# ----------------------------------------------------------------------------------------

NEW_EPILOG = """\
writes a complete, commented scenario for a pandapower network saved with
pandapower.to_json: the default scenario's site, weather, slack, sensors, control and
estimation settings; the net's own loads and generators ([grid] loads, sgens, storage,
profiles); the --pv plants (controllable); PMUs (--pmu auto: the slack, its LV side, the
plants' buses and the feeder ends). The estimator's tuned defaults and the probing are
written commented out, so the file follows voltsense's defaults until you uncomment a key.

examples:
  voltsense scenario new --network rural1.json --pv "LV1.101 Bus 13=30:pq" \\
      --pv "LV1.101 Bus 5=25" --profiles simbench --date 2016-07-18 --out rural1.toml
  voltsense scenario new --network mine.json --pmu "Bus 0,Bus 7,Bus 12" --out mine.toml
"""


def add_new_parser(actions: Any) -> Any:
    """Add the ``new`` action to the ``scenario`` subcommand's ``actions``."""
    import argparse

    parser = actions.add_parser(
        "new",
        help="write a complete scenario for your own pandapower network",
        epilog=NEW_EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--network", required=True, metavar="FILE.json", help="pandapower JSON")
    parser.add_argument(
        "--pv",
        action="append",
        default=[],
        metavar="BUS=KWP[:p|:pq]",
        help="a controllable plant (p: P only, the default; pq: four-quadrant); repeatable",
    )
    parser.add_argument(
        "--pmu",
        default="auto",
        metavar="auto|BUS,...",
        help="PMU buses: auto (slack, its LV side, plants, feeder ends) or a comma list",
    )
    parser.add_argument(
        "--profiles",
        default="",
        metavar="simbench|constant|FILE",
        help="grid.profiles (default: simbench when the net has SimBench profiles)",
    )
    parser.add_argument("--date", default=None, metavar="YYYY-MM-DD", help="the simulated day")
    parser.add_argument("--out", required=True, metavar="FILE.toml", help="scenario to write")
    parser.set_defaults(func=run_new)
    return parser


def run_new(args: Any) -> int:
    """``voltsense scenario new``: write the scenario and say what it holds."""
    pmu: str | list[str] = (
        "auto" if args.pmu == "auto" else [b.strip() for b in args.pmu.split(",") if b.strip()]
    )
    path = write_new_scenario(
        args.out, args.network, pv=args.pv, pmu=pmu, profiles=args.profiles, date=args.date
    )
    from voltsense.scenario.loader import load_scenario

    s = load_scenario(path)
    ctrl = [p.name for p in s.pv if p.controllable]
    print(
        f"{path}: {len(s.bus_names)} buses, {len(s.pv)} PV plants ({len(ctrl)} controllable), "
        f"{len(s.measurement.pmu_buses)} PMUs, profiles {s.grid.profiles!r}, {s.time.date}"
    )
    print(f"next: voltsense simulate --scenario {path} --controller all")
    return 0
