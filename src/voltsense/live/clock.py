"""The emulator's clock: which second of the scenario day the twin shows at a UTC second.

The twin runs in real time on the wall clock: frames keep their true UTC time stamps, and
the UTC second ``soc`` shows the scenario's second

``position(soc) = (start + floor((soc − anchor) · speed)) mod n_steps``

of the scenario's ``[time]`` window (the day repeats after its last second). ``speed`` > 1
moves the twin's day faster (the sun, the loads) while every protocol keeps real time.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass

from voltsense.errors import ConfigError

__all__ = ["TwinClock", "parse_time_of_day"]

_HMS = re.compile(r"^(\d{1,2}):(\d{2})(?::(\d{2}))?$")


def parse_time_of_day(text: str, *, where: str = "--start") -> int:
    """Seconds after midnight of ``HH:MM[:SS]`` or of a plain number of seconds.

    Raises
    ------
    ConfigError
        Naming ``where`` and the accepted forms.
    """
    value = text.strip()
    m = _HMS.match(value)
    if m:
        h, mi, s = int(m.group(1)), int(m.group(2)), int(m.group(3) or 0)
        if h < 24 and mi < 60 and s < 60:
            return h * 3600 + mi * 60 + s
    elif value.isdigit() and int(value) < 86400:
        return int(value)
    raise ConfigError(
        f"{where}={text!r} is not a time of day; allowed: HH:MM[:SS] (00:00:00..23:59:59) "
        "or seconds after midnight (0..86399)"
    )


@dataclass(frozen=True)
class TwinClock:
    """Map UTC seconds to positions of the scenario window.

    Parameters
    ----------
    anchor_soc : int
        UTC second [s, Unix time] at which the twin is at ``start_position``.
    start_position : int
        Position in the window (0 = its first second) at ``anchor_soc``.
    n_steps : int
        Length of the window [s].
    window_start_s : int
        Second of the day (UTC) of position 0 (the scenario's ``time.start_s``).
    speed : float
        Scenario seconds per wall-clock second, ``0 < speed <= 3600``.
    """

    anchor_soc: int
    start_position: int
    n_steps: int
    window_start_s: int = 0
    speed: float = 1.0

    def __post_init__(self) -> None:
        problems = []
        if self.n_steps < 1:
            problems.append(f"n_steps={self.n_steps} must be >= 1")
        if not 0 <= self.start_position < max(self.n_steps, 1):
            problems.append(f"start_position={self.start_position} outside 0..{self.n_steps - 1}")
        if not (math.isfinite(self.speed) and 0 < self.speed <= 3600):
            problems.append(f"speed={self.speed!r}; allowed: 0 < speed <= 3600")
        if problems:
            raise ConfigError(problems, source="twin clock")

    @classmethod
    def starting_at(
        cls,
        second_of_day: int,
        *,
        anchor_soc: int,
        window_start_s: int,
        n_steps: int,
        speed: float = 1.0,
    ) -> TwinClock:
        """The clock whose twin shows ``second_of_day`` at ``anchor_soc``.

        Raises
        ------
        ConfigError
            If ``second_of_day`` lies outside the scenario's window.
        """
        pos = second_of_day - window_start_s
        if not 0 <= pos < n_steps:
            raise ConfigError(
                f"start {_hms(second_of_day)} is outside the scenario's window "
                f"{_hms(window_start_s)}..{_hms(window_start_s + n_steps - 1)} "
                "(time.start_s, time.duration_s); allowed: a time inside it"
            )
        return cls(anchor_soc, pos, n_steps, window_start_s, speed)

    def position(self, soc: int) -> int:
        """Position in the window shown at UTC second ``soc``."""
        step = math.floor((soc - self.anchor_soc) * self.speed)
        return (self.start_position + step) % self.n_steps

    def second_of_day(self, soc: int) -> int:
        """Second of the scenario day (UTC) shown at UTC second ``soc``."""
        return self.window_start_s + self.position(soc)


def _hms(second: int) -> str:
    second %= 86400
    return f"{second // 3600:02d}:{second // 60 % 60:02d}:{second % 60:02d}"
