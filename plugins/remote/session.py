"""The pipeline's ``zenoh:`` section and the one way xrtk opens a Zenoh session from it.

:class:`ZenohSettings` is a plain settings dataclass (no Zenoh import): the core keeps the raw
``zenoh:`` mapping of a pipeline (:attr:`xrtk.pipeline.PipelineSpec.zenoh`) and the remote plugins
validate it here, with file:line:col errors, when they are built (:func:`zenoh_settings`).
:meth:`ZenohSettings.config` turns it into a :class:`zenoh.Config`; :func:`open_session` opens it with
a one-line :class:`~xrtk.errors.DeviceError` when Zenoh refuses (a port in use, an unreadable
certificate), and :func:`close_session` closes it whatever state it is in.

Defaults: peer mode, no endpoints (a pipeline names them), **multicast scouting off** (a test or a lab
network never discovers a stranger's robot by accident; gossip over the named endpoints still links
peers that meet through one of them), key prefix ``xrtk``. Keys of one robot served as NAME live under
``{key_prefix}/{NAME}/...`` (:func:`key`).
"""

from __future__ import annotations

import json
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

from xrtk.errors import ConfigError, DeviceError
from xrtk.settings import setting, validate
from xrtk.yamlpos import LocatedData

if TYPE_CHECKING:
    import zenoh

    from xrtk.interfaces import BuildContext

#: endpoint schemes xrtk documents (Zenoh knows more; any ``scheme/address`` is passed on)
SCHEMES = ("tcp", "tls", "udp", "quic", "ws", "unixsock-stream")


def _endpoints(values: list[str], field: str) -> None:
    for e in values:
        scheme, sep, addr = str(e).partition("/")
        if not sep or not scheme or not addr:
            raise ValueError(f"{field}: {e!r} is not an endpoint; write scheme/address (tcp/127.0.0.1:7447)")


@dataclass
class TLSSettings:
    """TLS files (PEM). ``root_ca`` verifies the other side; ``cert`` + ``key`` are this side's identity
    (a listener always needs them; a connecting side needs them only when the listener asks: mTLS)."""

    root_ca: str | None = setting(None, "CA certificate (PEM) that signed the other side's certificate")
    cert: str | None = setting(None, "this side's certificate (PEM)")
    key: str | None = setting(None, "this side's private key (PEM)")
    mutual: bool = setting(False, "mTLS: the listener also verifies the connecting side's certificate")
    verify_name: bool = setting(
        True,
        "check that the listener's certificate names the host in the tls/ endpoint (set false for an IP)",
    )

    def __post_init__(self) -> None:
        if (self.cert is None) != (self.key is None):
            raise ValueError("cert: give cert and key together (this side's TLS identity)")


@dataclass
class ZenohSettings:
    """How this process joins the Zenoh network (pipeline section ``zenoh:``)."""

    mode: Literal["peer", "client"] = setting(
        "peer", "peer: talk to other peers directly; client: go through a zenoh router (zenohd)"
    )
    connect: list[str] = setting(doc="endpoints to connect to (tcp/HOST:PORT, tls/HOST:PORT)", factory=list)
    listen: list[str] = setting(
        doc="endpoints to listen on (tcp/0.0.0.0:7447); a client listens on none", factory=list
    )
    multicast_scouting: bool = setting(
        False, "find peers by UDP multicast on the LAN (off: only the endpoints named here)"
    )
    tls: TLSSettings | None = setting(None, "TLS files, needed by tls/ endpoints")
    credentials_file: str | None = setting(
        None, "a file with one line 'user:password': the identity this side presents (usrpwd auth)"
    )
    users_file: str | None = setting(
        None, "a file of 'user:password' lines: the identities a listener accepts (usrpwd auth)"
    )
    key_prefix: str = setting("xrtk", "first part of every key (robots live under PREFIX/NAME/...)")
    lease_s: float = setting(
        2.0, "a silent link counts as lost after this long (Zenoh's lease; keep-alives at lease/4)", min=0.2
    )

    def __post_init__(self) -> None:
        _endpoints(self.connect, "connect")
        _endpoints(self.listen, "listen")
        if self.mode == "client" and self.listen:
            raise ValueError("listen: a client listens on nothing; use mode: peer, or a zenoh router")
        if not self.key_prefix or any(c in self.key_prefix for c in "*$?#") or self.key_prefix.endswith("/"):
            raise ValueError(
                f"key_prefix: {self.key_prefix!r} is not a plain key (no wildcards, no trailing /)"
            )
        uses_tls = any(e.startswith(("tls/", "quic/")) for e in self.connect + self.listen)
        if uses_tls and self.tls is None:
            raise ValueError("tls: tls/ and quic/ endpoints need tls: {root_ca:, cert:, key:}")
        if self.tls is not None and any(e.startswith(("tls/", "quic/")) for e in self.listen):
            if self.tls.cert is None:
                raise ValueError("tls: a tls/ listener needs cert and key")

    def endpoints(self) -> str:
        """The endpoints for an error message: ``connect tcp/... listen tcp/...``."""
        parts = [
            f"connect {', '.join(self.connect)}" if self.connect else "",
            f"listen {', '.join(self.listen)}" if self.listen else "",
        ]
        out = "; ".join(p for p in parts if p)
        return out or "no endpoints (and multicast scouting " + ("on)" if self.multicast_scouting else "off)")

    def config(self, base_dir: Path | None = None) -> zenoh.Config:
        """The :class:`zenoh.Config` of these settings (relative file paths resolved against ``base_dir``)."""
        import zenoh

        conf = zenoh.Config()
        for path, value in self.config_items(base_dir):
            conf.insert_json5(path, json.dumps(value))
        return conf

    def config_items(self, base_dir: Path | None = None) -> list[tuple[str, Any]]:
        """(Zenoh config path, value) pairs, in insertion order (what :meth:`config` inserts)."""

        def resolve(p: str) -> str:
            path = Path(p).expanduser()
            if base_dir is not None and not path.is_absolute():
                path = base_dir / path
            return str(path)

        lease_ms = round(self.lease_s * 1000)
        items: list[tuple[str, Any]] = [
            ("mode", self.mode),
            ("connect/endpoints", list(self.connect)),
            ("listen/endpoints", list(self.listen)),
            ("scouting/multicast/enabled", self.multicast_scouting),
            ("transport/link/tx/lease", lease_ms),
            ("transport/link/tx/keep_alive", 4),
            # a peer that is not (yet) up must not fail or block the open: retry in the background,
            # every 0.1 s at first and at least once a second (a restored link comes back within ~1 s)
            ("connect/timeout_ms", 0),
            ("connect/exit_on_failure", False),
            ("connect/retry", {"period_init_ms": 100, "period_max_ms": 1000, "period_increase_factor": 2}),
        ]
        if self.tls is not None:
            t = self.tls
            tls: dict[str, Any] = {"enable_mtls": t.mutual, "verify_name_on_connect": t.verify_name}
            if t.root_ca:
                tls["root_ca_certificate"] = resolve(t.root_ca)
            if t.cert and t.key:
                tls.update(listen_certificate=resolve(t.cert), listen_private_key=resolve(t.key))
                tls.update(connect_certificate=resolve(t.cert), connect_private_key=resolve(t.key))
            items += [(f"transport/link/tls/{k}", v) for k, v in tls.items()]
        if self.credentials_file:
            user, password = read_credentials(resolve(self.credentials_file))
            items += [("transport/auth/usrpwd/user", user), ("transport/auth/usrpwd/password", password)]
        if self.users_file:
            items.append(("transport/auth/usrpwd/dictionary_file", resolve(self.users_file)))
        if any(e.endswith(":0") for e in self.listen):
            # a listener on port 0 reads its port back through the admin space (listening_endpoints)
            items.append(("adminspace/enabled", True))
        return items


def read_credentials(path: str) -> tuple[str, str]:
    """(user, password) from a file whose first non-empty line is ``user:password``."""
    try:
        lines = [ln.strip() for ln in Path(path).read_text(encoding="utf-8").splitlines() if ln.strip()]
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"zenoh.credentials_file: cannot read {path}: {exc}") from None
    user, sep, password = lines[0].partition(":") if lines else ("", "", "")
    if not sep or not user or not password:
        raise ConfigError(f"zenoh.credentials_file: {path}: expected one line 'user:password'")
    return user, password


def key(settings: ZenohSettings, name: str, *parts: str) -> str:
    """The key ``{prefix}/{name}/{parts...}`` (``xrtk/arm/command``)."""
    if not name or any(c in name for c in "*$?#/"):
        raise ConfigError(f"key: {name!r} is not a plain name (no '/', no wildcards)")
    return "/".join((settings.key_prefix, name, *parts))


def zenoh_settings(source: LocatedData | Any | None) -> ZenohSettings:
    """The validated ``zenoh:`` section of a pipeline: given its :class:`~xrtk.pipeline.PipelineSpec`,
    a :class:`~xrtk.interfaces.BuildContext` built from one (``ctx.spec``), or its LocatedData.
    A pipeline without the section gets the defaults. Errors are ConfigError lines with file:line:col."""
    spec = getattr(source, "spec", source)  # a BuildContext carries the spec
    located = getattr(spec, "located", spec)
    if not isinstance(located, LocatedData):
        return ZenohSettings()
    data = located.data.get("zenoh") if isinstance(located.data, dict) else None
    if data is None:
        return ZenohSettings()
    return validate(ZenohSettings, located, ("zenoh",), data)


def base_dir(ctx: BuildContext | None) -> Path | None:
    return ctx.pipeline_dir if ctx is not None else None


def open_session(settings: ZenohSettings, base: Path | None = None) -> zenoh.Session:
    """Open a Zenoh session from ``settings``; a one-line DeviceError naming the endpoints on failure."""
    import zenoh

    try:
        return zenoh.open(settings.config(base))
    except zenoh.ZError as exc:
        raise DeviceError(f"zenoh: cannot open a session ({settings.endpoints()}): {exc}") from None


def listening_endpoints(session: zenoh.Session, timeout_s: float = 2.0) -> list[str]:
    """The endpoints ``session`` listens on, ports resolved (``tcp/127.0.0.1:43677`` for a ``:0`` listen).

    Read from the session's own admin space, which :meth:`ZenohSettings.config` enables only for a
    listener on port 0; [] when it is not enabled."""
    for reply in session.get(f"@/{session.zid()}/**", timeout=timeout_s):
        if reply.ok is not None and str(reply.ok.key_expr).count("/") == 2:  # @/ZID/peer (or /router)
            try:
                return [str(x) for x in json.loads(reply.ok.payload.to_bytes()).get("locators", [])]
            except (ValueError, AttributeError):
                return []
    return []


_SHARED: dict[str, list[Any]] = {}  # config key -> [session, users]
_SHARED_LOCK = threading.Lock()


def shared_session(settings: ZenohSettings, base: Path | None = None) -> zenoh.Session:
    """The process's one session for these settings (opened by the first caller): every remote piece
    of a pipeline (robot, XR source, video) shares it, so a ``listen:`` endpoint is bound once.
    Each call must be paired with :func:`release_session`; the last release closes it."""
    ident = json.dumps(settings.config_items(base), sort_keys=True, default=str)
    with _SHARED_LOCK:
        entry = _SHARED.get(ident)
        if entry is None or entry[0].is_closed():
            entry = _SHARED[ident] = [open_session(settings, base), 0]
        entry[1] += 1
        return entry[0]


def release_session(session: zenoh.Session | None) -> None:
    """Release one :func:`shared_session` use; the last one closes the session. None: nothing to do."""
    if session is None:
        return
    with _SHARED_LOCK:
        for ident, entry in list(_SHARED.items()):
            if entry[0] is session:
                entry[1] -= 1
                if entry[1] > 0:
                    return
                del _SHARED[ident]
                break
    close_session(session)


def undeclare_all(declared: list[Any]) -> None:
    """Undeclare Zenoh entities (publishers, subscribers, queryables, tokens), newest first, and empty
    the list; one that fails is skipped (closing the session undeclares it anyway)."""
    for d in reversed(declared):
        try:
            d.undeclare()
        except Exception:  # noqa: BLE001 - the session closes them anyway
            pass
    declared.clear()


def close_session(session: zenoh.Session | None) -> None:
    """Close ``session`` (None, or already closed: nothing to do)."""
    if session is None:
        return
    try:
        if not session.is_closed():
            session.close()
    except Exception:  # noqa: BLE001 - closing must never raise on the way out
        pass
