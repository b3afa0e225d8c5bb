"""``voltsense demo``: the main job on the built-in default (what ``make demo`` runs)."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

import pandas as pd

from voltsense.cli.powerflow import coefficient_tables
from voltsense.networks import desl_microgrid


def register(subparsers: Any) -> None:
    parser = subparsers.add_parser(
        "demo",
        help="run the main job on the built-in default scenario and write a report",
        description="Run the main job on the built-in default and write its outputs to --out.",
    )
    parser.add_argument("--out", type=Path, default=Path("out/demo"), help="output directory")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    network = desl_microgrid()
    # A sunny-noon snapshot of the paper's microgrid: PV at B09 and B11, loads at B03, B14.
    p = network.p_kw.copy()
    q = network.q_kvar.copy()
    for bus, kw, kvar in (
        ("B03", -8.0, -2.0),
        ("B05", 5.0, 1.0),
        ("B09", 18.0, 0.0),
        ("B11", 14.0, 0.0),
        ("B14", -6.0, -1.5),
    ):
        p[network.index(bus)] += kw
        q[network.index(bus)] += kvar
    voltages, kp, kq = coefficient_tables(network, p, q, 1.02)
    args.out.mkdir(parents=True, exist_ok=True)
    voltages.to_csv(args.out / "powerflow.csv")
    kp.to_csv(args.out / "kp_pu_per_mw.csv")
    kq.to_csv(args.out / "kq_pu_per_mvar.csv")
    with pd.option_context(
        "display.width", 200, "display.max_columns", 50, "display.float_format", "{:.4f}".format
    ):
        print("DESL microgrid, sunny-noon snapshot, slack at 1.02 pu\n")
        print(voltages.to_string())
        print("\nKp = d|v_i|/dp_j [pu/MW]:")
        print(kp.to_string())
    print(f"\nwritten: {args.out}/powerflow.csv, kp_pu_per_mw.csv, kq_pu_per_mvar.csv")
    return 0
