"""``voltsense powerflow``: one power flow on a built-in network and its coefficients as tables."""

from __future__ import annotations

import argparse
from typing import Any

import numpy as np
import pandas as pd

from voltsense.errors import ConfigError
from voltsense.grid.network import Network

EPILOG = """\
injections use the generator sign (positive = into the grid), in kW and kvar.
A pandapower network's own loads, static generators and storage (p_mw, q_mvar times
scaling, in service) are part of the snapshot: --p and --q ADD to them by default
(--base network); --base none solves the --p/--q injections alone, replacing them.
Coefficients are printed in pu/kW and pu/kvar, the unit of every voltsense file.

examples:
  voltsense powerflow
  voltsense powerflow --network desl-microgrid --p B11=20 --p B09=15 --p B03=-10 --vm-slack 1.02
  voltsense powerflow --network cigre-lv-residential --p "Bus R11=30"
  voltsense powerflow --network my-grid.json --base none --p "Bus 7=-8"
"""


def register(subparsers: Any) -> None:
    parser = subparsers.add_parser(
        "powerflow",
        help="solve one power flow and print voltages and sensitivity coefficients",
        description="Solve one power flow on a built-in network and print the bus voltages and "
        "the model-based voltage sensitivity coefficients dV/dP and dV/dQ.",
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument(
        "--network",
        default="desl-microgrid",
        metavar="NAME|FILE",
        help="built-in network (desl-microgrid, cigre-lv-residential) or a pandapower JSON "
        "file (default: %(default)s)",
    )
    parser.add_argument(
        "--p",
        action="append",
        default=[],
        metavar="BUS=KW",
        help="active power injection at a bus [kW], generator sign, added to the net's own "
        "(see --base; repeatable)",
    )
    parser.add_argument(
        "--q",
        action="append",
        default=[],
        metavar="BUS=KVAR",
        help="reactive power injection at a bus [kvar], generator sign (see --base; repeatable)",
    )
    parser.add_argument(
        "--base",
        choices=("network", "none"),
        default="network",
        help="network: --p/--q add to the net's own loads and generators; none: they replace "
        "them (default: %(default)s)",
    )
    parser.add_argument(
        "--vm-slack",
        type=float,
        default=None,
        metavar="PU",
        help="slack voltage magnitude [pu] (default: the network's)",
    )
    parser.set_defaults(func=run)


def parse_injections(network: Network, items: list[str], what: str) -> np.ndarray:
    """Parse ``BUS=VALUE`` items into an injection vector; every bad item is reported."""
    out = np.zeros(network.n_bus)
    problems = []
    for item in items:
        bus, sep, value = item.rpartition("=")
        if not sep:
            problems.append(f"--{what} {item!r}: expected BUS=VALUE")
            continue
        if bus not in network.bus_names:
            problems.append(
                f"--{what} {item!r}: unknown bus {bus!r}; buses: {', '.join(network.bus_names)}"
            )
            continue
        try:
            out[network.bus_names.index(bus)] += float(value)
        except ValueError:
            problems.append(f"--{what} {item!r}: {value!r} is not a number")
    if problems:
        raise ConfigError(problems)
    return out


def coefficient_tables(
    network: Network, p_kw: np.ndarray, q_kvar: np.ndarray, vm_slack_pu: float | None
) -> tuple[pd.DataFrame, pd.DataFrame, pd.DataFrame]:
    """Voltages, Kp [pu/kW] and Kq [pu/kvar] tables for one snapshot."""
    result = network.power_flow(p_kw, q_kvar, vm_slack_pu=vm_slack_pu, strict=True)
    sens = network.sensitivities(result)
    names = list(network.bus_names)
    voltages = pd.DataFrame(
        {
            "p_kw": result.p_kw,
            "q_kvar": result.q_kvar,
            "vm_pu": result.vm_pu,
            "va_degree": result.va_degree,
        },
        index=pd.Index(names, name="bus"),
    )
    kp = pd.DataFrame(sens.kp_pu_per_kw[1:, 1:], index=names[1:], columns=names[1:])
    kq = pd.DataFrame(sens.kq_pu_per_kvar[1:, 1:], index=names[1:], columns=names[1:])
    return voltages, kp, kq


def run(args: argparse.Namespace) -> int:
    from voltsense.grid.catalog import load_network

    network = load_network(args.network)
    base = getattr(args, "base", "network")
    p_base = network.p_kw if base == "network" else np.zeros(network.n_bus)
    q_base = network.q_kvar if base == "network" else np.zeros(network.n_bus)
    p = p_base + parse_injections(network, args.p, "p")
    q = q_base + parse_injections(network, args.q, "q")
    voltages, kp, kq = coefficient_tables(network, p, q, args.vm_slack)
    own = bool(np.any(network.p_kw) or np.any(network.q_kvar))
    said = "included" if base == "network" else "left out (--base none)"
    with pd.option_context(
        "display.width", 200, "display.max_columns", 50, "display.float_format", "{:.4f}".format
    ):
        print(
            f"{network.name}: {network.n_bus} buses, slack {network.slack} "
            "(slack row: the injection that balances the network)"
            + (f"; the net's own loads and generators {said}" if own else "")
            + "\n"
        )
        print(voltages.to_string())
    with pd.option_context(
        "display.width", 200, "display.max_columns", 50, "display.float_format", "{:.4e}".format
    ):
        print("\nKp = d|v_i|/dp_j [pu/kW] (rows i, columns j):")
        print(kp.to_string())
        print("\nKq = d|v_i|/dq_j [pu/kvar]:")
        print(kq.to_string())
    return 0
