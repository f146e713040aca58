"""Settings models: plain dataclasses, validated from YAML with precise error locations.

A plugin's settings class is a dataclass; its type hints are the schema and its defaults the
documented defaults. Supported field types: bool, int, float, str, ``Literal[...]``, ``X | None``,
``list[X]``, ``tuple[X, ...]``, fixed ``tuple[X, Y]``, ``dict[str, X]``, nested dataclasses, ``Any``
and *parsed types*: a class with a ``parse(value)`` classmethod that raises ``ValueError`` with a
message (``xrtk.buttons.Button``), written back as ``str(value)``. Declare a field with
``setting(default, "doc", min=..., max=...)``. A ``__post_init__`` that raises ``ValueError``
reports its message at the section's location.
"""

from __future__ import annotations

import copy
import dataclasses
import functools
import types
import typing
from typing import Any, Literal, Union

from xrtk.errors import ConfigError
from xrtk.yamlpos import LocatedData, PathKey, dotted

_MISSING = dataclasses.MISSING


class _Issues:
    def __init__(self, located: LocatedData):
        self.located = located
        self.items: list[str] = []

    def add(self, path: PathKey, message: str, key: bool = False) -> None:
        loc = self.located.key_location(path) if key else self.located.locate(path)
        self.items.append(f"{loc} {dotted(path)}: {message}")


def _type_name(tp: Any) -> str:
    origin = typing.get_origin(tp)
    if tp is type(None):
        return "null"
    if origin is Literal:
        return "one of " + ", ".join(repr(a) for a in typing.get_args(tp))
    if origin in (Union, types.UnionType):
        return " or ".join(_type_name(a) for a in typing.get_args(tp))
    if origin in (list, tuple):
        return "a list"
    if origin is dict:
        return "a mapping"
    if getattr(tp, "type_name", None):
        return str(tp.type_name)
    if dataclasses.is_dataclass(tp):
        return "a mapping"
    return {bool: "true or false", int: "an integer", float: "a number", str: "a string"}.get(
        tp, getattr(tp, "__name__", str(tp))
    )


def setting(
    default: Any = _MISSING,
    doc: str = "",
    *,
    min: float | None = None,
    max: float | None = None,
    factory: Any = _MISSING,
) -> Any:
    """A settings field: ``setting(0.1, "hold when older (s)", min=0)`` for
    ``field(default=0.1, metadata={"doc": ..., "min": 0})``. Mutable defaults (lists, dicts) are
    copied per instance; ``factory`` gives a default factory explicitly."""
    meta: dict[str, Any] = {"doc": doc}
    if min is not None:
        meta["min"] = min
    if max is not None:
        meta["max"] = max
    if factory is not _MISSING:
        return dataclasses.field(default_factory=factory, metadata=meta)
    if isinstance(default, (list, dict, set)):
        return dataclasses.field(default_factory=functools.partial(copy.copy, default), metadata=meta)
    return dataclasses.field(default=default, metadata=meta)


def _hints(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls, include_extras=False)


REQUIRED = "(required)"


def _nested(tp: Any) -> tuple[str, Any] | None:
    """(suffix, dataclass) when a field holds settings of its own: ``X``, ``X | None`` -> "",
    ``list[X]`` -> "[]", ``dict[str, X]`` -> ".<name>"."""
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if callable(getattr(tp, "parse", None)):  # a parsed type (Button) is one value, not a section
        return None
    if dataclasses.is_dataclass(tp):
        return "", tp
    if origin in (Union, types.UnionType):
        inner = [a for a in args if a is not type(None)]
        return _nested(inner[0]) if len(inner) == 1 else None
    if origin is list and args and dataclasses.is_dataclass(args[0]):
        return "[]", args[0]
    if origin is dict and len(args) == 2 and dataclasses.is_dataclass(args[1]):
        return ".<name>", args[1]
    return None


def field_docs(cls: type, prefix: str = "") -> list[tuple[str, str, Any, str]]:
    """(dotted name, type, default, doc) of every field of a settings class and, after a field that
    holds nested settings (a dataclass, a list or a mapping of them), of theirs (``arms.<name>.scale``)."""
    out = []
    hints = _hints(cls)
    for f in dataclasses.fields(cls):
        if f.name.startswith("_"):
            continue
        if f.default is not _MISSING:
            default = f.default
        elif f.default_factory is not _MISSING:
            default = f.default_factory()
        else:
            default = REQUIRED
        out.append((prefix + f.name, _type_name(hints[f.name]), default, f.metadata.get("doc", "")))
        nested = _nested(hints[f.name])
        if nested is not None:
            out.extend(field_docs(nested[1], f"{prefix}{f.name}{nested[0]}."))
    return out


def yaml_value(value: Any) -> str:
    """A settings value the way it is written in a pipeline: ``true``, ``null``, ``[0.1, 0.2]``, ``{}``."""
    import yaml

    if value is REQUIRED:
        return REQUIRED

    def plain(v: Any) -> Any:
        if callable(getattr(type(v), "parse", None)):  # a parsed type (Button) is written as it is spelled
            return str(v)
        if dataclasses.is_dataclass(v) and not isinstance(v, type):
            return plain(dataclasses.asdict(v))
        if isinstance(v, (list, tuple)):
            return [plain(x) for x in v]
        if isinstance(v, dict):
            return {str(k): plain(x) for k, x in v.items()}
        return v

    text = yaml.safe_dump(plain(value), default_flow_style=True, width=10**6, sort_keys=False)
    return text.removesuffix("\n").removesuffix("\n...").strip()


def _convert(tp: Any, value: Any, path: PathKey, issues: _Issues) -> Any:
    """``value`` as field type ``tp`` (an issue at ``path`` when it is not one)."""
    origin = typing.get_origin(tp)
    parse = getattr(tp, "parse", None)
    if tp is Any:
        return value
    if origin in (Union, types.UnionType):
        return _convert_union(tp, value, path, issues)
    if origin is Literal:
        choices = typing.get_args(tp)
        if value not in choices:
            issues.add(path, f"{value!r} is not allowed; choose one of: {', '.join(str(c) for c in choices)}")
        return value
    if isinstance(tp, type) and callable(parse):  # e.g. Button: one spelling, parsed
        try:
            return parse(value)
        except ValueError as exc:
            issues.add(path, str(exc))
            return None
    if isinstance(tp, type) and dataclasses.is_dataclass(tp):
        return build_settings(tp, value, path, issues)
    if origin in (list, tuple) or tp is list:
        return _convert_sequence(tp, value, path, issues)
    if origin is dict or tp is dict:
        return _convert_mapping(tp, value, path, issues)
    return _convert_scalar(tp, value, path, issues)


def _convert_union(tp: Any, value: Any, path: PathKey, issues: _Issues) -> Any:
    """``X | None`` and ``X | Y``: the first alternative that converts without issues."""
    args = typing.get_args(tp)
    if value is None and type(None) in args:
        return None
    non_none = [a for a in args if a is not type(None)]
    if len(non_none) == 1:
        return _convert(non_none[0], value, path, issues)
    for a in non_none:
        trial = _Issues(issues.located)
        out = _convert(a, value, path, trial)
        if not trial.items:
            return out
    issues.add(path, f"expected {_type_name(tp)}, got {value!r}")
    return None


def _convert_sequence(tp: Any, value: Any, path: PathKey, issues: _Issues) -> Any:
    """``list[X]``, ``tuple[X, ...]`` and fixed ``tuple[X, Y]``, all written as YAML lists."""
    origin = typing.get_origin(tp) or tp
    args = typing.get_args(tp)
    if not isinstance(value, list):
        issues.add(path, f"expected a list, got {value!r}")
        return [] if origin is list else ()
    if origin is list or (len(args) == 2 and args[1] is Ellipsis):
        items = [_convert(args[0] if args else Any, v, path + (i,), issues) for i, v in enumerate(value)]
        return items if origin is list else tuple(items)
    if len(value) != len(args):
        issues.add(path, f"expected a list of {len(args)} items, got {len(value)}")
        return tuple(value)
    return tuple(_convert(a, v, path + (i,), issues) for i, (a, v) in enumerate(zip(args, value)))


def _convert_mapping(tp: Any, value: Any, path: PathKey, issues: _Issues) -> Any:
    if not isinstance(value, dict):
        issues.add(path, f"expected a mapping, got {value!r}")
        return {}
    _, vt = typing.get_args(tp) or (str, Any)
    return {k: _convert(vt, v, path + (k,), issues) for k, v in value.items()}


#: the scalar field types and what a value of each must be (a YAML bool is not a number)
_SCALARS: dict[Any, Any] = {
    bool: lambda v: isinstance(v, bool),
    int: lambda v: isinstance(v, int) and not isinstance(v, bool),
    float: lambda v: isinstance(v, (int, float)) and not isinstance(v, bool),
    str: lambda v: isinstance(v, str),
}


def _convert_scalar(tp: Any, value: Any, path: PathKey, issues: _Issues) -> Any:
    valid = _SCALARS.get(tp)
    if valid is None:
        return value
    if not valid(value):
        issues.add(path, f"expected {_type_name(tp)}, got {value!r}")
        return value
    return float(value) if tp is float else value


def build_settings(cls: type, data: Any, path: PathKey, issues: _Issues, ignore: tuple[str, ...] = ()) -> Any:
    """Validate ``data`` (a mapping) against dataclass ``cls``; collect issues; return an instance or None."""
    if data is None:
        data = {}
    if not isinstance(data, dict):
        issues.add(path, f"expected a mapping of settings, got {data!r}")
        return None
    hints = _hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    before = len(issues.items)
    for key in data:
        if key not in fields and key not in ignore:
            choices = ", ".join(sorted(n for n in fields if not n.startswith("_")))
            issues.add(path + (key,), f"unknown field {key!r}; choose one of: {choices}", key=True)
    kwargs = {}
    for name, f in fields.items():
        if name in data:
            v = _convert(hints[name], data[name], path + (name,), issues)
            lo, hi = f.metadata.get("min"), f.metadata.get("max")
            if isinstance(v, (int, float)) and not isinstance(v, bool):
                if lo is not None and v < lo:
                    issues.add(path + (name,), f"must be >= {lo}, got {v}")
                if hi is not None and v > hi:
                    issues.add(path + (name,), f"must be <= {hi}, got {v}")
            kwargs[name] = v
        elif f.default is _MISSING and f.default_factory is _MISSING:
            issues.add(path + (name,), f"field required ({_type_name(hints[name])})")
    if len(issues.items) > before:
        return None
    try:
        return cls(**kwargs)
    except (ValueError, TypeError, KeyError) as exc:
        msg = str(exc).strip("'\"")
        name, sep, rest = msg.partition(": ")
        if sep and name in data:  # "field: message" points at that field
            issues.add(path + (name,), rest)
        else:
            issues.add(path, msg)
        return None


def validate(
    cls: type, located: LocatedData, path: PathKey = (), data: Any = None, ignore: tuple[str, ...] = ()
) -> Any:
    """Build settings ``cls`` from the data at ``path`` of ``located``; raise ConfigError listing every issue."""
    issues = _Issues(located)
    if data is None:
        data = located.data
        for p in path:
            data = data[p]
    out = build_settings(cls, data, path, issues, ignore)
    if issues.items:
        raise ConfigError(issues.items)
    return out


def from_dict(cls: type, data: dict | None = None, file: str = "<settings>") -> Any:
    """Settings from a plain dict (tests, Python use); errors carry ``file`` but no line."""
    return validate(cls, LocatedData(data or {}, {}, file), (), data or {})
