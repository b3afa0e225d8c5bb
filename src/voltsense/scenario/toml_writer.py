"""Write a scenario as TOML: every key with its value, units and meanings as comments."""

from __future__ import annotations

import dataclasses
import datetime as dt
import json
import math
import types
import typing
from typing import Any

from voltsense.scenario.schema import aot_item, dataclass_of, fields_of, literals, plain_value

__all__ = ["write_toml"]


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, dt.date):
        return v.isoformat()
    if isinstance(v, str):
        return json.dumps(v, ensure_ascii=False)
    if isinstance(v, list | tuple):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {v!r} as TOML")  # pragma: no cover


def _bare_key(k: str) -> str:
    return k if k.replace("_", "").replace("-", "").isalnum() and k.isascii() else json.dumps(k)


def _comment(f: dataclasses.Field[Any], tp: Any) -> str:
    meta = f.metadata
    bits = []
    if meta.get("unit"):
        bits.append(f"[{meta['unit']}]")
    if meta.get("doc"):
        bits.append(meta["doc"])
    choices = literals(tp)
    if choices:
        number = "a number | " if typing.get_origin(tp) in (typing.Union, types.UnionType) else ""
        bits.append("(" + number + " | ".join(repr(c) for c in choices) + ")")
    return " ".join(bits)


def _follows_tuned_default(f: dataclasses.Field[Any], value: Any) -> bool:
    """A key marked ``tuned`` whose value is still the software's tuned default."""
    return (
        bool(f.metadata.get("tuned"))
        and f.default is not dataclasses.MISSING
        and (plain_value(value) == plain_value(f.default))
    )


def _write_table(
    obj: Any, header: str, lines: list[str], *, comments: bool, aot: bool, follow_tuned: bool
) -> None:
    scalars: list[tuple[str, str, str]] = []
    tables: list[tuple[str, Any, bool]] = []
    for f, tp in fields_of(type(obj)):
        value = getattr(obj, f.name)
        if dataclass_of(tp) is not None:
            tables.append((f.name, value, False))
        elif aot_item(tp) is not None:
            tables.append((f.name, value, True))
        else:
            key = _bare_key(f.name)
            comment = _comment(f, tp) if comments else ""
            if follow_tuned and _follows_tuned_default(f, value):
                # left to the software's tuned default (voltsense.estimation.defaults)
                key = f"# {key}"
                comment = f"{comment} [tuned default: uncomment to pin]".lstrip()
            scalars.append((key, _toml_value(plain_value(value)), comment))
    if header:
        doc = (type(obj).__doc__ or "").strip().splitlines()[0] if comments else ""
        doc = doc.replace("``", "")
        lines.append("")
        if doc:
            lines.append(f"# {doc}")
        lines.append(f"[[{header}]]" if aot else f"[{header}]")
    width = max((len(k) + len(v) + 3 for k, v, _ in scalars), default=0)
    for k, v, c in scalars:
        text = f"{k} = {v}"
        lines.append(f"{text:<{width}}  # {c}" if c else text)
    for name, value, is_aot in tables:
        sub_header = f"{header}.{name}" if header else name
        if is_aot:
            if not value and comments:
                lines.append("")
                lines.append(f"# [[{sub_header}]]: none")
            for item in value:
                _write_table(
                    item, sub_header, lines, comments=comments, aot=True, follow_tuned=follow_tuned
                )
        else:
            _write_table(
                value, sub_header, lines, comments=comments, aot=False, follow_tuned=follow_tuned
            )


def write_toml(s: Any, *, comments: bool = True, follow_tuned: bool = False) -> str:
    """The scenario ``s`` as TOML text (every key; units and meanings as comments).

    With ``follow_tuned``, a key whose default was tuned (``_key(..., tuned=True)``: the
    estimator's and the probing defaults) and whose value is that default is written
    commented out: the file then follows the software's default, and a release that
    re-tunes it reaches the file (docs/your-grid.md).
    """
    lines: list[str] = []
    if comments:
        lines.append(f"# voltsense scenario {s.name!r}: every key with its value")
    _write_table(s, "", lines, comments=comments, aot=False, follow_tuned=follow_tuned)
    return "\n".join(lines).lstrip("\n") + "\n"
