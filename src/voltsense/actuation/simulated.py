"""The in-simulation actuator: PV converters that obey setpoints within their capability.

A plant delivers ``p = min(p_set, p_available, S)`` (never below 0) and then as much of the
reactive-power setpoint as its converter allows at that ``p``:
``|q| <= sqrt(S² − p²)`` (apparent-power rating ``S``) and ``|q| <= ζ·p`` with
``ζ = sqrt(1 − PF_min²) / PF_min`` (minimum power factor); a P-only converter delivers
``q = 0``. Active power has priority: ``q`` never reduces ``p``. This is the
feasible set of the robust controller (docs/method.md), so an optimal setpoint is delivered
as computed and only infeasible requests are clipped.

:func:`deliver_injection` is the pure, vectorised rule; :class:`SimulatedActuator` is the
:class:`~voltsense.actuation.base.Actuator` that holds the latest setpoint per plant and
applies the rule every second. The same class applies the setpoints accepted by the
emulator's UDP and SunSpec endpoints to the grid twin.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from voltsense.actuation.base import Setpoint
from voltsense.errors import ConfigError, InputDataError

__all__ = [
    "DeliveredInjection",
    "PlantCapability",
    "SetpointArrays",
    "SimulatedActuator",
    "deliver_injection",
    "reactive_capability",
]

_log = logging.getLogger(__name__)


@dataclass(frozen=True, slots=True)
class PlantCapability:
    """What a plant's converter can do.

    Attributes
    ----------
    plant : str
        Plant name, e.g. ``"PV2"``.
    s_kva : float
        Converter apparent-power rating [kVA], ``> 0``.
    pf_min : float
        Minimum power factor, ``0 < pf_min <= 1`` (1: no reactive power).
    q_capable : bool
        Whether the converter controls reactive power at all (False: P only).
    """

    plant: str
    s_kva: float
    pf_min: float = 1.0
    q_capable: bool = True

    def __post_init__(self) -> None:
        problems = []
        if not isinstance(self.plant, str) or not self.plant:
            problems.append(f"plant={self.plant!r}; allowed: a non-empty name")
        if not (isinstance(self.s_kva, int | float) and math.isfinite(self.s_kva)) or not (
            self.s_kva > 0
        ):
            problems.append(f"s_kva={self.s_kva!r}; allowed: finite > 0")
        if not (isinstance(self.pf_min, int | float) and 0 < self.pf_min <= 1):
            problems.append(f"pf_min={self.pf_min!r}; allowed: 0 < pf_min <= 1")
        if problems:
            raise ConfigError([f"PlantCapability: {p}" for p in problems])

    @property
    def q_per_p(self) -> float:
        """``ζ = sqrt(1 − PF_min²) / PF_min`` (0 for a P-only converter)."""
        if not self.q_capable:
            return 0.0
        return math.sqrt(1.0 - self.pf_min**2) / self.pf_min


@dataclass(frozen=True, slots=True)
class DeliveredInjection:
    """Injections the plants actually deliver.

    Attributes
    ----------
    p_kw : numpy.ndarray
        Active power [kW], generator sign, shaped like the broadcast inputs.
    q_kvar : numpy.ndarray
        Reactive power [kvar], generator sign, same shape.
    """

    p_kw: NDArray[np.float64]
    q_kvar: NDArray[np.float64]


@dataclass(frozen=True, slots=True)
class SetpointArrays:
    """The setpoints in force, one entry per plant.

    Attributes
    ----------
    p_kw : numpy.ndarray
        Active-power caps [kW], ``inf`` = no cap, shape ``(n_plant,)``.
    q_kvar : numpy.ndarray
        Reactive-power setpoints [kvar], shape ``(n_plant,)``.
    """

    p_kw: NDArray[np.float64]
    q_kvar: NDArray[np.float64]


def deliver_injection(
    p_set_kw: ArrayLike,
    q_set_kvar: ArrayLike,
    p_available_kw: ArrayLike,
    *,
    s_kva: ArrayLike,
    pf_min: ArrayLike,
    q_capable: ArrayLike,
) -> DeliveredInjection:
    """Delivered injections of converters given setpoints and available power.

    All arguments broadcast against each other; time-first ``(T, n_plant)`` or
    ``(n_plant,)`` is the usual layout, with the plant parameters shaped ``(n_plant,)``.

    Parameters
    ----------
    p_set_kw : array_like
        Active-power caps [kW]; ``inf`` = no cap. Negative or NaN caps count as 0.
    q_set_kvar : array_like
        Reactive-power setpoints [kvar], generator sign. NaN counts as 0.
    p_available_kw : array_like
        Maximum power the PV array offers now [kW]. Negative or NaN counts as 0.
    s_kva : array_like
        Converter apparent-power ratings [kVA].
    pf_min : array_like
        Minimum power factors, in ``(0, 1]``.
    q_capable : array_like of bool
        False for P-only converters.

    Returns
    -------
    DeliveredInjection
        ``p_kw = clip(min(p_set, p_available, S), 0)``;
        ``q_kvar = clip(q_set, −q_max, q_max)`` with
        ``q_max = min(sqrt(S² − p²), ζ·p)``, 0 where not ``q_capable``.
    """
    # np.where instead of np.nan_to_num (~10x its cost on a 30-s block, issue 13): the same
    # p and q, since a -inf cap or availability (nan_to_num: the most negative float) is
    # clipped to 0 either way.
    p_set = np.asarray(p_set_kw, dtype=float)
    p_set = np.where(np.isnan(p_set), 0.0, p_set)
    q_set = np.asarray(q_set_kvar, dtype=float)
    q_set = np.where(np.isfinite(q_set), q_set, 0.0)
    p_av = np.asarray(p_available_kw, dtype=float)
    p_av = np.where(np.isfinite(p_av), p_av, 0.0)
    s = np.asarray(s_kva, dtype=float)
    pf = np.asarray(pf_min, dtype=float)
    q_ok = np.asarray(q_capable, dtype=bool)
    p = np.maximum(np.minimum(np.minimum(p_set, p_av), s), 0.0)
    q_max = reactive_capability(p, s_kva=s, pf_min=pf, q_capable=q_ok)
    q = np.minimum(np.maximum(q_set, -q_max), q_max)  # np.clip, without its overhead
    return DeliveredInjection(p_kw=p, q_kvar=q + 0.0)  # + 0.0 turns -0.0 into 0.0


def reactive_capability(
    p_kw: ArrayLike, *, s_kva: ArrayLike, pf_min: ArrayLike, q_capable: ArrayLike
) -> NDArray[np.float64]:
    """Largest ``|q|`` [kvar] converters deliver at active power ``p_kw`` (0 <= p <= S):
    ``min(sqrt(S² − p²), ζ·p)`` with ``ζ = sqrt(1 − pf_min²)/pf_min``, 0 where not
    ``q_capable``. Arguments broadcast like :func:`deliver_injection`'s."""
    p = np.asarray(p_kw, dtype=float)
    s = np.asarray(s_kva, dtype=float)
    pf = np.asarray(pf_min, dtype=float)
    zeta = np.sqrt(1.0 - pf**2) / pf
    q_max = np.minimum(np.sqrt(np.maximum(s**2 - p**2, 0.0)), zeta * p)
    return np.where(np.asarray(q_capable, dtype=bool), q_max, 0.0)


class SimulatedActuator:
    """Holds the latest setpoint per plant and delivers it within converter capability.

    Parameters
    ----------
    plants : sequence of PlantCapability
        The controllable plants, in the order of the arrays this class returns.

    Notes
    -----
    Before any setpoint, and after a setpoint's ``valid_until`` has passed (when
    :meth:`deliver` is given ``now``), a plant runs at its default: no cap, ``q = 0``.
    """

    def __init__(self, plants: Sequence[PlantCapability]) -> None:
        names = [p.plant for p in plants]
        if not names:
            raise ConfigError("SimulatedActuator: at least one plant is needed")
        dupes = sorted({n for n in names if names.count(n) > 1})
        if dupes:
            raise ConfigError(f"SimulatedActuator: duplicate plant names {dupes}")
        self._plants = tuple(plants)
        self._index = {n: i for i, n in enumerate(names)}
        n = len(names)
        self._p_set = np.full(n, np.inf)
        self._q_set = np.zeros(n)
        self._valid_until = np.full(n, np.inf)
        self._s = np.array([p.s_kva for p in plants], dtype=float)
        self._pf = np.array([p.pf_min for p in plants], dtype=float)
        self._q_ok = np.array([p.q_capable for p in plants], dtype=bool)
        self._counts = {"setpoints_sent": 0, "unknown_plant": 0, "setpoints_expired": 0}

    @property
    def plants(self) -> tuple[str, ...]:
        """Plant names, in array order."""
        return tuple(self._index)

    def send(self, setpoints: Sequence[Setpoint]) -> None:
        """Store each setpoint as its plant's current one (applied from the next second)."""
        for sp in setpoints:
            i = self._index.get(sp.plant)
            if i is None:
                self._counts["unknown_plant"] += 1
                _log.warning("simulated actuator: unknown plant %r; setpoint dropped", sp.plant)
                continue
            self._counts["setpoints_sent"] += 1
            self._p_set[i] = sp.p_kw
            self._q_set[i] = sp.q_kvar
            self._valid_until[i] = np.inf if sp.valid_until is None else sp.valid_until

    def setpoints(self, *, now: float | None = None) -> SetpointArrays:
        """The setpoints in force at ``now`` [s, Unix time] (expired ones reverted)."""
        if now is not None:
            expired = (self._valid_until < now) & (np.isfinite(self._p_set) | (self._q_set != 0.0))
            if expired.any():
                self._counts["setpoints_expired"] += int(expired.sum())
                self._p_set[expired] = np.inf
                self._q_set[expired] = 0.0
                self._valid_until[expired] = np.inf
        return SetpointArrays(p_kw=self._p_set.copy(), q_kvar=self._q_set.copy())

    def deliver(self, p_available_kw: ArrayLike, *, now: float | None = None) -> DeliveredInjection:
        """Delivered injections for available power ``(n_plant,)`` or ``(T, n_plant)`` [kW]."""
        p_av = np.asarray(p_available_kw, dtype=float)
        if p_av.shape[-1:] != (len(self._plants),):
            raise InputDataError(
                f"p_available_kw has shape {p_av.shape}; expected (..., {len(self._plants)}) "
                f"for plants {', '.join(self.plants)}"
            )
        current = self.setpoints(now=now)
        return deliver_injection(
            current.p_kw, current.q_kvar, p_av, s_kva=self._s, pf_min=self._pf, q_capable=self._q_ok
        )

    @property
    def counters(self) -> dict[str, int]:
        """``setpoints_sent``, ``unknown_plant``, ``setpoints_expired``."""
        return dict(self._counts)
