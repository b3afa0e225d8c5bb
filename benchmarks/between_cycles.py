"""The two between-cycle cases of docs/control.md, with and without the trigger and the net.

    python benchmarks/between_cycles.py [slack|cloud|demo ...] [--controllers robust,oracle]

For each day and variant: the worst voltage and when, seconds above 1.04 pu, the longest
run of such seconds, seconds above 1.043 pu, curtailment and the triggered cycles.
"""

from __future__ import annotations

import argparse

import numpy as np

from voltsense.simulation.engine import prepare, simulate

DAYS = {
    "slack": ["slack.vm_pu=1.03", "seed=5"],
    "cloud": ["weather.sky=cloudy", "seed=99"],
    "demo": [],
}
VARIANTS = {
    "neither": ["control.trigger.enabled=false", "control.safety_net.enabled=false"],
    "trigger": ["control.safety_net.enabled=false"],
    "both": [],
    "clearsky": ["control.mpp_forecast=clearsky"],
    "clearsky-only": [
        "control.mpp_forecast=clearsky",
        "control.trigger.enabled=false",
        "control.safety_net.enabled=false",
    ],
}


def longest_run(mask: np.ndarray) -> int:
    best = cur = 0
    for flag in mask:
        cur = cur + 1 if flag else 0
        best = max(best, cur)
    return best


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("days", nargs="*", default=["slack", "cloud"], choices=list(DAYS))
    parser.add_argument("--controllers", default="robust,nonrobust,oracle")
    parser.add_argument("--variants", default="neither,trigger,both")
    parser.add_argument(
        "--sensor-margin",
        type=float,
        default=0.0,
        help="control.sensor_margin_pu for every run (docs/control.md's tables: 0)",
    )
    args = parser.parse_args()
    print("day     variant  controller  max_pu  at        s>1.04  longest  s>1.043  kWh    trig")
    for day in args.days:
        for variant in args.variants.split(","):
            margin = [f"control.sensor_margin_pu={args.sensor_margin}"]
            prep = prepare("desl-2022-07-18", overrides=DAYS[day] + VARIANTS[variant] + margin)
            for name in args.controllers.split(","):
                r = simulate(prep, name)
                vmax = np.nanmax(r.vm_pu, axis=1)
                k = int(np.nanargmax(vmax))
                m = r.metrics
                print(
                    f"{day:7s} {variant:8s} {name:10s} {vmax[k]:.4f}  "
                    f"{r.index[k].time()}  {int((vmax > 1.04).sum()):6d}  "
                    f"{longest_run(vmax > 1.04):7d}  {int((vmax > 1.043).sum()):7d}  "
                    f"{m['curtailment']['curtailed_kwh']:5.1f}  "
                    f"{m['timing']['triggered_cycles']:4d}",
                    flush=True,
                )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
