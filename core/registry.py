"""Plugin discovery: entry points in the ``xrtk`` group, loaded forgivingly, checked for clashes.

Builtins and third-party plugins arrive the same way. A module that fails to import is listed as
``failed`` with its distribution and error, and everything else keeps working. Two plugins that
register one name for one kind is an error naming both distributions. ``XRTK_BLOCK_PLUGINS``
(comma-separated) or ``--block NAME`` blocks an entry point or a plugin name.
"""

from __future__ import annotations

import importlib.metadata as md
import importlib.util
import os
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Any

import pluggy
from xrtk import hookspecs
from xrtk.errors import PluginError, install_hint
from xrtk.hookspecs import KINDS, Benchmark, Command, Plugin

ENTRY_POINT_GROUP = "xrtk"
BLOCK_ENV = "XRTK_BLOCK_PLUGINS"


@dataclass
class PluginInfo:
    """One row of ``xrtk list-plugins``: a registered piece (or a module that failed or was blocked)."""

    name: str
    kind: str
    distribution: str
    version: str
    status: str  # active | failed | blocked
    summary: str = ""
    error: str = ""
    entry_point: str = ""
    missing: tuple[str, ...] = ()
    extra: str | None = None
    record: Plugin | None = field(default=None, repr=False)

    @property
    def install(self) -> str:
        """What installs the missing modules (see :func:`xrtk.errors.install_hint`)."""
        return install_hint(self.extra, self.distribution, self.record.distributions if self.record else ())

    @property
    def needs(self) -> str:
        """``needs serial: pip install pyserial`` for a plugin with missing modules, else ``""``."""
        return f"needs {', '.join(self.missing)}: {self.install}" if self.missing else ""

    def as_dict(self) -> dict[str, Any]:
        d = {k: getattr(self, k) for k in ("name", "kind", "distribution", "version", "status", "summary")}
        d["entry_point"] = self.entry_point
        if self.error:
            d["error"] = self.error
        if self.missing:
            d["missing"] = list(self.missing)
            d["install"] = self.install
        return d


def blocked_from_env() -> set[str]:
    return {s.strip() for s in os.environ.get(BLOCK_ENV, "").split(",") if s.strip()}


def _missing_modules(record: Plugin) -> tuple[str, ...]:
    out = []
    for mod in record.requires:
        try:
            if importlib.util.find_spec(mod) is None:
                out.append(mod)
        except (ImportError, ValueError):
            out.append(mod)
    return tuple(out)


class Registry:
    """All plugins found, by kind and name. Build one with :meth:`discover` (or empty for tests)."""

    def __init__(self, blocked: Iterable[str] = ()):
        self.pm = pluggy.PluginManager(hookspecs.PROJECT)
        self.pm.add_hookspecs(hookspecs)
        self.blocked = set(blocked)
        self.rows: list[PluginInfo] = []
        self._by_kind: dict[str, dict[str, PluginInfo]] = {k: {} for k in KINDS.values()}
        self.commands: dict[str, Command] = {}
        self.benchmarks: dict[str, Benchmark] = {}
        self._dists: dict[str, tuple[str, str]] = {}  # plugin object name -> (dist, version)
        self.conflicts: list[str] = []

    # -- loading -------------------------------------------------------------------------------
    @classmethod
    def discover(cls, blocked: Iterable[str] = ()) -> Registry:
        reg = cls(set(blocked) | blocked_from_env())
        reg.load_entry_points()
        return reg

    def load_entry_points(self) -> None:
        eps = sorted(
            md.entry_points(group=ENTRY_POINT_GROUP), key=lambda e: (e.dist.name if e.dist else "", e.name)
        )
        seen: set[tuple[str, str]] = set()
        for ep in eps:
            dist = ep.dist.name if ep.dist else "?"
            version = ep.dist.version if ep.dist else "?"
            if (dist, ep.name) in seen:  # the same distribution found twice on sys.path
                continue
            seen.add((dist, ep.name))
            if ep.name in self.blocked:
                self.rows.append(
                    PluginInfo(ep.name, "module", dist, version, "blocked", entry_point=ep.value)
                )
                continue
            try:
                obj = ep.load()
            except Exception as exc:  # noqa: BLE001 - a broken plugin must not break the rest
                self.rows.append(
                    PluginInfo(
                        ep.name,
                        "module",
                        dist,
                        version,
                        "failed",
                        error=f"{type(exc).__name__}: {exc}",
                        entry_point=ep.value,
                    )
                )
                continue
            self.register(
                obj, name=f"{dist}:{ep.name}", distribution=dist, version=version, entry_point=ep.value
            )

    def register(
        self, obj: object, name: str, distribution: str = "?", version: str = "?", entry_point: str = ""
    ) -> None:
        """Register a plugin object (module or instance with ``@hookimpl`` functions) and collect its records."""
        try:
            self.pm.register(obj, name=name)
        except (ValueError, pluggy.PluginValidationError) as exc:
            self.rows.append(
                PluginInfo(
                    name, "module", distribution, version, "failed", error=str(exc), entry_point=entry_point
                )
            )
            return
        self._dists[name] = (distribution, version)
        for hook_name, kind in KINDS.items():
            for impl in getattr(self.pm.hook, hook_name).get_hookimpls():
                if impl.plugin_name != name:
                    continue
                for rec in self._call(impl, name, distribution, version, entry_point):
                    self._add(rec, kind, distribution, version, entry_point)
        for impl in self.pm.hook.xrtk_cli_commands.get_hookimpls():
            if impl.plugin_name == name:
                for cmd in self._call(impl, name, distribution, version, entry_point):
                    self.commands.setdefault(cmd.name, cmd)
        for impl in self.pm.hook.xrtk_benchmarks.get_hookimpls():
            if impl.plugin_name == name:
                for b in self._call(impl, name, distribution, version, entry_point):
                    self.benchmarks.setdefault(b.name, b)

    def _call(self, impl: Any, name: str, dist: str, version: str, ep: str) -> list[Any]:
        try:
            return list(impl.function() or [])
        except Exception as exc:  # noqa: BLE001
            self.rows.append(
                PluginInfo(
                    name,
                    "module",
                    dist,
                    version,
                    "failed",
                    error=f"{impl.function.__name__}: {type(exc).__name__}: {exc}",
                    entry_point=ep,
                )
            )
            return []

    def _add(self, rec: Plugin, kind: str, dist: str, version: str, ep: str) -> None:
        if rec.name in self.blocked:
            info = PluginInfo(rec.name, kind, dist, version, "blocked", rec.summary, entry_point=ep)
            self.rows.append(info)
            return
        info = PluginInfo(
            rec.name,
            kind,
            dist,
            version,
            "active",
            rec.summary,
            entry_point=ep,
            missing=_missing_modules(rec),
            extra=rec.extra,
            record=rec,
        )
        existing = self._by_kind[kind].get(rec.name)
        if existing is not None:
            self.conflicts.append(
                f"two plugins register the {kind} {rec.name!r}: distribution {existing.distribution} "
                f"{existing.version} ({existing.entry_point}) and distribution {dist} {version} ({ep}); "
                f"uninstall one or block one with {BLOCK_ENV}"
            )
            existing.status = info.status = "failed"
            existing.error = info.error = self.conflicts[-1]
            self.rows.append(info)
            return
        self._by_kind[kind][rec.name] = info
        self.rows.append(info)

    # -- lookup --------------------------------------------------------------------------------
    def names(self, kind: str) -> list[str]:
        return sorted(n for n, i in self._by_kind[kind].items() if i.status == "active")

    def get(self, kind: str, name: str) -> Plugin:
        """The record for ``name``; a clear PluginError for unknown, failed, blocked or ambiguous names."""
        info = self._by_kind[kind].get(name)
        if info is not None and info.status == "active" and info.record is not None:
            return info.record
        if info is not None and info.status == "failed":
            raise PluginError(info.error)
        for row in self.rows:
            if row.name == name and row.status == "blocked":
                raise PluginError(f"the {kind} {name!r} is blocked ({BLOCK_ENV} or --block)")
        raise PluginError(
            f"unknown {kind} {name!r}; choose one of: {', '.join(self.names(kind)) or '(none installed)'}"
        )

    def info(self, kind: str, name: str) -> PluginInfo | None:
        return self._by_kind[kind].get(name)

    def failures(self) -> list[PluginInfo]:
        return [r for r in self.rows if r.status == "failed"]


_default: Registry | None = None


def default_registry(blocked: Iterable[str] = ()) -> Registry:
    """The process-wide registry (discovered once)."""
    global _default
    if _default is None or blocked:
        _default = Registry.discover(blocked)
    return _default
