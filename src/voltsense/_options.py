"""Helpers for keyword-only options: reject unknown names and bad choices clearly."""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from typing import Any

from voltsense.errors import ConfigError


def reject_unknown(where: str, given: Mapping[str, Any], allowed: Iterable[str]) -> None:
    """Raise :class:`ConfigError` naming every unknown option in ``given``."""
    allowed_set = set(allowed)
    unknown = sorted(set(given) - allowed_set)
    if unknown:
        raise ConfigError(
            [
                f"{where}: unknown option {name!r}; allowed: {', '.join(sorted(allowed_set))}"
                for name in unknown
            ]
        )


def check_choice(where: str, name: str, value: object, allowed: Iterable[object]) -> None:
    """Raise :class:`ConfigError` if ``value`` is not one of ``allowed``."""
    options = list(allowed)
    if value not in options:
        raise ConfigError(
            f"{where}: {name}={value!r} is not allowed; allowed: "
            + ", ".join(repr(o) for o in options)
        )
