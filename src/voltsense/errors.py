"""The voltsense exception hierarchy.

Every error raised on purpose by voltsense derives from :class:`VoltsenseError`, so a
caller can catch all of them at once; each subclass says what kind of thing went wrong.
Messages name what was wrong and where (file, key, line, bus).
"""

from __future__ import annotations

from collections.abc import Iterable

__all__ = [
    "ConfigError",
    "InputDataError",
    "PowerFlowDivergence",
    "ProtocolError",
    "SolverError",
    "VoltsenseError",
]


class VoltsenseError(Exception):
    """Base class of every error voltsense raises on purpose."""


class ConfigError(VoltsenseError, ValueError):
    """A configuration, scenario, network or option is invalid.

    Carries every problem found, not only the first, so that one run shows them all.

    Parameters
    ----------
    problems : str or iterable of str
        One message per problem.
    source : str, optional
        Where the configuration came from (a file name, ``"<network>"``...).
    """

    def __init__(self, problems: str | Iterable[str], *, source: str | None = None) -> None:
        self.problems: list[str] = [problems] if isinstance(problems, str) else list(problems)
        self.source = source
        head = f"{source}: " if source else ""
        if len(self.problems) == 1:
            message = head + self.problems[0]
        else:
            lines = "\n".join(f"  - {p}" for p in self.problems)
            message = f"{head}{len(self.problems)} problems:\n{lines}"
        super().__init__(message)


class InputDataError(VoltsenseError, ValueError):
    """Input arrays or measurement files are unusable (NaN, wrong shape, nothing left)."""


class PowerFlowDivergence(VoltsenseError, ArithmeticError):
    """A power flow did not converge where the caller asked for strictness.

    Parameters
    ----------
    message : str
        What happened.
    snapshots : sequence of int
        Indices of the snapshots that did not converge.
    """

    def __init__(self, message: str, *, snapshots: Iterable[int] = ()) -> None:
        self.snapshots = list(snapshots)
        super().__init__(message)


class SolverError(VoltsenseError, RuntimeError):
    """An optimisation solver failed or returned an unusable solution."""


class ProtocolError(VoltsenseError, ValueError):
    """A frame, datagram or register block violates its protocol."""
