"""What every actuator shares: the setpoint, the delivery outcome, the protocol the loop uses.

The control loop produces one :class:`Setpoint` per controllable plant every period and
hands the list to an :class:`Actuator` with :meth:`Actuator.send`. ``send`` never blocks:
the simulated actuator applies the setpoints at once, the live ones (UDP, SunSpec) put them
on the wire and finish delivery (acknowledgement, timeout, retry) in the background of the
running event loop, reporting each outcome as a :class:`Delivery` to an optional callback
and in their counters. A cycle's deadline is therefore never spent waiting for an inverter.
"""

from __future__ import annotations

import ipaddress
import logging
import math
import time
from collections import Counter
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Literal, Protocol, runtime_checkable

from voltsense.errors import ConfigError, InputDataError, VoltsenseError

_log = logging.getLogger(__name__)

__all__ = [
    "ActuationError",
    "Actuator",
    "Delivery",
    "DeliveryStatus",
    "RateLimitedLog",
    "RoutingActuator",
    "Setpoint",
    "check_bind_host",
    "is_loopback_host",
    "setpoints_from_arrays",
]

DeliveryStatus = Literal["acked", "sent", "failed", "superseded"]


@dataclass(frozen=True, slots=True)
class Setpoint:
    """One plant's setpoint.

    Attributes
    ----------
    plant : str
        Plant name (as in the scenario and the site file), e.g. ``"PV1"``.
    p_kw : float
        Active-power cap [kW], ``>= 0``: the plant delivers ``min(p_kw, available)``.
        ``math.inf`` means no cap (no curtailment).
    q_kvar : float
        Reactive-power target [kvar], generator sign (positive = into the grid); the
        plant delivers it within its capability. ``0`` for a P-only plant.
    valid_until : float or None
        Expiry [s since the Unix epoch, UTC]; after it the plant reverts to its default
        (no cap, ``q = 0``). ``None``: valid until replaced.
    """

    plant: str
    p_kw: float
    q_kvar: float = 0.0
    valid_until: float | None = None

    def __post_init__(self) -> None:
        problems = []
        if not isinstance(self.plant, str) or not self.plant:
            problems.append(f"plant={self.plant!r}; allowed: a non-empty name")
        if not isinstance(self.p_kw, int | float) or math.isnan(self.p_kw) or self.p_kw < 0:
            problems.append(f"p_kw={self.p_kw!r}; allowed: >= 0 or math.inf")
        if not isinstance(self.q_kvar, int | float) or not math.isfinite(self.q_kvar):
            problems.append(f"q_kvar={self.q_kvar!r}; allowed: a finite number")
        if self.valid_until is not None and not math.isfinite(self.valid_until):
            problems.append(f"valid_until={self.valid_until!r}; allowed: finite or None")
        if problems:
            raise InputDataError("invalid setpoint: " + "; ".join(problems))


def setpoints_from_arrays(
    plants: Sequence[str],
    p_kw: Sequence[float],
    q_kvar: Sequence[float],
    *,
    valid_until: float | None = None,
) -> list[Setpoint]:
    """One :class:`Setpoint` per plant from the controller's arrays (plant order).

    Parameters
    ----------
    plants : sequence of str
        Plant names, in the order of the arrays.
    p_kw, q_kvar : sequence of float
        Active-power caps [kW] and reactive-power setpoints [kvar], shaped ``(n_plant,)``.
    valid_until : float, optional
        Common expiry [s, Unix time UTC].
    """
    if not len(plants) == len(p_kw) == len(q_kvar):
        raise InputDataError(
            f"plants, p_kw, q_kvar have lengths {len(plants)}, {len(p_kw)}, {len(q_kvar)}"
        )
    return [
        Setpoint(plant=name, p_kw=float(p), q_kvar=float(q), valid_until=valid_until)
        for name, p, q in zip(plants, p_kw, q_kvar, strict=True)
    ]


@dataclass(frozen=True, slots=True)
class Delivery:
    """The outcome of delivering one setpoint.

    Attributes
    ----------
    setpoint : Setpoint
        What was sent.
    status : {"acked", "sent", "failed", "superseded"}
        ``acked``: the inverter confirmed it; ``sent``: on the wire, no confirmation
        asked for; ``failed``: no confirmation after every retry (or a transport error);
        ``superseded``: a newer setpoint for the same plant replaced it before it was
        confirmed.
    attempts : int
        Transmissions made (1 + retries used).
    rtt_s : float or None
        Round-trip time of the confirmed attempt [s]; ``None`` unless ``acked``.
    error : str or None
        Why it failed, if it did.
    """

    setpoint: Setpoint
    status: DeliveryStatus
    attempts: int
    rtt_s: float | None = None
    error: str | None = None


@runtime_checkable
class Actuator(Protocol):
    """What the control loop needs from an actuator.

    ``send`` hands over the period's setpoints and returns at once; ``counters`` reports
    what happened so far (at least ``setpoints_sent``) as a JSON-ready dict.
    """

    def send(self, setpoints: Sequence[Setpoint]) -> None:
        """Hand over setpoints (at most one per plant); never blocks."""
        ...

    @property
    def counters(self) -> dict[str, int]:
        """Snapshot of the counters."""
        ...


class ActuationError(VoltsenseError, RuntimeError):
    """An actuator or endpoint used out of order (sending before ``start()``, reading the
    address of a server that does not listen...)."""


class RateLimitedLog:
    """Log lines per key with a budget: the first ``burst``, then one per ``interval_s``.

    What is held back is counted (:attr:`suppressed`) and announced with the next line
    that goes out, so a flood of rejected datagrams costs a few lines, never a disk.

    Parameters
    ----------
    logger : logging.Logger
        Where the lines go.
    burst : int
        Lines per key logged without delay.
    interval_s : float
        Least time between two further lines of the same key [s].
    clock : callable
        Monotonic clock [s].
    """

    def __init__(
        self,
        logger: logging.Logger,
        *,
        burst: int = 5,
        interval_s: float = 10.0,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self._logger = logger
        self._burst = burst
        self._interval_s = interval_s
        self._clock = clock
        self._sent: Counter[str] = Counter()
        self._last: dict[str, float] = {}
        self._held: Counter[str] = Counter()
        #: Lines not logged, by key.
        self.suppressed: Counter[str] = Counter()

    def log(self, level: int, key: str, message: str, *args: object) -> bool:
        """Log ``message % args`` unless ``key`` is over budget; True if it was logged."""
        now = self._clock()
        if self._sent[key] >= self._burst and now - self._last.get(key, -math.inf) < (
            self._interval_s
        ):
            self._held[key] += 1
            self.suppressed[key] += 1
            return False
        held = self._held.pop(key, 0)
        if held:
            message += f" ({held} similar lines suppressed)"
        self._sent[key] += 1
        self._last[key] = now
        self._logger.log(level, message, *args)
        return True


class RoutingActuator:
    """Dispatch each setpoint to the actuator of its plant.

    Parameters
    ----------
    routes : mapping of str to Actuator
        Plant name to the actuator that serves it (several plants may share one).

    Notes
    -----
    Setpoints for a plant without a route are dropped, logged and counted as
    ``unknown_plant``. An actuator whose ``send`` raises is logged and counted
    (``send_failures``); the other actuators still get their setpoints. ``counters`` sums
    the counters of the distinct actuators.
    """

    def __init__(self, routes: Mapping[str, Actuator]) -> None:
        for plant, actuator in routes.items():
            if not isinstance(actuator, Actuator):
                raise ConfigError(
                    f"RoutingActuator: the route of plant {plant!r} is {actuator!r}; allowed: "
                    "an Actuator (send, drain, counters)"
                )
        self._routes = dict(routes)
        self._unknown = 0
        self._send_errors = 0

    @property
    def plants(self) -> tuple[str, ...]:
        """The plants with a route."""
        return tuple(self._routes)

    def send(self, setpoints: Sequence[Setpoint]) -> None:
        """Group ``setpoints`` by actuator and send each group."""
        groups: dict[int, tuple[Actuator, list[Setpoint]]] = {}
        for sp in setpoints:
            actuator = self._routes.get(sp.plant)
            if actuator is None:
                self._unknown += 1
                _log.warning(
                    "no actuator for plant %r; setpoint dropped (known: %s)",
                    sp.plant,
                    ", ".join(self._routes),
                )
                continue
            groups.setdefault(id(actuator), (actuator, []))[1].append(sp)
        for actuator, group in groups.values():
            try:
                actuator.send(group)
            except Exception:  # one actuator's failure must not stop the others' setpoints
                self._send_errors += 1
                _log.exception(
                    "sending setpoints for %s failed", ", ".join(sp.plant for sp in group)
                )

    @property
    def counters(self) -> dict[str, int]:
        """Counters of every distinct actuator, summed, plus ``unknown_plant``."""
        total: Counter[str] = Counter()
        seen: set[int] = set()
        for actuator in self._routes.values():
            if id(actuator) not in seen:
                seen.add(id(actuator))
                total.update(actuator.counters)
        total["unknown_plant"] += self._unknown
        total["send_failures"] += self._send_errors
        return dict(total)


def is_loopback_host(host: str) -> bool:
    """Whether ``host`` names a loopback address (``localhost``, 127.0.0.0/8, ``::1``).

    Host names other than ``localhost`` are not resolved and count as non-loopback;
    ``""`` and ``0.0.0.0`` (every interface) are non-loopback.
    """
    if host.lower() in {"localhost", "localhost."}:
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def check_bind_host(host: str, *, allow_non_loopback: bool, where: str) -> None:
    """Refuse to bind a non-loopback ``host`` unless explicitly allowed.

    Raises
    ------
    ConfigError
        If ``host`` is not loopback and ``allow_non_loopback`` is false.
    """
    if not allow_non_loopback and not is_loopback_host(host):
        raise ConfigError(
            f"{where}: refusing to listen on non-loopback address {host!r}; servers bind to "
            "loopback (127.0.0.1, ::1, localhost) unless the site file sets "
            "[network] allow_non_loopback = true"
        )
