"""The sweep spec: which scenarios, controllers, seeds and scenario overrides to run.

A spec is TOML (example in ``docs/sweep.md``)::

    scenario = "desl-2022-07-18"            # a built-in name or a scenario file; or a list
    controllers = ["robust", "nonrobust"]
    seeds = [1, 2, 3, 4]                    # or {start = 1, count = 20}
    [grid]                                  # the Cartesian product of these overrides
    "weather.sky" = ["clear", "cloudy"]
    "slack.vm_pu" = [1.02, 1.03]
    [set]                                   # fixed overrides for every run
    "control.period_s" = 30

The runs are the product scenario x grid row x seed x controller. Overrides are the
``--set KEY=VALUE`` mechanism of :mod:`voltsense.scenario.overrides`; the top-level keys are
read with the scenario schema (:func:`voltsense.scenario.schema.parse_table`), and ``[grid]``
and ``[set]`` are checked by loading each scenario with them, so that every problem of a spec
is reported at once, each with its key and the allowed values.
"""

from __future__ import annotations

import datetime as dt
import hashlib
import itertools
import json
import tomllib
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

import tomli_w

from voltsense.control import CONTROLLER_NAMES
from voltsense.errors import ConfigError
from voltsense.scenario.loader import BUILTIN_SCENARIOS, DEFAULT_SCENARIO, load_scenario
from voltsense.scenario.schema import parse_table

__all__ = ["Group", "RunRow", "SeedRange", "SweepSpec", "load_spec", "parse_spec"]

if TYPE_CHECKING:
    ControllerName = str
else:  # the schema reads the allowed names from the annotation: one list, the registry's
    ControllerName = Literal[CONTROLLER_NAMES]

#: Top-level keys of a spec file.
TOP_KEYS: tuple[str, ...] = ("scenario", "controllers", "seeds", "grid", "set")

#: Above this many grid rows per scenario, each grid value is checked on its own (one key
#: varied at a time) instead of every row (a scenario loads in about 3 ms).
MAX_CHECKED_ROWS = 2000


@dataclass(frozen=True, kw_only=True)
class _SpecKeys:
    """The top-level keys of a spec that the scenario schema reads."""

    scenario: tuple[str, ...] = field(
        default=(DEFAULT_SCENARIO,),
        metadata={"doc": "built-in scenario names or scenario files (relative to the spec)"},
    )
    controllers: tuple[ControllerName, ...] = field(
        metadata={"doc": "controllers run on every scenario, grid row and seed"}
    )
    seeds: tuple[int, ...] = field(metadata={"doc": "scenario seeds (override seed=N)", "lo": 0})


@dataclass(frozen=True, kw_only=True)
class SeedRange:
    """``seeds = {start = S, count = N}``: the seeds S, S+1, ..., S+N-1."""

    start: int = field(metadata={"doc": "first seed", "lo": 0})
    count: int = field(metadata={"doc": "number of seeds", "lo": 1})


def toml_literal(value: Any) -> str:
    """``value`` written as a TOML literal on one line, the text ``--set KEY=VALUE`` takes."""
    if isinstance(value, list | tuple):
        return "[" + ", ".join(toml_literal(v) for v in value) + "]"
    return tomli_w.dumps({"v": value}).split("=", 1)[1].strip()


def override(key: str, value: Any) -> str:
    """The ``KEY=VALUE`` text of one override."""
    return f"{key}={toml_literal(value)}"


@dataclass(frozen=True)
class RunRow:
    """One run of a sweep: a pure function of these fields.

    Attributes
    ----------
    run_id : str
        Stable hash of the row (scenario as written, controller, seed, overrides): the name of
        its folder ``runs/<run_id>/``.
    scenario : str
        The scenario as the spec names it.
    scenario_ref : str
        What :func:`voltsense.simulation.engine.prepare` loads: a built-in name or an
        absolute path.
    controller : str
    seed : int
    grid : tuple of (key, value)
        The swept keys and this row's values, in the spec's order.
    overrides : tuple of str
        Every ``KEY=VALUE`` of the run: ``[set]``, then the grid row, then ``seed=N``.
    """

    run_id: str
    scenario: str
    scenario_ref: str
    controller: str
    seed: int
    grid: tuple[tuple[str, Any], ...]
    overrides: tuple[str, ...]


@dataclass(frozen=True)
class Group:
    """The runs that share one preparation (scenario, seed, grid row): one task."""

    group_id: str
    scenario_ref: str
    overrides: tuple[str, ...]
    runs: tuple[RunRow, ...]


def run_id(scenario: str, controller: str, seed: int, overrides: Sequence[str]) -> str:
    """The stable id of a run: 16 hex digits of a SHA-256 of its canonical description.

    The overrides are sorted, so the order of the keys in the spec does not matter.
    """
    text = json.dumps(
        {
            "scenario": scenario,
            "controller": controller,
            "seed": seed,
            "overrides": sorted(overrides),
        },
        sort_keys=True,
    )
    return hashlib.sha256(text.encode("utf-8")).hexdigest()[:16]


@dataclass(frozen=True, eq=False)
class SweepSpec:
    """A validated sweep spec (see the module docstring); :meth:`runs` lists its runs.

    Attributes
    ----------
    source : str
        Where the spec came from (its file), for messages.
    text : str
        The spec as TOML (written to ``DIR/spec.toml``).
    scenarios : tuple of str
        As written; ``scenario_refs`` are what is loaded (names or absolute paths).
    controllers : tuple of str
    seeds : tuple of int
    grid : tuple of (key, values)
        The swept keys, each with its values.
    fixed : tuple of (key, value)
        The ``[set]`` overrides.
    """

    source: str
    text: str
    scenarios: tuple[str, ...]
    scenario_refs: tuple[str, ...]
    controllers: tuple[str, ...]
    seeds: tuple[int, ...]
    grid: tuple[tuple[str, tuple[Any, ...]], ...]
    fixed: tuple[tuple[str, Any], ...]

    @property
    def grid_keys(self) -> tuple[str, ...]:
        return tuple(k for k, _ in self.grid)

    def grid_rows(self) -> list[tuple[tuple[str, Any], ...]]:
        """The Cartesian product of the grid, one row of (key, value) pairs per point."""
        keys = self.grid_keys
        return [tuple(zip(keys, values, strict=True)) for values in _product(self.grid)]

    def groups(self) -> list[Group]:
        """One group per (scenario, grid row, seed), each with its controllers' runs."""
        fixed = tuple(override(k, v) for k, v in self.fixed)
        out: list[Group] = []
        for scenario, ref in zip(self.scenarios, self.scenario_refs, strict=True):
            for row in self.grid_rows():
                for seed in self.seeds:
                    overrides = (*fixed, *(override(k, v) for k, v in row), f"seed={seed}")
                    runs = tuple(
                        RunRow(
                            run_id=run_id(scenario, c, seed, overrides),
                            scenario=scenario,
                            scenario_ref=ref,
                            controller=c,
                            seed=seed,
                            grid=row,
                            overrides=overrides,
                        )
                        for c in self.controllers
                    )
                    gid = run_id(scenario, "", seed, overrides)
                    out.append(Group(gid, ref, overrides, runs))
        return out

    def runs(self) -> list[RunRow]:
        """Every run, in the order scenario, grid row, seed, controller."""
        return [r for g in self.groups() for r in g.runs]

    def __len__(self) -> int:
        n_rows = 1
        for _, values in self.grid:
            n_rows *= len(values)
        return len(self.scenarios) * n_rows * len(self.seeds) * len(self.controllers)

    def __repr__(self) -> str:
        grid = " x ".join(f"{k}[{len(v)}]" for k, v in self.grid) or "no grid"
        return (
            f"<SweepSpec {self.source}: {len(self)} runs = {len(self.scenarios)} scenario(s) x "
            f"{grid} x {len(self.seeds)} seed(s) x {len(self.controllers)} controller(s)>"
        )


def _product(grid: Sequence[tuple[str, Sequence[Any]]]) -> Iterator[tuple[Any, ...]]:
    return itertools.product(*(values for _, values in grid))


_SCALARS = (str, int, float, bool, dt.date, dt.time)


def _is_value(v: Any) -> bool:
    """A scalar or a list of scalars: what one override can set."""
    if isinstance(v, _SCALARS):
        return True
    return isinstance(v, list) and all(isinstance(x, _SCALARS) for x in v)


def _flatten(table: Mapping[str, Any], prefix: str = "") -> Iterator[tuple[str, Any]]:
    """``{"weather": {"sky": x}}`` and ``{"weather.sky": x}`` alike as ``("weather.sky", x)``."""
    for name, value in table.items():
        key = f"{prefix}{name}"
        if isinstance(value, Mapping):
            yield from _flatten(value, key + ".")
        else:
            yield key, value


def _resolve_scenario(text: str, base_dir: Path) -> str | None:
    """A built-in name as it is, a file as an absolute path, or None if neither."""
    path = Path(text).expanduser()
    path = path if path.is_absolute() else base_dir / path
    if path.is_file():
        return str(path.resolve())
    if text in BUILTIN_SCENARIOS:
        return text
    return None


def _where(key: str, grid: Mapping[str, Any], fixed: Mapping[str, Any]) -> str | None:
    if key == "seed":
        return "seeds"
    if key in grid:
        return f"grid.{json.dumps(key)}"
    if key in fixed:
        return f"set.{json.dumps(key)}"
    return None


def _rephrase(message: str, grid: Mapping[str, Any], fixed: Mapping[str, Any]) -> str:
    """A scenario problem named by the spec key that caused it (``grid."weather.sky"``)."""
    text = message.removeprefix("--set ")
    key, sep, rest = text.partition(":")
    base = key.split("[", 1)[0].strip()
    where = _where(base, grid, fixed)
    if not sep or where is None:
        return message
    detail = rest.strip()
    # "--set weather.skyy: unknown key 'weather.skyy'; ..." names the key once more.
    return f"{where}: {detail}"


def _check_scenario(
    scenario: str,
    ref: str,
    spec: _Parsed,
    problems: list[str],
    *,
    label: bool,
) -> None:
    """Load ``ref`` with the overrides of every grid row (or of every grid value)."""
    fixed = [override(k, v) for k, v in spec.fixed.items()]
    # the seed's range is convex: its extremes stand for all (none: the scenario's own seed)
    extremes = sorted({min(spec.seeds), max(spec.seeds)}) if spec.seeds else []
    seeds = [[f"seed={s}"] for s in extremes] or [[]]
    grid_items = list(spec.grid.items())
    n_rows = 1
    for _, values in grid_items:
        n_rows *= len(values)
    rows: list[list[str]]
    if n_rows <= MAX_CHECKED_ROWS:
        rows = [
            [override(k, v) for (k, _), v in zip(grid_items, values, strict=True)]
            for values in itertools.product(*(v for _, v in grid_items))
        ]
    else:
        first = [override(k, vs[0]) for k, vs in grid_items]
        rows = [first]
        for i, (k, vs) in enumerate(grid_items):
            rows += [[*first[:i], override(k, v), *first[i + 1 :]] for v in vs[1:]]
    found: dict[str, list[list[str]]] = {}  # problem -> the grid rows it occurs in
    for row in rows:
        for seed in seeds:
            try:
                load_scenario(ref, overrides=[*fixed, *row, *seed])
            except ConfigError as exc:
                for p in exc.problems:
                    seen = found.setdefault(_rephrase(p, spec.grid, spec.fixed), [])
                    if row not in seen:
                        seen.append(row)
                if any(p.startswith("--set") for p in exc.problems):
                    # an unknown key fails every row alike: one row says it all
                    break
    out: list[str] = []
    for text, in_rows in found.items():
        if len(grid_items) > 1 and len(in_rows) < len(rows):  # a combination's problem
            example = ", ".join(in_rows[0])
            text += f" (in {len(in_rows)} of {len(rows)} grid rows, such as {example})"
        out.append(text)
    suffix = f" (scenario {scenario!r})" if label else ""
    problems.extend(f"{p}{suffix}" for p in out)


@dataclass
class _Parsed:
    scenarios: list[str]
    controllers: list[str]
    seeds: list[int]
    grid: dict[str, list[Any]]
    fixed: dict[str, Any]


def parse_spec(
    data: Mapping[str, Any],
    *,
    source: str = "<sweep>",
    base_dir: str | Path = ".",
    text: str | None = None,
) -> SweepSpec:
    """Validate a sweep spec given as a mapping (what :func:`tomllib.loads` returns).

    Parameters
    ----------
    data : mapping
        The spec's keys (see the module docstring).
    source : str
        Where the spec came from, named in every error.
    base_dir : path
        Directory that scenario files are resolved against.
    text : str, optional
        The spec's TOML text; written from ``data`` if not given.

    Raises
    ------
    ConfigError
        Listing every problem: unknown top-level keys, unknown controllers and scenario keys
        (with the allowed ones), bad seeds, empty lists, values the scenario rejects.
    """
    problems: list[str] = []
    base = Path(base_dir)
    for name in data:
        if name not in TOP_KEYS:
            problems.append(f"{name}: unknown key; allowed at the top level: {', '.join(TOP_KEYS)}")
    raw: dict[str, Any] = {k: data[k] for k in ("scenario", "controllers", "seeds") if k in data}
    missing = {"controllers", "seeds"} - set(raw)
    if "controllers" in missing:
        problems.append(f"controllers: missing; allowed: a list of {', '.join(CONTROLLER_NAMES)}")
    if "seeds" in missing:
        problems.append("seeds: missing; allowed: a list of seeds >= 0 or {start = S, count = N}")
    raw.update({k: [] for k in missing})
    if isinstance(raw.get("scenario"), str):
        raw["scenario"] = [raw["scenario"]]
    invalid: set[str] = set()
    seed_range = raw.get("seeds")
    if isinstance(seed_range, Mapping):
        rng = parse_table(SeedRange, seed_range, "seeds.", problems, invalid)
        raw["seeds"] = list(range(rng.start, rng.start + rng.count)) if not invalid else []
    keys = parse_table(_SpecKeys, raw, "", problems, invalid)
    for name in ("scenario", "controllers", "seeds"):
        value = getattr(keys, name)
        broken = name in missing or any(k.startswith(name) for k in invalid)
        if not broken and not value:
            problems.append(f"{name}: empty; give at least one")
        given = raw.get(name)
        listed = [json.dumps(v, default=str) for v in given] if isinstance(given, list) else []
        dupes = sorted({v for v in listed if listed.count(v) > 1})
        if dupes:
            problems.append(f"{name}: listed more than once: {', '.join(dupes)}")

    grid: dict[str, list[Any]] = {}
    grid_table = data.get("grid", {})
    if not isinstance(grid_table, Mapping):
        problems.append("grid: expected a table of KEY = [values]")
        grid_table = {}
    for key, values in _flatten(grid_table):
        where = f"grid.{json.dumps(key)}"
        if not isinstance(values, list):
            problems.append(f"{where}: expected a list of values, got {values!r}")
        elif not values:
            problems.append(f"{where}: empty list; give at least one value")
        elif not all(_is_value(v) for v in values):
            problems.append(f"{where}: allowed: a list of scalars (or of lists of scalars)")
        elif len({toml_literal(v) for v in values}) < len(values):
            problems.append(f"{where}: a value is listed more than once")
        else:
            grid[key] = values
    fixed: dict[str, Any] = {}
    set_table = data.get("set", {})
    if not isinstance(set_table, Mapping):
        problems.append("set: expected a table of KEY = value")
        set_table = {}
    for key, value in _flatten(set_table):
        if not _is_value(value):
            problems.append(f"set.{json.dumps(key)}: allowed: a scalar or a list of scalars")
        else:
            fixed[key] = value
    for key in sorted(set(grid) & set(fixed)):
        problems.append(f"set.{json.dumps(key)}: also swept in [grid]; give it in one of them")
    for key in (k for k in [*grid, *fixed] if k == "seed"):
        problems.append(f"{key}: the seed is swept by the top-level key seeds, not by {key}")
    grid.pop("seed", None)
    fixed.pop("seed", None)

    refs: list[str] = []
    for i, scenario in enumerate(keys.scenario):
        ref = _resolve_scenario(scenario, base)
        if ref is None:
            problems.append(
                f"scenario[{i}]: {scenario!r} is neither a built-in scenario "
                f"({', '.join(BUILTIN_SCENARIOS)}) nor a file (relative to {base})"
            )
        refs.append(ref or "")
    seeds_ok = not any(k.startswith("seeds") for k in invalid)
    seeds = list(keys.seeds) if seeds_ok else []  # broken seeds are reported once, above
    parsed = _Parsed(list(keys.scenario), list(keys.controllers), seeds, grid, fixed)
    for scenario, ref in zip(keys.scenario, refs, strict=True):
        if ref:
            _check_scenario(scenario, ref, parsed, problems, label=len(keys.scenario) > 1)
    if problems:
        raise ConfigError(problems, source=source)
    if text is None:
        text = tomli_w.dumps({k: v for k, v in data.items() if k in TOP_KEYS})
    return SweepSpec(
        source=source,
        text=text,
        scenarios=tuple(keys.scenario),
        scenario_refs=tuple(refs),
        controllers=tuple(keys.controllers),
        seeds=tuple(keys.seeds),
        grid=tuple((k, tuple(v)) for k, v in grid.items()),
        fixed=tuple(fixed.items()),
    )


def load_spec(path: str | Path) -> SweepSpec:
    """Read and validate a sweep spec file (TOML).

    Scenario files named in it are resolved against the spec's directory.

    Raises
    ------
    ConfigError
        Missing file, bad TOML (with line and column), or every problem of the spec at once,
        each with its key and the allowed values; the message starts with the spec's path.
    """
    file = Path(path)
    try:
        text = file.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"cannot read sweep spec: {exc}", source=str(file)) from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"not valid TOML: {exc}", source=str(file)) from None
    return parse_spec(data, source=str(file), base_dir=file.resolve().parent, text=text)
