"""The scenario schema read from the settings dataclasses: introspection, coercion, parsing.

Kinds come from the annotations (``float``, ``int``, ``bool``, ``str``, ``datetime.date``,
``Literal`` choices, ``tuple[X, ...]`` lists, nested dataclasses as tables and
``tuple[Dataclass, ...]`` as arrays of tables); ranges, units and meanings from the field
metadata that :func:`voltsense.scenario.config._key` records.
"""

from __future__ import annotations

import dataclasses
import datetime as dt
import math
import types
import typing
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from typing import Any, Literal

__all__ = [
    "MISSING",
    "KeyInfo",
    "aot_item",
    "coerce_scalar",
    "dataclass_of",
    "describe_keys",
    "fields_of",
    "literals",
    "neutral_value",
    "parse_table",
    "plain_value",
    "to_plain",
]


@dataclass(frozen=True)
class KeyInfo:
    """One scenario key, for documentation and error messages."""

    key: str
    kind: str
    default: Any
    required: bool
    allowed: tuple[Any, ...]
    unit: str
    doc: str


def _hints(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def fields_of(cls: type) -> Iterator[tuple[dataclasses.Field[Any], Any]]:
    hints = _hints(cls)
    for f in dataclasses.fields(cls):
        if f.metadata.get("internal"):
            continue
        yield f, hints[f.name]


def dataclass_of(tp: Any) -> type | None:
    return tp if isinstance(tp, type) and dataclasses.is_dataclass(tp) else None


def aot_item(tp: Any) -> type | None:
    """The dataclass of an array-of-tables annotation ``tuple[X, ...]``, else None."""
    if typing.get_origin(tp) is tuple:
        args = typing.get_args(tp)
        if len(args) == 2 and args[1] is Ellipsis:
            return dataclass_of(args[0])
    return None


def literals(tp: Any) -> tuple[Any, ...]:
    if typing.get_origin(tp) is Literal:
        return typing.get_args(tp)
    if typing.get_origin(tp) in (typing.Union, types.UnionType):
        out: tuple[Any, ...] = ()
        for a in typing.get_args(tp):
            out += literals(a)
        return out
    return ()


def kind_of(tp: Any) -> str:
    """A short name of the scalar kind of annotation ``tp``."""
    if typing.get_origin(tp) is Literal:
        return "choice"
    if typing.get_origin(tp) in (typing.Union, types.UnionType):
        return " | ".join(kind_of(a) for a in typing.get_args(tp))
    if typing.get_origin(tp) is tuple:
        return f"list[{kind_of(typing.get_args(tp)[0])}]"
    return {float: "float", int: "int", bool: "bool", str: "str", dt.date: "date"}.get(
        tp, getattr(tp, "__name__", str(tp))
    )


def default_of(f: dataclasses.Field[Any]) -> Any:
    if f.default is not dataclasses.MISSING:
        return f.default
    if f.default_factory is not dataclasses.MISSING:
        return f.default_factory()
    return dataclasses.MISSING


def describe_keys(cls: type | None = None, prefix: str = "") -> list[KeyInfo]:
    """Every scenario key with its kind, default, allowed values, unit and meaning.

    Array-of-tables keys are listed as ``pv[].kwp``. ``cls`` defaults to the whole
    :class:`~voltsense.scenario.config.Scenario`.
    """
    if cls is None:
        from voltsense.scenario.config import Scenario

        cls = Scenario
    out: list[KeyInfo] = []
    for f, tp in fields_of(cls):
        key = f"{prefix}{f.name}"
        sub = dataclass_of(tp)
        item = aot_item(tp)
        if sub is not None:
            out.extend(describe_keys(sub, key + "."))
            continue
        if item is not None:
            out.extend(describe_keys(item, key + "[]."))
            continue
        default = default_of(f)
        meta = f.metadata
        allowed = literals(tp)
        if meta.get("lo") is not None or meta.get("hi") is not None:
            allowed = (*allowed, range_text(meta))
        out.append(
            KeyInfo(
                key=key,
                kind=kind_of(tp),
                default=None if default is dataclasses.MISSING else plain_value(default),
                required=default is dataclasses.MISSING,
                allowed=allowed,
                unit=meta.get("unit", ""),
                doc=meta.get("doc", ""),
            )
        )
    return out


def range_text(meta: Mapping[str, Any]) -> str:
    lo, hi = meta.get("lo"), meta.get("hi")
    left = "(" if meta.get("lo_open") else "["
    right = ")" if meta.get("hi_open") else "]"
    if lo is not None and hi is not None:
        return f"{left}{lo:g}, {hi:g}{right}"
    if lo is not None:
        return f"{'>' if meta.get('lo_open') else '>='} {lo:g}"
    return f"{'<' if meta.get('hi_open') else '<='} {hi:g}"


def plain_value(v: Any) -> Any:
    if dataclasses.is_dataclass(v) and not isinstance(v, type):
        return to_plain(v)
    if isinstance(v, tuple | list):
        return [plain_value(x) for x in v]
    return v


def to_plain(obj: Any) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for f, _ in fields_of(type(obj)):
        out[f.name] = plain_value(getattr(obj, f.name))
    return out


MISSING = object()


def _describe_value(value: Any) -> str:
    return repr(value) if not isinstance(value, dict) else "a table"


def _check_range(key: str, value: float, meta: Mapping[str, Any], problems: list[str]) -> None:
    lo, hi = meta.get("lo"), meta.get("hi")
    if isinstance(value, float) and math.isnan(value):
        problems.append(f"{key}: NaN is not allowed; allowed: {range_text(meta)}")
        return
    bad = (lo is not None and (value <= lo if meta.get("lo_open") else value < lo)) or (
        hi is not None and (value >= hi if meta.get("hi_open") else value > hi)
    )
    if bad:
        problems.append(f"{key}: {value!r} is out of range; allowed: {range_text(meta)}")


def coerce_scalar(
    key: str, value: Any, tp: Any, meta: Mapping[str, Any], problems: list[str]
) -> Any:
    """Check one value against annotation ``tp``; return it converted, or MISSING."""
    origin = typing.get_origin(tp)
    if origin is Literal:
        choices = typing.get_args(tp)
        if value in choices and type(value) is type(choices[0]):
            return value
        problems.append(
            f"{key}: {_describe_value(value)} is not allowed; allowed: "
            + ", ".join(repr(c) for c in choices)
        )
        return MISSING
    if origin in (typing.Union, types.UnionType):
        args = typing.get_args(tp)
        literal_choices = literals(tp)
        if isinstance(value, str):
            lit = next(a for a in args if typing.get_origin(a) is Literal)
            return coerce_scalar(key, value, lit, meta, problems)
        num = next((a for a in args if a in (float, int)), None)
        if num is not None and isinstance(value, int | float) and not isinstance(value, bool):
            return coerce_scalar(key, value, num, meta, problems)
        problems.append(
            f"{key}: {_describe_value(value)} is not allowed; allowed: a number "
            f"{range_text(meta)} or " + ", ".join(repr(c) for c in literal_choices)
        )
        return MISSING
    if origin is tuple:
        item_tp = typing.get_args(tp)[0]
        if not isinstance(value, list | tuple):
            problems.append(
                f"{key}: expected a list of {kind_of(item_tp)}, got {_describe_value(value)}"
            )
            return MISSING
        out = []
        ok = True
        for i, v in enumerate(value):
            c = coerce_scalar(f"{key}[{i}]", v, item_tp, meta, problems)
            ok = ok and c is not MISSING
            out.append(c)
        return tuple(out) if ok else MISSING
    if tp is bool:
        if isinstance(value, bool):
            return value
        problems.append(f"{key}: expected true or false, got {_describe_value(value)}")
        return MISSING
    if tp is float:
        if isinstance(value, int | float) and not isinstance(value, bool):
            v = float(value)
            if math.isinf(v):
                problems.append(f"{key}: infinity is not allowed")
                return MISSING
            _check_range(key, v, meta, problems)
            return v
        problems.append(f"{key}: expected a number, got {_describe_value(value)}")
        return MISSING
    if tp is int:
        if isinstance(value, int) and not isinstance(value, bool):
            _check_range(key, value, meta, problems)
            return value
        if isinstance(value, float) and value.is_integer():
            _check_range(key, value, meta, problems)
            return int(value)
        problems.append(f"{key}: expected a whole number, got {_describe_value(value)}")
        return MISSING
    if tp is str:
        if isinstance(value, str):
            return value
        problems.append(f"{key}: expected a string, got {_describe_value(value)}")
        return MISSING
    if tp is dt.date:
        if isinstance(value, dt.datetime):
            problems.append(f"{key}: expected a date (YYYY-MM-DD), got a date-time {value!r}")
            return MISSING
        if isinstance(value, dt.date):
            return value
        if isinstance(value, str):
            try:
                return dt.date.fromisoformat(value)
            except ValueError:
                pass
        problems.append(f"{key}: expected a date YYYY-MM-DD, got {_describe_value(value)}")
        return MISSING
    raise TypeError(f"unsupported annotation {tp!r} for {key}")  # pragma: no cover


def neutral_value(tp: Any) -> Any:
    """A stand-in of the right type for a key whose value is invalid or missing."""
    choices = literals(tp)
    if choices:
        return choices[0]
    origin = typing.get_origin(tp)
    if origin is tuple:
        return ()
    return {float: math.nan, int: 0, bool: False, str: "", dt.date: dt.date(2000, 1, 1)}[tp]


def parse_table(cls: type, data: Any, prefix: str, problems: list[str], invalid: set[str]) -> Any:
    """Build dataclass ``cls`` from table ``data``, recording every problem.

    The result is always an instance: a key whose value is missing or invalid gets its
    default or a neutral stand-in, and its path goes into ``invalid``, so that the
    cross-key checks can run on everything else and skip what mentions a broken key.
    """
    where = prefix.rstrip(".") or "scenario"
    if not isinstance(data, Mapping):
        problems.append(f"{where}: expected a table, got {_describe_value(data)}")
        invalid.add(where)
        data = {}
    known = {f.name: (f, tp) for f, tp in fields_of(cls)}
    for name in data:
        if name not in known:
            table = f"[{where}]" if prefix else "the top level"
            problems.append(f"{prefix}{name}: unknown key; allowed in {table}: " + ", ".join(known))
    values: dict[str, Any] = {}
    for name, (f, tp) in known.items():
        key = f"{prefix}{name}"
        sub = dataclass_of(tp)
        item = aot_item(tp)
        default = default_of(f)
        raw = data.get(name, MISSING)
        if sub is not None:
            if raw is MISSING:
                raw = {}
            if isinstance(raw, Mapping) and default is not dataclasses.MISSING:
                raw = {**to_plain(default), **raw}
            values[name] = parse_table(sub, raw, key + ".", problems, invalid)
            continue
        if item is not None:
            if raw is MISSING:
                values[name] = default
            elif not isinstance(raw, list | tuple):
                problems.append(
                    f"{key}: expected an array of tables [[{key}]], got {_describe_value(raw)}"
                )
                invalid.add(key)
                values[name] = ()
            else:
                values[name] = tuple(
                    parse_table(item, t, f"{key}[{i}].", problems, invalid)
                    for i, t in enumerate(raw)
                )
            continue
        before = len(problems)
        if raw is MISSING:
            if default is dataclasses.MISSING:
                choices = literals(tp)
                allowed = ", allowed: " + ", ".join(repr(c) for c in choices) if choices else ""
                problems.append(f"{key}: missing required key ({kind_of(tp)}{allowed})")
                v: Any = MISSING
            else:
                v = default
        else:
            v = coerce_scalar(key, raw, tp, f.metadata, problems)
        if v is MISSING or len(problems) > before:
            invalid.add(key)
            if v is MISSING:
                v = default if default is not dataclasses.MISSING else neutral_value(tp)
        values[name] = v
    return cls(**values)
