"""Typed, validated config sections: dataclasses built from plain YAML data.

Each config section is a frozen dataclass whose fields carry their type, bounds and unit
(``spec``). ``build`` turns a mapping into that dataclass, refusing unknown keys (with a
close-match suggestion), wrong types and out-of-range values, and then runs the section's
own ``check()`` for constraints between fields. Every refusal names the key path.
"""

from __future__ import annotations

import dataclasses
import difflib
import math
import types
import typing
from typing import Any, Literal, TypeVar, get_args, get_origin, get_type_hints

T = TypeVar("T")


class Invalid(ValueError):
    """Raised by a section's ``check()``: ``key`` is relative to that section."""

    def __init__(self, key: str, reason: str) -> None:
        super().__init__(reason)
        self.key = key
        self.reason = reason


class BuildError(ValueError):
    """A refusal with the full key path; the loader adds the file name."""

    def __init__(self, path: str, reason: str) -> None:
        super().__init__(f"{path}: {reason}" if path else reason)
        self.path = path
        self.reason = reason


def spec(
    default: Any = dataclasses.MISSING,
    *,
    ge: float | None = None,
    gt: float | None = None,
    le: float | None = None,
    lt: float | None = None,
    unit: str = "",
    doc: str = "",
) -> Any:
    """A dataclass field with bounds and a unit, checked by ``build``."""
    meta = {"ge": ge, "gt": gt, "le": le, "lt": lt, "unit": unit, "doc": doc}
    if isinstance(default, (list, dict, set)):
        raise TypeError("mutable defaults are not allowed in config sections")
    return dataclasses.field(default=default, metadata=meta)


def _join(path: str, key: str | int) -> str:
    if isinstance(key, int):
        return f"{path}[{key}]"
    return f"{path}.{key}" if path else key


def _check_bounds(value: float, meta: typing.Mapping[str, Any], path: str) -> None:
    unit = f" {meta['unit']}" if meta.get("unit") else ""
    if meta.get("gt") is not None and not value > meta["gt"]:
        raise BuildError(path, f"must be > {meta['gt']}{unit}, got {value}")
    if meta.get("ge") is not None and not value >= meta["ge"]:
        raise BuildError(path, f"must be >= {meta['ge']}{unit}, got {value}")
    if meta.get("lt") is not None and not value < meta["lt"]:
        raise BuildError(path, f"must be < {meta['lt']}{unit}, got {value}")
    if meta.get("le") is not None and not value <= meta["le"]:
        raise BuildError(path, f"must be <= {meta['le']}{unit}, got {value}")


def convert(tp: Any, value: Any, path: str, meta: typing.Mapping[str, Any]) -> Any:
    origin = get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        options = get_args(tp)
        if value is None and type(None) in options:
            return None
        inner = [o for o in options if o is not type(None)]
        if len(inner) == 1:
            return convert(inner[0], value, path, meta)
        raise TypeError(f"unsupported config type {tp}")
    if origin is Literal:
        choices = get_args(tp)
        if value not in choices:
            hint = difflib.get_close_matches(str(value), [str(c) for c in choices], n=1)
            extra = f" (did you mean {hint[0]!r}?)" if hint else ""
            raise BuildError(path, f"must be one of {', '.join(map(str, choices))}, got {value!r}{extra}")
        return value
    if origin is tuple:
        args = get_args(tp)
        if not isinstance(value, (list, tuple)):
            raise BuildError(path, f"must be a list, got {type(value).__name__}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(convert(args[0], v, _join(path, i), meta) for i, v in enumerate(value))
        if len(value) != len(args):
            raise BuildError(path, f"must have {len(args)} items, got {len(value)}")
        return tuple(convert(a, v, _join(path, i), meta) for i, (a, v) in enumerate(zip(args, value)))
    if dataclasses.is_dataclass(tp):
        return build(tp, value, path)
    if tp is bool:
        if not isinstance(value, bool):
            raise BuildError(path, f"must be true or false, got {value!r}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise BuildError(path, f"must be an integer, got {value!r}")
        _check_bounds(value, meta, path)
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise BuildError(path, f"must be a number, got {value!r}")
        value = float(value)
        if not math.isfinite(value):
            raise BuildError(path, f"must be finite, got {value}")
        _check_bounds(value, meta, path)
        return value
    if tp is str:
        if not isinstance(value, str):
            raise BuildError(path, f"must be a string, got {value!r}")
        return value
    if tp is dict or origin is dict:
        if not isinstance(value, dict):
            raise BuildError(path, f"must be a mapping, got {type(value).__name__}")
        return dict(value)
    raise TypeError(f"unsupported config type {tp}")


def build(cls: type[T], data: Any, path: str = "") -> T:
    """Build the dataclass ``cls`` from ``data``, or raise BuildError naming the key path."""
    if data is None:
        data = {}
    if isinstance(data, cls):
        return data
    if not isinstance(data, dict):
        raise BuildError(path, f"must be a mapping, got {type(data).__name__}")
    hints = get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    for key in data:
        if key not in fields:
            hint = difflib.get_close_matches(str(key), list(fields), n=1)
            extra = (f" (did you mean {hint[0]!r}?)" if hint else f" (known: {', '.join(fields)})" if fields
                     else " (none are taken)")
            shown = str(key) if str(key).isprintable() and len(str(key)) <= 60 else repr(str(key)[:60])
            raise BuildError(_join(path, shown), f"unknown key{extra}")  # one line, whatever the key
    kwargs: dict[str, Any] = {}
    for name, f in fields.items():
        sub = _join(path, name)
        if name in data:
            kwargs[name] = convert(hints[name], data[name], sub, f.metadata)
        elif f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
            raise BuildError(sub, "missing required key")
    try:
        obj = cls(**kwargs)
        check = getattr(obj, "check", None)
        if check is not None:
            check()
    except Invalid as exc:
        raise BuildError(_join(path, exc.key), exc.reason) from None
    return obj


def to_dict(obj: Any) -> Any:
    """The plain-data form of a section (the inverse of ``build``), for reports and YAML."""
    if dataclasses.is_dataclass(obj):
        return {f.name: to_dict(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, tuple):
        return [to_dict(v) for v in obj]
    return obj
