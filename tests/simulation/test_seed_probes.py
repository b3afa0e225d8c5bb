"""The seed day's probes: P caps (:func:`probe_caps`) and reactive steps (:func:`probe_q`)."""

from __future__ import annotations

import numpy as np

from voltsense.control.types import PlantSpec
from voltsense.simulation.engine import probe_caps, probe_q

PLANTS = (
    PlantSpec("PV1", "B11", s_kva=20.0, pf_min=0.9, q_control=False),
    PlantSpec("PV2", "B09", s_kva=30.0, pf_min=0.8, q_control=True),
)


def _ramp(n_t: int = 600) -> np.ndarray:
    """A morning: both plants from 0 to near their rating."""
    t = np.linspace(0.0, 1.0, n_t)[:, None]
    return t * np.array([[18.0, 29.0]])


def test_reactive_probes_absorb_within_capability_for_the_four_quadrant_plant_only() -> None:
    p = _ramp()
    q = probe_q(p, PLANTS, depth=0.4, period_s=30, seed=3)
    assert (q[:, 0] == 0.0).all()  # P-only
    assert (q[:, 1] <= 0.0).all()  # towards absorption only
    zeta = np.sqrt(1 - 0.8**2) / 0.8
    cap = np.minimum(zeta * p[:, 1], np.sqrt(30.0**2 - p[:, 1] ** 2))
    assert (np.abs(q[:, 1]) <= cap + 1e-12).all()
    # held per period at 0.4 of the capability at the period's first second (clipped after)
    periods = q[:, 1].reshape(-1, 30)
    first_cap = cap[::30]
    on = periods[:, 0] < 0
    assert 0.3 < on.mean() < 0.7  # probability 1/2
    np.testing.assert_allclose(periods[on, 0], -0.4 * first_cap[on])
    held = np.minimum(0.4 * first_cap[on, None], cap.reshape(-1, 30)[on])
    np.testing.assert_allclose(periods[on], -held)
    assert (periods[~on] == 0.0).all()


def test_reactive_probes_off_and_drawn_apart_from_the_p_probes() -> None:
    p = _ramp()
    assert (probe_q(p, PLANTS, depth=0.0, period_s=30, seed=3) == 0.0).all()
    p_only = tuple(PlantSpec(x.name, x.bus, s_kva=x.s_kva) for x in PLANTS)
    assert (probe_q(p, p_only, depth=0.4, period_s=30, seed=3) == 0.0).all()
    # same seed, same steps; another seed, others; the P probes do not depend on depth
    a = probe_q(p, PLANTS, depth=0.4, period_s=30, seed=3)
    np.testing.assert_array_equal(a, probe_q(p, PLANTS, depth=0.4, period_s=30, seed=3))
    assert not np.array_equal(a, probe_q(p, PLANTS, depth=0.4, period_s=30, seed=4))
    caps = probe_caps(600, 2, share=0.05, period_s=30, seed=3)
    on_q = a[::30, 1] < 0
    on_p = caps[::30, 1] < 1
    assert not np.array_equal(on_q, on_p)


def test_no_capability_no_probe() -> None:
    """At night (P = 0) a four-quadrant plant's capability is 0: nothing to probe."""
    q = probe_q(np.zeros((120, 2)), PLANTS, depth=0.4, period_s=30, seed=1)
    assert (q == 0.0).all()


def test_prepare_counts_the_seed_days_probes_and_simulate_reports_them() -> None:
    from voltsense.simulation.engine import prepare, simulate

    window = ["time.start_s=41400", "time.duration_s=1800"]  # 60 periods of 30 s
    day = prepare("desl-2022-07-18", overrides=window)
    counts = day.seed_probes
    # two plants producing at noon: P probes in about half of their 120 plant-periods;
    # only PV2 is four-quadrant: reactive probes in about half of its 60 periods
    assert 40 <= counts["p"] <= 80 and 15 <= counts["q"] <= 45
    off = prepare(
        "desl-2022-07-18", overrides=[*window, "estimation.seed_probe_q_depth=0"]
    ).seed_probes
    assert off == {"p": counts["p"], "q": 0}  # the P probes do not depend on the Q ones
    short = prepare("desl-2022-07-18", overrides=["time.start_s=41400", "time.duration_s=120"])
    assert simulate(short, "none").details["seed_probes"] == short.seed_probes
