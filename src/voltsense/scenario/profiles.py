"""Seeded stochastic 1-s profiles: loads, the battery prosumer, the slack voltage.

Every function takes the :class:`numpy.random.Generator` it draws from and nothing else
random, so a profile is a pure function of (settings, clock, generator state). Powers use the
generator sign (positive = into the grid): a load's ``p_kw`` is negative.

Models
------
Load
    ``p = p_peak·shape(h)·(1 + x_slow)·(1 + x_fast) + appliances``, where ``shape`` is a smooth
    daily profile of the local hour ``h`` (``residential``: morning, noon and evening bumps
    over a night base; ``commercial``: an 08-18 plateau; ``flat``), ``x_slow`` and ``x_fast``
    are Ornstein-Uhlenbeck processes (15 min and 10 s correlation, std ``variability`` and
    half of it) and the appliances are rectangular pulses (Poisson switch-ons at a rate that
    follows the shape, log-normal on-times, sizes uniform in 0.5-1.5 × ``appliance_kw``).
    Reactive power follows at the constant power factor ``pf``.
Prosumer (battery)
    Piecewise-linear P and Q setpoint schedules in the active hours: a Poisson number of
    changes at uniform times, each a new level (zero with probability ``idle_share``, else
    uniform in ``±p_max_kw``), reached by a step or (with probability ``ramp_share``) a ramp
    of uniform duration in ``[ramp_s_min, ramp_s_max]``; white converter jitter of std
    ``noise_kw`` while a setpoint is non-zero. Zero outside the active hours.
Slack voltage
    ``v = vm_pu + swing·sun(t) + x_drift + x_fast + taps``: the upstream voltage rises with
    MV-level PV (``sun`` = clear-sky ghi over its maximum), drifts slowly (OU, ``drift_pu``,
    ``drift_tau_s``) and fluctuates (OU, ``noise_pu``, ``noise_tau_s``). An upstream on-load
    tap changer regulates it to ``vm_pu``: when the deviation stays outside
    ``±tap_deadband_pu`` for ``tap_delay_s`` it moves one step of ``tap_step_pu`` back.
"""

from __future__ import annotations

import zlib
from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np
import pandas as pd
from numpy.typing import NDArray

from voltsense._ar1 import ar1_filter
from voltsense.scenario.config import LoadSettings, ProsumerSettings, SlackSettings

__all__ = [
    "InjectionProfile",
    "daily_shape",
    "load_profile",
    "local_hours",
    "ou_process",
    "prosumer_profile",
    "slack_voltage",
    "stream",
    "tap_changer",
]

FloatArray = NDArray[np.float64]


def stream(seed: int, *key: str | int) -> np.random.Generator:
    """The generator of one named random stream of a scenario.

    Streams are derived from the scenario's root seed and a key such as
    ``("2022-07-18", "load", "L1")`` (:class:`numpy.random.SeedSequence` spawn keys), so
    adding a load does not change the weather, and a day's series do not depend on which
    other days are built.
    """
    words = tuple(k if isinstance(k, int) else zlib.crc32(str(k).encode("utf-8")) for k in key)
    return np.random.default_rng(np.random.SeedSequence(seed, spawn_key=words))


def local_hours(index: pd.DatetimeIndex, timezone: str) -> FloatArray:
    """Hour of the local clock (0 to 24, fractional) of each UTC timestamp."""
    local = index.tz_convert(timezone)
    return (
        local.hour.to_numpy(dtype=float)
        + local.minute.to_numpy(dtype=float) / 60.0
        + local.second.to_numpy(dtype=float) / 3600.0
    )


def ou_process(
    n: int, rng: np.random.Generator, *, sigma: float, tau_s: float, dt_s: float = 1.0
) -> FloatArray:
    """Stationary Ornstein-Uhlenbeck process sampled every ``dt_s`` (exact AR(1) recursion).

    Parameters
    ----------
    n : int
        Samples.
    rng : numpy.random.Generator
        Source of the ``n`` standard normal draws.
    sigma : float
        Stationary standard deviation.
    tau_s : float
        Correlation time [s].
    dt_s : float
        Step [s].
    """
    if n == 0:
        return np.zeros(0)
    a = float(np.exp(-dt_s / tau_s))
    e = rng.standard_normal(n)
    e[0] *= sigma
    e[1:] *= sigma * np.sqrt(1.0 - a * a)
    return ar1_filter(e, a)


def _bump(h: FloatArray, centre: float, width: float) -> FloatArray:
    d = np.mod(h - centre + 12.0, 24.0) - 12.0  # wrap around midnight
    return np.asarray(np.exp(-0.5 * (d / width) ** 2))


def daily_shape(h: FloatArray, kind: str, *, base_share: float) -> FloatArray:
    """Daily load shape of the local hour ``h``, between ``base_share`` and 1 (peak)."""
    if kind == "flat":
        return np.ones_like(h)
    if kind == "residential":
        x = 0.55 * _bump(h, 7.5, 1.0) + 0.35 * _bump(h, 12.5, 1.2) + _bump(h, 19.5, 1.6)
    elif kind == "commercial":
        x = 1.0 / (1.0 + np.exp(-(h - 8.0) / 0.35)) - 1.0 / (1.0 + np.exp(-(h - 18.0) / 0.35))
        x = x - 0.15 * _bump(h, 12.5, 0.5)
    else:
        raise ValueError(f"unknown load shape {kind!r}; allowed: residential, commercial, flat")
    x = (x - x.min()) / max(float(x.max() - x.min()), 1e-12)
    return base_share + (1.0 - base_share) * x


@dataclass(frozen=True)
class InjectionProfile:
    """Active and reactive power of one device, generator sign, ``(T,)`` each."""

    p_kw: FloatArray
    q_kvar: FloatArray


def _pulses(
    n: int, starts: NDArray[np.int64], ends: NDArray[np.int64], heights: FloatArray
) -> FloatArray:
    """Sum of rectangular pulses [start, end) of the given heights, via a difference array."""
    diff = np.zeros(n + 1)
    np.add.at(diff, np.clip(starts, 0, n), heights)
    np.add.at(diff, np.clip(ends, 0, n), -heights)
    return np.cumsum(diff[:n])


def load_profile(
    hours: FloatArray, rng: np.random.Generator, settings: LoadSettings
) -> InjectionProfile:
    """One load's 1-s profile (generator sign: consumption is negative).

    Parameters
    ----------
    hours : array (T,)
        Local hour of each 1-s sample (see :func:`local_hours`).
    rng : numpy.random.Generator
        The load's own stream.
    settings : LoadSettings
        Peak, power factor, shape, variability, appliances.
    """
    s = settings
    n = hours.size
    shape = daily_shape(hours, s.shape, base_share=s.base_share)
    slow = ou_process(n, rng, sigma=s.variability, tau_s=900.0)
    fast = ou_process(n, rng, sigma=s.variability / 2.0, tau_s=10.0)
    p = s.p_peak_kw * shape * np.maximum(1.0 + slow, 0.05) * np.maximum(1.0 + fast, 0.05)
    if s.appliance_kw > 0.0 and s.appliance_rate_per_h > 0.0 and n > 0:
        rate = s.appliance_rate_per_h / 3600.0
        count = rng.poisson(rate * n)
        starts = rng.integers(0, n, size=count)
        keep = rng.random(count) < shape[starts]  # thinning: activity follows the shape
        durations = rng.lognormal(np.log(s.appliance_duration_s), 0.7, size=count)
        sizes = s.appliance_kw * rng.uniform(0.5, 1.5, size=count)
        starts, durations, sizes = starts[keep], durations[keep], sizes[keep]
        ends = starts + np.maximum(np.rint(durations).astype(np.int64), 1)
        p = p + _pulses(n, starts.astype(np.int64), ends, sizes)
    p = np.maximum(p, 0.0)
    tan_phi = np.sqrt(1.0 - s.pf**2) / s.pf
    return InjectionProfile(p_kw=-p, q_kvar=-p * tan_phi)


def _schedule(
    hours: FloatArray,
    rng: np.random.Generator,
    *,
    changes_per_day: float,
    amplitude: float,
    settings: ProsumerSettings,
) -> FloatArray:
    """A piecewise-linear setpoint schedule with steps and ramps (see the module docstring)."""
    s = settings
    n = hours.size
    active = (hours >= s.active_from_hour) & (hours < s.active_to_hour)
    idx = np.flatnonzero(active)
    out = np.zeros(n)
    count = rng.poisson(changes_per_day) if amplitude > 0 else 0
    if idx.size < 2 or count == 0:
        return out
    first, last = int(idx[0]), int(idx[-1]) + 1
    times = np.sort(rng.integers(first, last, size=count))
    levels = np.where(
        rng.random(count) < s.idle_share, 0.0, rng.uniform(-amplitude, amplitude, size=count)
    )
    ramps = np.where(
        rng.random(count) < s.ramp_share, rng.uniform(s.ramp_s_min, s.ramp_s_max, size=count), 0
    )
    # knots of the piecewise-linear schedule: (time, value)
    kt: list[float] = [0.0, float(first)]
    kv: list[float] = [0.0, 0.0]
    previous = 0.0
    bounds = [*times[1:].tolist(), last]
    for t0, level, ramp, t_next in zip(times.tolist(), levels, ramps, bounds, strict=True):
        t_end = min(t0 + max(float(ramp), 1.0), float(t_next))
        kt += [float(t0), t_end]
        kv += [previous, float(level)]
        previous = float(level)
    kt += [float(last), float(last) + 1.0, float(n)]
    kv += [previous, 0.0, 0.0]
    order = np.argsort(np.asarray(kt), kind="stable")
    out = np.interp(np.arange(n, dtype=float), np.asarray(kt)[order], np.asarray(kv)[order])
    out[~active] = 0.0
    return out


def prosumer_profile(
    hours: FloatArray, rng: np.random.Generator, settings: ProsumerSettings
) -> InjectionProfile:
    """The battery prosumer's 1-s P and Q (generator sign: positive discharges into the grid).

    Parameters
    ----------
    hours : array (T,)
        Local hour of each 1-s sample.
    rng : numpy.random.Generator
        The prosumer's own stream.
    settings : ProsumerSettings
        Amplitudes, number of changes, ramps, jitter, active hours.
    """
    s = settings
    p = _schedule(hours, rng, changes_per_day=s.p_changes_per_day, amplitude=s.p_max_kw, settings=s)
    q = _schedule(
        hours, rng, changes_per_day=s.q_changes_per_day, amplitude=s.q_max_kvar, settings=s
    )
    if s.noise_kw > 0.0:
        jitter = rng.standard_normal((2, hours.size)) * s.noise_kw
        p = p + np.where(p != 0.0, jitter[0], 0.0)
        q = q + np.where(q != 0.0, jitter[1], 0.0)
    return InjectionProfile(p_kw=p, q_kvar=q)


def tap_changer(
    deviation_pu: FloatArray, *, step_pu: float, deadband_pu: float, delay_s: float
) -> FloatArray:
    """Voltage correction [pu] of an on-load tap changer regulating ``deviation_pu`` to 0.

    When ``deviation + correction`` stays outside ``±deadband_pu`` for ``delay_s`` seconds
    the correction moves one ``step_pu`` towards zero deviation (1-s samples).
    """
    n = deviation_pu.size
    correction = np.zeros(n)
    if step_pu <= 0.0 or n == 0:
        return correction
    delay = max(round(delay_s), 1)
    taps = 0
    t = 0
    while t < n:
        d = deviation_pu[t:] + taps * step_pu
        out = np.abs(d) > deadband_pu
        # first k with out[k - delay + 1 .. k] all true, same side
        side = np.sign(d) * out
        runs_up = _run_lengths(side > 0)
        runs_dn = _run_lengths(side < 0)
        hit = np.flatnonzero((runs_up >= delay) | (runs_dn >= delay))
        if hit.size == 0:
            break
        k = int(hit[0])
        taps -= int(np.sign(d[k]))
        t = t + k + 1
        correction[t:] = taps * step_pu
    return correction


def _run_lengths(mask: NDArray[np.bool_]) -> NDArray[np.int64]:
    """For each position, the length of the run of True values ending there (0 if False)."""
    idx = np.arange(mask.size)
    last_false = np.maximum.accumulate(np.where(~mask, idx, -1))
    return np.where(mask, idx - last_false, 0)


def slack_voltage(sun: FloatArray, rng: np.random.Generator, settings: SlackSettings) -> FloatArray:
    """The slack bus voltage magnitude [pu], 1-s samples.

    Parameters
    ----------
    sun : array (T,)
        Clear-sky ghi over its daily maximum (0 at night, 1 at solar noon).
    rng : numpy.random.Generator
        The slack's own stream.
    settings : SlackSettings
        Level, swing, drift, fluctuation and tap changer.
    """
    s = settings
    n = sun.size
    drift = ou_process(n, rng, sigma=s.drift_pu, tau_s=s.drift_tau_s)
    fast = ou_process(n, rng, sigma=s.noise_pu, tau_s=s.noise_tau_s)
    deviation = s.daily_swing_pu * sun + drift + fast
    taps = tap_changer(
        deviation, step_pu=s.tap_step_pu, deadband_pu=s.tap_deadband_pu, delay_s=s.tap_delay_s
    )
    return s.vm_pu + deviation + taps


def tap_count(vm_pu: Iterable[float], step_pu: float) -> int:
    """Number of tap steps in a slack voltage series (jumps larger than half a step)."""
    v = np.asarray(list(vm_pu) if not isinstance(vm_pu, np.ndarray) else vm_pu, dtype=float)
    return int(np.sum(np.abs(np.diff(v)) > step_pu / 2.0))
