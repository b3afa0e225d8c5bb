"""Sweeps: many simulated days (scenarios x grid of overrides x seeds x controllers) on Dask.

>>> from voltsense.sweep import load_spec, run_sweep, read_runs
>>> spec = load_spec("sweep.toml")                  # every problem of the spec at once
>>> summary = run_sweep(spec, "out/sweep", workers=2)
>>> runs = read_runs("out/sweep")                   # one row per run, metrics flattened

See ``docs/sweep.md``.
"""

from voltsense.sweep.runner import SweepSummary, run_sweep
from voltsense.sweep.spec import Group, RunRow, SeedRange, SweepSpec, load_spec, parse_spec
from voltsense.sweep.store import flatten_metrics, read_runs

__all__ = [
    "Group",
    "RunRow",
    "SeedRange",
    "SweepSpec",
    "SweepSummary",
    "flatten_metrics",
    "load_spec",
    "parse_spec",
    "read_runs",
    "run_sweep",
]
