"""Plugin discovery: entry points in the ``xrtk`` group, loaded forgivingly, checked strictly, per plugin.

Builtins and third-party plugins arrive the same way. A module that fails to import is listed as
``failed`` with its distribution and error, and everything else keeps working. So is a plugin that
implements a hook xrtk does not have (a mistyped name, as pluggy's ``check_pending()`` finds; the
error names the closest hook), a hook function not marked ``@hookimpl``, a hook that raises or
returns anything but a list of its records, or a record with a field of the wrong type: nothing of
that plugin is registered. The original exception is kept (``PluginInfo.exception``) and logged
with its traceback at debug level (``xrtk --debug``). Two plugins that register one name for one
kind is an error naming both distributions. ``XRTK_BLOCK_PLUGINS`` (comma-separated) or ``--block
NAME`` blocks an entry point or a plugin name.
"""

from __future__ import annotations

import difflib
import importlib.metadata as md
import importlib.util
import logging
import os
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Any

import pluggy

from xrtk import hookspecs
from xrtk.errors import PluginError, install_hint
from xrtk.hookspecs import HOOKS, KINDS, PROJECT, Benchmark, Command, Kind, Plugin

ENTRY_POINT_GROUP = "xrtk"
BLOCK_ENV = "XRTK_BLOCK_PLUGINS"

log = logging.getLogger(__name__)


@dataclass
class PluginInfo:
    """One row of ``xrtk list-plugins``: a registered piece (or a module that failed or was blocked)."""

    name: str
    kind: Kind
    distribution: str
    version: str
    status: str  # active | failed | blocked
    summary: str = ""
    error: str = ""
    entry_point: str = ""
    missing: tuple[str, ...] = ()
    extra: str | None = None
    record: Plugin | None = field(default=None, repr=False)
    #: what made it fail (its traceback and ``__cause__`` intact), when an exception did
    exception: BaseException | None = field(default=None, repr=False, compare=False)

    @property
    def install(self) -> str:
        """What installs the missing modules (see :func:`xrtk.errors.install_hint`)."""
        return install_hint(self.extra, self.distribution, self.record.distributions if self.record else ())

    @property
    def needs(self) -> str:
        """``needs serial: pip install pyserial`` for a plugin with missing modules, else ``""``."""
        return f"needs {', '.join(self.missing)}: {self.install}" if self.missing else ""

    def as_dict(self) -> dict[str, Any]:
        d: dict[str, Any] = {"name": self.name, "kind": str(self.kind)}
        d |= {k: getattr(self, k) for k in ("distribution", "version", "status", "summary", "entry_point")}
        if self.error:
            d["error"] = self.error
        if self.missing:
            d["missing"] = list(self.missing)
            d["install"] = self.install
        return d


def _source(distribution: str, version: str, entry_point: str) -> str:
    """How errors name where a plugin came from: ``distribution xrtk-toy 1.0 (xrtk_toy)``."""
    return f"distribution {distribution} {version} ({entry_point})"


@dataclass(frozen=True)
class Origin:
    """Where a plugin object came from: its registration name, distribution and entry point."""

    name: str
    distribution: str = "?"
    version: str = "?"
    entry_point: str = ""

    def __str__(self) -> str:
        return _source(self.distribution, self.version, self.entry_point)

    def info(self, name: str, kind: Kind, status: str, **more: Any) -> PluginInfo:
        """A row for a piece (or, of kind ``module``, for this plugin object itself) from here."""
        return PluginInfo(
            name, kind, self.distribution, self.version, status, entry_point=self.entry_point, **more
        )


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


def _unknown_hook(name: str) -> str:
    close = difflib.get_close_matches(name, HOOKS, n=1)
    hint = f"did you mean {close[0]}?" if close else f"the hooks are: {', '.join(HOOKS)}"
    return f"unknown hook {name} ({hint})"


def _call(impl: pluggy.HookImpl, hook: str) -> list[Any]:
    """The records ``impl`` returns, checked to be a list of the hook's record type."""
    record = HOOKS[hook]
    try:
        result = impl.function()
    except Exception as exc:  # a broken plugin must not break the rest
        raise PluginError(f"{hook}(): {type(exc).__name__}: {exc}") from exc
    if not isinstance(result, list):
        got = "None" if result is None else f"a {type(result).__name__}"
        raise PluginError(f"{hook}() returned {got}, not a list of {record.__name__} records")
    for i, rec in enumerate(result):
        if not isinstance(rec, record):
            raise PluginError(f"{hook}() item {i} is a {type(rec).__name__}, not a {record.__name__} record")
    return result


def _clash(what: str, name: str, first: str, second: str) -> str:
    return (
        f"two plugins register the {what} {name!r}: {first} and {second}; "
        f"uninstall one or block one with {BLOCK_ENV}"
    )


class Registry:
    """All plugins found, by kind and name. Build one with :meth:`discover` (or empty for tests)."""

    def __init__(self, blocked: Iterable[str] = ()):
        self.pm = pluggy.PluginManager(PROJECT)
        self.pm.add_hookspecs(hookspecs)
        self.blocked = set(blocked)
        self.rows: list[PluginInfo] = []
        self._by_kind: dict[Kind, dict[str, PluginInfo]] = {k: {} for k in KINDS.values()}
        self.commands: dict[str, Command] = {}
        self.benchmarks: dict[str, Benchmark] = {}
        #: (record type, name) -> where the first command or benchmark of that name came from
        self.sources: dict[tuple[type, str], Origin] = {}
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
            origin = Origin(ep.name, dist, version, ep.value)
            if ep.name in self.blocked:
                self.rows.append(origin.info(ep.name, Kind.MODULE, "blocked"))
                continue
            try:
                obj = ep.load()
            except Exception as exc:  # noqa: BLE001 - a broken plugin must not break the rest
                self._fail(origin, exc)
                continue
            self.register(
                obj, name=f"{dist}:{ep.name}", distribution=dist, version=version, entry_point=ep.value
            )

    def register(
        self, obj: object, name: str, distribution: str = "?", version: str = "?", entry_point: str = ""
    ) -> None:
        """Register a plugin object (module or instance with ``@hookimpl`` functions) and collect its
        records; when anything about it is wrong, it is listed as failed and nothing of it registers."""
        origin = Origin(name, distribution, version, entry_point)
        try:
            self.pm.register(obj, name=name)
            records = self._records(obj, name)
        except (ValueError, pluggy.PluginValidationError, PluginError) as exc:
            if self.pm.is_registered(obj):
                self.pm.unregister(obj)
            self._fail(origin, exc)
            return
        for hook, rec in records:
            if hook in KINDS:
                self._add(rec, KINDS[hook], origin)
            else:
                self._add_named(rec, origin)

    def _records(self, obj: object, name: str) -> list[tuple[str, Any]]:
        """(hook, record) for every record ``obj``'s hooks return; a PluginError saying what is wrong."""
        callers = self.pm.get_hookcallers(obj) or []
        problems = [
            _unknown_hook(c.name)
            for c in callers
            if not c.has_spec()
            and not all(i.optionalhook for i in c.get_hookimpls() if i.plugin_name == name)
        ]
        marked = {c.name for c in callers}
        problems += [
            f"{hook} is not marked @xrtk.hookimpl (pluggy would ignore it)"
            for hook in HOOKS
            if hook not in marked and callable(getattr(obj, hook, None))
        ]
        if problems:
            raise PluginError("; ".join(problems))
        return [
            (c.name, rec)
            for c in callers
            if c.name in HOOKS
            for impl in c.get_hookimpls()
            if impl.plugin_name == name
            for rec in _call(impl, c.name)
        ]

    def _fail(self, origin: Origin, exc: Exception) -> None:
        text = str(exc) if isinstance(exc, PluginError) else f"{type(exc).__name__}: {exc}"
        error = " ".join(text.split())  # one line (pluggy's validation errors have several)
        log.debug("plugin %s (%s) failed: %s", origin.name, origin, error, exc_info=exc)
        self.rows.append(origin.info(origin.name, Kind.MODULE, "failed", error=error, exception=exc))

    def _add(self, rec: Plugin, kind: Kind, origin: Origin) -> None:
        if rec.name in self.blocked:
            self.rows.append(origin.info(rec.name, kind, "blocked", summary=rec.summary))
            return
        info = origin.info(
            rec.name,
            kind,
            "active",
            summary=rec.summary,
            missing=_missing_modules(rec),
            extra=rec.extra,
            record=rec,
        )
        self.rows.append(info)
        existing = self._by_kind[kind].get(rec.name)
        if existing is None:
            self._by_kind[kind][rec.name] = info
            return
        first = _source(existing.distribution, existing.version, existing.entry_point)
        self.conflicts.append(_clash(str(kind), rec.name, first, str(origin)))
        existing.status = info.status = "failed"
        existing.error = info.error = self.conflicts[-1]

    def _add_named(self, rec: Command | Benchmark, origin: Origin) -> None:
        """A command or benchmark; two of one name are a conflict and neither is offered."""
        table: dict[str, Any] = self.commands if isinstance(rec, Command) else self.benchmarks
        first = self.sources.setdefault((type(rec), rec.name), origin)
        if first is origin:
            table[rec.name] = rec
            return
        table.pop(rec.name, None)
        self.conflicts.append(_clash(type(rec).__name__.lower(), rec.name, str(first), str(origin)))

    # -- lookup --------------------------------------------------------------------------------
    def names(self, kind: Kind) -> list[str]:
        return sorted(n for n, i in self._by_kind[kind].items() if i.status == "active")

    def get(self, kind: Kind, name: str) -> Plugin:
        """The record for ``name``; a clear PluginError for unknown, failed, blocked or ambiguous names."""
        info = self._by_kind[kind].get(name)
        if info is not None and info.status == "active" and info.record is not None:
            return info.record
        if info is not None and info.status == "failed":
            raise PluginError(info.error) from info.exception
        for row in self.rows:
            if row.name == name and row.status == "blocked":
                raise PluginError(f"the {kind} {name!r} is blocked ({BLOCK_ENV} or --block)")
        choices = ", ".join(self.names(kind)) or "(none installed)"
        raise PluginError(f"unknown {kind} {name!r}; choose one of: {choices}{self._failed_note()}")

    def _failed_note(self) -> str:
        """``; 1 plugin module failed to load (broken); see ...`` (an unknown name may be one of theirs)."""
        failed = [r.name for r in self.rows if r.kind is Kind.MODULE and r.status == "failed"]
        if not failed:
            return ""
        n = len(failed)
        return (
            f"; {n} plugin module{'s' * (n > 1)} failed to load ({', '.join(failed)}); see xrtk list-plugins"
        )

    def info(self, kind: Kind, name: str) -> PluginInfo | None:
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
