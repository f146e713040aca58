"""YAML loading that remembers where every value came from (file, line, column)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import yaml

from xrtk.errors import ConfigError

PathKey = tuple  # tuple of str (mapping keys) and int (list indices)


@dataclass(frozen=True)
class Location:
    """A place in a file: 1-based line and column (or a description such as ``--set``)."""

    file: str
    line: int = 0
    column: int = 0

    def __str__(self) -> str:
        return f"{self.file}:{self.line}:{self.column}" if self.line else self.file


def dotted(path: PathKey) -> str:
    """``("control", 0, "backend")`` -> ``control[0].backend``."""
    out = ""
    for p in path:
        out += f"[{p}]" if isinstance(p, int) else (f".{p}" if out else str(p))
    return out or "(top level)"


class LocatedData:
    """Plain Python data from YAML plus the location of every node, keyed by path tuple."""

    def __init__(self, data: Any, locations: dict[PathKey, Location], file: str):
        self.data = data
        self.locations = locations
        self.file = file

    def locate(self, path: PathKey) -> Location:
        """The location of ``path``, or of its closest ancestor that has one (for a missing key)."""
        p = tuple(path)
        while p:
            if p in self.locations:
                return self.locations[p]
            p = p[:-1]
        return self.locations.get((), Location(self.file, 1, 1))

    def key_location(self, path: PathKey) -> Location:
        """Location of the key of a mapping entry (where a user looks for an unknown field)."""
        return self.locations.get(("__key__",) + tuple(path), self.locate(path))


def _mark(file: str, node: yaml.Node) -> Location:
    return Location(file, node.start_mark.line + 1, node.start_mark.column + 1)


def _yaml_problem(exc: yaml.YAMLError) -> str:
    """PyYAML's error as one phrase: ``expected ',' or ']', but got '<stream end>' at column 10``."""
    problem = getattr(exc, "problem", None)
    mark = getattr(exc, "problem_mark", None)
    if not problem:
        return str(exc).splitlines()[0] if str(exc) else type(exc).__name__
    return f"{problem} at column {mark.column + 1}" if mark is not None else problem


def load_yaml(text: str, file: str) -> LocatedData:
    """Parse YAML text; raise ConfigError with file:line:col on syntax errors or duplicate keys."""
    try:
        node = yaml.compose(text, Loader=yaml.SafeLoader)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f"{file}:{mark.line + 1}:{mark.column + 1}" if mark else file
        problem = getattr(exc, "problem", None) or str(exc)
        raise ConfigError(f"{where} (top level): YAML syntax error: {problem}") from None
    locations: dict[PathKey, Location] = {}
    errors: list[str] = []

    def build(n: yaml.Node, path: PathKey) -> Any:
        locations[path] = _mark(file, n)
        if isinstance(n, yaml.MappingNode):
            out: dict[Any, Any] = {}
            for k, v in n.value:
                key = yaml.SafeLoader("").construct_object(k) if isinstance(k, yaml.ScalarNode) else None
                if not isinstance(key, (str, int)):
                    errors.append(f"{_mark(file, k)} {dotted(path)}: mapping keys must be plain names")
                    continue
                key = str(key)
                if key in out:
                    errors.append(f"{_mark(file, k)} {dotted(path + (key,))}: duplicate key {key!r}")
                    continue
                locations[("__key__",) + path + (key,)] = _mark(file, k)
                out[key] = build(v, path + (key,))
            return out
        if isinstance(n, yaml.SequenceNode):
            return [build(v, path + (i,)) for i, v in enumerate(n.value)]
        loader = yaml.SafeLoader("")
        return loader.construct_object(n)

    data = build(node, ()) if node is not None else {}
    if errors:
        raise ConfigError(errors)
    return LocatedData(data, locations, file)


def apply_override(located: LocatedData, assignment: str) -> None:
    """Apply ``--set a.b[0].c=value`` (value parsed as YAML) to the data, in place."""
    lhs, parts, value = _parse_override(assignment)
    loc = Location(f"--set {lhs}")
    node = _parent(located, parts, assignment, loc)
    if not _has_slot(node, parts[-1]):
        raise ConfigError(f"--set {assignment}: {dotted(tuple(parts))} does not exist")
    node[parts[-1]] = value
    prefix = tuple(parts)
    key_prefix = ("__key__",) + prefix
    for k in [
        k
        for k in located.locations
        if k[: len(prefix)] == prefix or (k[: len(key_prefix)] == key_prefix and k != key_prefix)
    ]:
        del located.locations[k]  # the file's locations inside the replaced value
    located.locations[prefix] = loc
    located.locations.setdefault(key_prefix, loc)


def _parse_override(assignment: str) -> tuple[str, list[str | int], Any]:
    """``a.b[0].c=1`` -> (``a.b[0].c``, ``["a", "b", 0, "c"]``, ``1``)."""
    if "=" not in assignment:
        raise ConfigError(f"--set {assignment}: expected PATH=VALUE, e.g. --set rate_hz=60")
    lhs, rhs = assignment.split("=", 1)
    parts: list[str | int] = [
        int(chunk) if chunk.lstrip("-").isdigit() else chunk
        for chunk in lhs.replace("[", ".").replace("]", "").split(".")
        if chunk != ""
    ]
    if not parts:
        raise ConfigError(f"--set {assignment}: empty path")
    try:
        value = yaml.safe_load(rhs) if rhs.strip() else ""
    except yaml.YAMLError as exc:
        raise ConfigError(f"--set {assignment}: value is not valid YAML: {_yaml_problem(exc)}") from None
    return lhs, parts, value


def _has_slot(node: Any, key: str | int) -> bool:
    """A mapping takes any name; a list only an index it has (``-1`` is its last)."""
    if isinstance(node, dict):
        return isinstance(key, str)
    return isinstance(node, list) and isinstance(key, int) and -len(node) <= key < len(node)


def _parent(located: LocatedData, parts: list[str | int], assignment: str, loc: Location) -> Any:
    """The container that holds ``parts[-1]``; missing mappings on the way are made (located at ``loc``)."""
    node: Any = located.data
    for i, p in enumerate(parts[:-1]):
        if isinstance(node, dict) and isinstance(p, str) and node.get(p) is None:
            node[p] = [] if isinstance(parts[i + 1], int) else {}
            created = tuple(parts[: i + 1])  # a section the file does not have: errors in it point at --set
            located.locations[created] = located.locations[("__key__",) + created] = loc
        if not _has_slot(node, p):
            raise ConfigError(f"--set {assignment}: {dotted(tuple(parts[: i + 1]))} does not exist")
        node = node[p]
    return node
