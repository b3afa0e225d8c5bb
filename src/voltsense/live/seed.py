"""Seed the live estimator from a recording (``voltsense run --seed FILE``, issue 10).

A recording is a measurement file in the ``voltsense estimate`` input format (what
``voltsense record`` writes): it is read with the same reader
(:func:`~voltsense.measurement.table.read_measurement_table`) and seeded with the same
estimator code (:func:`~voltsense.estimation.pipeline.measurement_regressors`,
:func:`~voltsense.estimation.pipeline.seed_from_settings`) as ``simulate``'s seed and
``voltsense estimate --method sf`` (the loop's RLS; ``estimate``'s own default, the
bias-compensated ``bc``, is not a loop estimator), with the estimation settings of the run,
so the seeded estimator has exactly the features, outputs and options of the loop it goes
into.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from voltsense.errors import ConfigError, InputDataError
from voltsense.estimation.pipeline import (
    measurement_regressors,
    regressor_options,
    seed_from_settings,
)
from voltsense.estimation.regressors import FeatureLayout
from voltsense.measurement.table import read_measurement_table

__all__ = ["SeedState", "seed_from_recording"]


@dataclass(frozen=True)
class SeedState:
    """A seeded estimator, ready for the loop.

    Attributes
    ----------
    estimator : dict
        ``RecursiveLeastSquares.state()`` of the seed.
    prewhitener : dict or None
        ``Prewhitener.state()`` if the seed whitens its rows.
    samples : int
        Regression rows the seed used.
    source : str
        The recording.
    """

    estimator: dict[str, Any]
    prewhitener: dict[str, Any] | None
    samples: int
    source: str


def seed_from_recording(
    path: str | os.PathLike[str],
    *,
    layout: FeatureLayout,
    pmu_buses: tuple[str, ...],
    injection_buses: tuple[str, ...],
    estimation: Any,
    window_s: int,
) -> SeedState:
    """Seed an estimator with ``layout`` from the recording at ``path``.

    Parameters
    ----------
    path : path-like
        CSV or Parquet in the ``estimate`` input format.
    layout : FeatureLayout
        The loop's features and outputs; the seed must have exactly these.
    pmu_buses, injection_buses : tuple of str
        The run's measured buses (the slack first) and power-measured buses.
    estimation : object
        The run's estimation settings (the scenario's ``estimation`` table): ``method``,
        ``forgetting``, ``tau_min``, ``tau_max``, ``regularization``, ``prewhiten``,
        ``ma1_intervals``, ``drift``, ``decouple``, ``deadband_rel``, ``deadband_kw``.
    window_s : int
        The noise-variance window [s] (``control.window_s``).

    Raises
    ------
    ConfigError
        The recording's buses do not match the site (every missing column named), or it
        has too few usable rows for the features.
    """
    src = str(path)
    try:
        table = read_measurement_table(Path(path))
    except InputDataError as exc:
        raise ConfigError(f"--seed {src}: {exc}") from None
    q_buses = tuple(layout.q_buses)
    missing = [f"vm_pu.{b}" for b in pmu_buses if b not in table.vm_pu.columns]
    missing += [f"p_kw.{b}" for b in injection_buses if b not in table.p_kw.columns]
    missing += [f"q_kvar.{b}" for b in q_buses if b not in table.q_kvar.columns]
    if missing:
        raise ConfigError(
            [f"the recording has no column {c} (the site measures it)" for c in missing]
            + [
                f"recorded buses: vm_pu {list(table.vm_pu.columns)}, p_kw "
                f"{list(table.p_kw.columns)}; record this site again or seed from a "
                "recording of it"
            ],
            source=f"--seed {src}",
        )
    vm = table.vm_pu[list(pmu_buses)].to_numpy(dtype=float)
    p = table.p_kw[list(injection_buses)].to_numpy(dtype=float)
    q = table.q_kvar[list(q_buses)].to_numpy(dtype=float)
    seconds = table.timestamp.asi8.astype(float) / 1e9
    est = estimation
    reg, decoupling, _ = measurement_regressors(
        vm[:, 1:],
        p,
        q,
        output_buses=pmu_buses[1:],
        injection_buses=injection_buses,
        q_buses=q_buses,
        slack_bus=layout.slack_bus,
        vm_slack_pu=vm[:, 0] if layout.slack_bus is not None else None,
        timestamps=seconds - seconds[0],
        max_step_s=1.5,
        **regressor_options(est),
    )
    if tuple(reg.layout.feature_names) != tuple(layout.feature_names) or tuple(
        reg.layout.output_names
    ) != tuple(layout.output_names):
        raise ConfigError(
            f"the recording gives features {list(reg.layout.feature_names)} and outputs "
            f"{list(reg.layout.output_names)}; the run needs {list(layout.feature_names)} and "
            f"{list(layout.output_names)}",
            source=f"--seed {src}",
        )
    need = 3 * layout.n_features
    if reg.n_samples < need:
        raise ConfigError(
            f"the recording has {reg.n_samples} usable one-second differences; the seed "
            f"needs at least {need} (3 per feature): record longer",
            source=f"--seed {src}",
        )
    seeded = seed_from_settings(reg, decoupling, est, noise_window=window_s)
    estimator = seeded.estimator
    if not np.isfinite(estimator.coef).all():
        raise ConfigError(
            "the seed's coefficients are not finite (too little excitation in the recording)",
            source=f"--seed {src}",
        )
    return SeedState(
        estimator=estimator.state(),
        prewhitener=None if seeded.prewhitener is None else seeded.prewhitener.state(),
        samples=int(reg.n_samples),
        source=src,
    )
