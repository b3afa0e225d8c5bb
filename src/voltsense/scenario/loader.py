"""Find, read and validate scenarios: built-in names or TOML files, with ``extends``."""

from __future__ import annotations

import tomllib
from collections.abc import Mapping, Sequence
from importlib import resources
from pathlib import Path
from typing import Any

from voltsense.errors import ConfigError
from voltsense.scenario.config import Scenario
from voltsense.scenario.refit import fit_to_network
from voltsense.scenario.validate import parse_scenario

__all__ = ["BUILTIN_SCENARIOS", "DEFAULT_SCENARIO", "builtin_text", "load_scenario"]

#: Names of the built-in scenarios, the default first.
BUILTIN_SCENARIOS: tuple[str, ...] = ("desl-2022-07-18", "cigre-lv-residential")
DEFAULT_SCENARIO = BUILTIN_SCENARIOS[0]


def builtin_text(name: str) -> str:
    """The TOML text of built-in scenario ``name``."""
    if name not in BUILTIN_SCENARIOS:
        raise ConfigError(
            f"unknown built-in scenario {name!r}; allowed: {', '.join(BUILTIN_SCENARIOS)}"
        )
    return (resources.files("voltsense.scenario") / "builtin" / f"{name}.toml").read_text(
        encoding="utf-8"
    )


def _parse_toml(text: str, source: str) -> dict[str, Any]:
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"not valid TOML: {exc}", source=source) from None
    except RecursionError:
        raise ConfigError(
            "not a usable scenario: arrays or tables nested too deeply", source=source
        ) from None


def _merge(base: Mapping[str, Any], top: Mapping[str, Any]) -> dict[str, Any]:
    """Tables merge key by key; anything else (arrays of tables included) is replaced."""
    out = dict(base)
    for k, v in top.items():
        if isinstance(v, Mapping) and isinstance(out.get(k), Mapping):
            out[k] = _merge(out[k], v)
        else:
            out[k] = v
    return out


def _resolve(name_or_path: str | Path, chain: tuple[str, ...]) -> tuple[dict[str, Any], str, Path]:
    """Raw data (``extends`` resolved), its source label and its base directory."""
    text_name = str(name_or_path)
    if text_name in BUILTIN_SCENARIOS and not Path(text_name).is_file():
        source = f"<built-in {text_name}>"
        data = _parse_toml(builtin_text(text_name), source)
        base_dir = Path.cwd()
    else:
        path = Path(name_or_path).expanduser()
        if not path.is_file():
            raise ConfigError(
                f"unknown scenario {text_name!r}: not a built-in "
                f"({', '.join(BUILTIN_SCENARIOS)}) and no such file"
            )
        source = str(path)
        try:
            text = path.read_text(encoding="utf-8")
        except (OSError, UnicodeDecodeError) as exc:
            raise ConfigError(f"cannot read: {exc}", source=source) from None
        data = _parse_toml(text, source)
        base_dir = path.resolve().parent
    parent = data.pop("extends", None)
    if parent is not None:
        if not isinstance(parent, str):
            raise ConfigError(
                f"extends: expected a scenario name or path, got {parent!r}", source=source
            )
        parent_ref: str | Path = parent
        if parent not in BUILTIN_SCENARIOS:
            candidate = Path(parent).expanduser()
            parent_ref = candidate if candidate.is_absolute() else base_dir / candidate
        if str(parent_ref) in chain or source in chain:
            raise ConfigError(f"extends: cycle {' -> '.join((*chain, source))}", source=source)
        base, _, _ = _resolve(parent_ref, (*chain, source))
        base = fit_to_network(base, data, base_dir=base_dir, source=source)
        data = _merge(base, data)
    return data, source, base_dir


def load_scenario(
    name_or_path: str | Path = DEFAULT_SCENARIO, *, overrides: Sequence[str] = ()
) -> Scenario:
    """Load and validate a scenario.

    Parameters
    ----------
    name_or_path : str or path
        A built-in name (``desl-2022-07-18``, the default, or ``cigre-lv-residential``) or a
        TOML file. A file may start from another scenario with ``extends = "NAME|FILE"``:
        its tables are merged key by key over the parent's (arrays of tables such as
        ``[[pv]]`` replace the parent's).
    overrides : sequence of str
        ``KEY=VALUE`` items applied before validation, for example ``weather.sky=cloudy``,
        ``measurement.pmu_buses=B01,B11`` or ``pv.PV1.kwp=18``.

    Returns
    -------
    Scenario

    Raises
    ------
    ConfigError
        Unknown name or missing file, bad TOML, or every validation problem at once.
    """
    data, source, base_dir = _resolve(name_or_path, ())
    return parse_scenario(data, overrides=overrides, source=source, base_dir=base_dir)
