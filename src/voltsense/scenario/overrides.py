"""``--set KEY=VALUE`` overrides: address a key, coerce the text to the key's type."""

from __future__ import annotations

import tomllib
import typing
from collections.abc import Mapping
from typing import Any

from voltsense.scenario.schema import aot_item, dataclass_of, fields_of

__all__ = ["apply_override", "deepcopy_plain"]


def deepcopy_plain(x: Any) -> Any:
    if isinstance(x, Mapping):
        return {k: deepcopy_plain(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [deepcopy_plain(v) for v in x]
    return x


def _parse_literal(text: str) -> Any:
    """A TOML literal (number, bool, date, string, array), else the text itself."""
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


def _coerce_override(text: str, tp: Any) -> Any:
    """Turn the text of ``KEY=VALUE`` into the value the key's annotation expects."""
    stripped = text.strip()
    if tp is str:
        v = _parse_literal(stripped)
        return v if isinstance(v, str) else stripped
    if typing.get_origin(tp) is tuple:
        v = _parse_literal(stripped)
        if isinstance(v, list):
            return v
        if stripped == "":
            return []
        item_tp = typing.get_args(tp)[0]
        parts = [p.strip() for p in stripped.split(",")]
        return parts if item_tp is str else [_parse_literal(p) for p in parts]
    if tp is bool:
        low = stripped.lower()
        if low in ("true", "yes", "on", "1"):
            return True
        if low in ("false", "no", "off", "0"):
            return False
        return stripped
    v = _parse_literal(stripped)
    return v


def apply_override(raw: dict[str, Any], item: str, problems: list[str], *, root: type) -> None:
    """Apply one ``KEY=VALUE`` to the raw scenario mapping ``raw`` (in place).

    ``root`` is the settings dataclass of the whole document. Problems (malformed item,
    unknown key with the allowed ones, unknown array item) are appended to ``problems``;
    the value itself is checked later, with everything else, by the validator.
    """
    if "=" not in item:
        problems.append(f"--set {item!r}: expected KEY=VALUE, for example weather.sky=cloudy")
        return
    key, _, text = item.partition("=")
    key = key.strip()
    parts = key.split(".")
    if not key or any(not p for p in parts):
        problems.append(f"--set {item!r}: malformed key {key!r}")
        return
    cls: type = root
    node: dict[str, Any] = raw
    path = ""
    i = 0
    while i < len(parts):
        name = parts[i]
        known = {f.name: (f, tp) for f, tp in fields_of(cls)}
        if name not in known:
            problems.append(
                f"--set {key}: unknown key {path + name!r}; allowed in "
                f"{'[' + path.rstrip('.') + ']' if path else 'the top level'}: " + ", ".join(known)
            )
            return
        _, tp = known[name]
        sub = dataclass_of(tp)
        aot = aot_item(tp)
        last = i == len(parts) - 1
        if sub is not None:
            if last:
                problems.append(
                    f"--set {key}: {key!r} is a table; set one of its keys: "
                    + ", ".join(g.name for g, _ in fields_of(sub))
                )
                return
            child = node.get(name)
            if not isinstance(child, dict):
                child = {}
                node[name] = child
            node, cls, path = child, sub, f"{path}{name}."
            i += 1
            continue
        if aot is not None:
            items = node.get(name)
            if not isinstance(items, list):
                items = []
            if last or i + 2 > len(parts) - 1:
                names = [t.get("name") for t in items if isinstance(t, dict)]
                problems.append(
                    f"--set {key}: address an item and a key, for example "
                    f"{path}{name}.<name|index>.<key>; items: "
                    + (", ".join(repr(n) for n in names) or "none")
                )
                return
            sel = parts[i + 1]
            target = None
            width = 1
            # a name may hold dots (SimBench's 'LV1.101 SGen 1'): the longest match wins
            for w in range(len(parts) - 1 - (i + 1), 0, -1):
                candidate = ".".join(parts[i + 1 : i + 1 + w])
                for j, t in enumerate(items):
                    if isinstance(t, dict) and (t.get("name") == candidate or str(j) == candidate):
                        target, sel, width = t, candidate, w
                        break
                if target is not None:
                    break
            if target is None:
                names = [t.get("name") for t in items if isinstance(t, dict)]
                problems.append(
                    f"--set {key}: no item {sel!r} in {path}{name}; items: "
                    + (", ".join(repr(n) for n in names) or "none")
                    + " (by name or index); --set cannot add items"
                )
                return
            node, cls, path = target, aot, f"{path}{name}.{sel}."
            i += 1 + width
            continue
        if not last:
            problems.append(f"--set {key}: {path + name!r} is not a table")
            return
        node[name] = _coerce_override(text, tp)
        return
