"""The page's server: HTTPS (or HTTP) for the page files and WebSockets for tracking and video.

One :class:`WebXRServer` per (bind, port) in a process, shared by the ``webxr`` XR source and the
``webxr`` video sink (:meth:`WebXRServer.acquire` / :meth:`WebXRServer.release`, refcounted). It
runs the ``websockets`` asyncio server in its own thread with its own event loop:
``process_request`` serves the files of ``page/`` (and any added with :meth:`add_static`) and
refuses, before any upgrade, a request without the session token or with a foreign ``Origin``; the
WebSocket endpoints are ``/ws/tracking`` (built in: the page's hello and status messages, and its
binary tracking messages, handed to the XR source) and whatever :meth:`add_socket` registers
(``/ws/video``).

**Pages.** Every socket URL carries ``token`` and ``page`` (an id the page keeps in its tab's
``sessionStorage``, so a reload is the same page). A :class:`Page` is what the server knows of one
page: id, address, user agent, detected profile (:mod:`.profiles`), whether it drives. One page
drives at a time, with the app path's sticky rule (devices/xrobotoolkit/server.py): the first page
whose tracking decodes drives (:meth:`WebXRServer.claim`) until :meth:`WebXRServer.release` (SIGUSR1
in ``xrtk run``) or a restart; while its tracking socket is closed nobody drives and the robot
holds, until the same page id is back; after a release the next *other* page drives (the released
one only after reconnecting). A second socket of a page id replaces the first.

**Security.** The token (``token``; default: a new random one per run) is compared in constant
time on the page request (``/`` and ``/index.html``; the other files are public code) and on every
WebSocket. ``Origin`` (sent by browsers) must be the page's own (``scheme://`` + the request's
``Host``, whose host must be an address or name of this machine) or one of ``allowed_origins``; a
request without ``Origin`` is a non-browser client, which the token alone admits. At most
``max_connections`` sockets; messages above ``max_message_bytes`` are dropped and counted (the
socket stays), above 64 KiB the socket is closed. Responses carry ``Referrer-Policy: no-referrer``
(the token never leaves in a Referer) and ``Cache-Control: no-store``.
"""

from __future__ import annotations

import asyncio
import hmac
import ipaddress
import json
import logging
import mimetypes
import re
import secrets
import sys
import threading
import time
from collections.abc import Awaitable, Callable
from dataclasses import dataclass
from http import HTTPStatus
from pathlib import Path
from typing import Any, ClassVar, Protocol
from urllib.parse import parse_qs, urlsplit

from xrtk.devices.webxr import profiles, tls
from xrtk.devices.webxr.wire import bad_input
from xrtk.errors import DeviceError
from xrtk.settings import setting

log = logging.getLogger("xrtk.webxr")
#: the websockets library's own log (every served file is a "rejected" handshake to it): warnings only
_WS_LOG = logging.getLogger("xrtk.webxr.websockets")
_WS_LOG.setLevel(logging.WARNING)


class _LibraryLog(logging.LoggerAdapter):
    """The websockets library's log for one server: a request that is not HTTP/1.1 (or a failed TLS
    handshake) is counted as ``bad_request`` and logged once, not as an error with a traceback each."""

    def __init__(self, server: WebXRServer):
        super().__init__(_WS_LOG, {})
        self.server = server

    def log(self, level, msg, *args, **kwargs):  # type: ignore[override]
        if msg == "opening handshake failed":
            exc = sys.exc_info()[1]
            cause = exc.__cause__ if exc is not None and exc.__cause__ is not None else exc
            self.server.bad.add("bad_request", f"{type(cause).__name__}: {cause}"[:160])
            return
        super().log(level, msg, *args, **kwargs)


PAGE_DIR = Path(__file__).resolve().parent / "page"
TRACKING_PATH = "/ws/tracking"
#: a socket sending a single message beyond this is closed (smaller oversize messages are dropped)
HARD_MAX_MESSAGE = 1 << 16
#: the close code a page's old socket gets when a new one of the same page id replaces it (a
#: duplicated tab shares the page id): the page stops reconnecting and says so, so two tabs never
#: take the socket from each other in turns
REPLACED = 4001
#: seconds between "waiting for a page" lines until one connects
WAITING_LOG_S = 5.0
_PAGE_ID = re.compile(r"[A-Za-z0-9_-]{1,64}")
_TYPES = {".js": "text/javascript", ".html": "text/html", ".css": "text/css", ".png": "image/png"}


@dataclass
class WebXRServerSettings:
    """The page server's settings (shared by the ``webxr`` XR source and video sink)."""

    bind: str = setting("0.0.0.0", "address to listen on (127.0.0.1 with adb reverse for a USB link)")
    port: int = setting(
        8443, "TCP port of the page and its WebSockets (0 = ephemeral, for tests)", min=0, max=65535
    )
    tls: bool = setting(
        True,
        "serve HTTPS (a self-signed certificate made on first use, or cert/key); false = plain HTTP, "
        "a secure context only on localhost (adb reverse, tests)",
    )
    cert: str = setting("", "your own certificate (PEM file; empty: the generated one)")
    key: str = setting("", "the key of cert (PEM file)")
    token: str = setting("", "session token required in the page URL (empty: a new random one per run)")
    allowed_origins: list[str] = setting(
        [], "origins besides the page's own allowed to open the WebSockets (e.g. https://my.host:8443)"
    )
    max_connections: int = setting(8, "open WebSockets at most; more are refused", min=1)
    max_message_bytes: int = setting(
        8192,
        "larger messages from the page are dropped and counted (a full tracking message is 1.8 kB)",
        min=256,
    )
    keepalive_s: float = setting(
        2.0, "ping the page this often; a page that does not answer within 2 pings is disconnected", min=0.1
    )
    qr_code: bool = setting(True, "print the page URL as a QR code on stderr at start")

    def __post_init__(self) -> None:
        if bool(self.cert) != bool(self.key):
            raise ValueError("cert and key: give both (your own certificate and its key) or neither")
        if self.token and not re.fullmatch(r"[A-Za-z0-9_-]{8,128}", self.token):
            raise ValueError("token: 8-128 characters of [A-Za-z0-9_-] (it goes into a URL)")
        for o in self.allowed_origins:
            u = urlsplit(o)
            if u.scheme not in ("http", "https") or not u.netloc or u.path not in ("", "/"):
                raise ValueError(f"allowed_origins: {o!r} is not an origin (scheme://host[:port])")


class Page:
    """One page (a browser tab) known to the server; ``driving`` is live."""

    def __init__(self, server: WebXRServer, page_id: str, address: str):
        self.server = server
        self.id = page_id
        self.address = address
        self.user_agent = ""
        self.input_profiles: list[str] = []
        self.target_ray_modes: list[str] = []
        self.profile = profiles.GENERIC
        self.xr_modes: dict[str, bool] = {}
        self.session = ""  # "" (not in XR), "immersive-vr", "immersive-ar"
        self.connected_at = time.monotonic()
        self.sockets: set[Any] = set()
        self.tracking: Any = None  # the open /ws/tracking connection
        self.reports: dict[str, Any] = {}  # the page's last "report" message (video timings, ...)

    @property
    def driving(self) -> bool:
        return self.server.driver == self.id and self.tracking is not None

    @property
    def rtt_ms(self) -> float | None:
        conn = self.tracking
        return None if conn is None or not conn.latency else round(conn.latency * 1e3, 3)

    def info(self) -> dict[str, Any]:
        return {
            "page": self.id,
            "address": self.address,
            "driving": self.driving,
            "connected": self.tracking is not None,
            "profile": self.profile.name,
            "model": self.profile.model,
            "user_agent": self.user_agent,
            "input_profiles": list(self.input_profiles),
            "session": self.session,
            "xr_modes": dict(self.xr_modes),
            "sockets": len(self.sockets),
            "rtt_ms": self.rtt_ms,
        }


class TrackingSink(Protocol):
    """What the XR source gives the server: a consumer per tracking socket."""

    def open(self, page: Page) -> Callable[[bytes], None]:
        """A new tracking socket of ``page``: the function that takes each of its binary messages."""

    def closed(self, page: Page) -> None:
        """That socket closed (the page may reconnect)."""


SocketHandler = Callable[[Any, Page], Awaitable[None]]


class WebXRServer:
    """The page server (see the module docstring). Get one with :meth:`acquire`, give it back with
    :meth:`release`; :meth:`current` / :meth:`find` look one up (the video sink finds the source's)."""

    _servers: ClassVar[dict[tuple[str, int], WebXRServer]] = {}
    _lock: ClassVar[threading.Lock] = threading.Lock()

    def __init__(self, settings: WebXRServerSettings):
        self.settings = settings
        self.token = settings.token or secrets.token_urlsafe(18)
        self.bad = bad_input()
        self.port = 0
        self.scheme = "https" if settings.tls else "http"
        self.info: dict[str, str] = {"robot": "", "pipeline": "", "source": "webxr"}
        self.pages: dict[str, Page] = {}
        self.driver: str | None = None
        self.tracking: TrackingSink | None = None
        self.accepted = 0
        self.refused = 0
        self.disconnects = 0
        self.ever_connected = False
        self._driver_lock = threading.Lock()  # claim() on the server's loop, release_driver() elsewhere
        self._released: Any = None  # the released page's tracking socket: it never takes the drive back
        self._sockets: dict[str, SocketHandler] = {TRACKING_PATH: self._tracking_socket}
        self._static: dict[str, tuple[bytes, str]] = {}
        self._refs = 0
        self._open = 0
        names, self._addresses = tls.host_names()  # once: a name lookup may be slow without a network
        self._names = {n.lower() for n in names}
        self._allowed = {o.rstrip("/").lower() for o in settings.allowed_origins}
        self.loop: asyncio.AbstractEventLoop | None = None
        self._thread: threading.Thread | None = None
        self._stop: asyncio.Future | None = None
        self._started = threading.Event()
        self._tasks: set[asyncio.Future] = set()
        self._error: BaseException | None = None

    # -- the process's servers -----------------------------------------------------------------
    @classmethod
    def acquire(cls, settings: WebXRServerSettings) -> WebXRServer:
        """The running server for ``settings``' (bind, port), started if there is none; refcounted
        (call :meth:`release` once per acquire). Two users must agree on tls, cert and token."""
        with cls._lock:
            srv = cls._servers.get((settings.bind, settings.port))
            if srv is None and settings.port:
                srv = next((s for s in cls._servers.values() if s.port == settings.port), None)
            if srv is not None:
                srv._check_compatible(settings)
            else:
                srv = cls(settings)
                srv._start()
                cls._servers[(settings.bind, settings.port)] = srv
            srv._refs += 1
            return srv

    def release(self) -> None:
        """Give back one :meth:`acquire`; the last one stops the server."""
        with self._lock:
            self._refs -= 1
            if self._refs > 0:
                return
            for k, v in list(self._servers.items()):
                if v is self:
                    del self._servers[k]
        self._shutdown()

    @classmethod
    def current(cls) -> WebXRServer | None:
        """The one webxr server of this process (None when there is none; DeviceError when several)."""
        with cls._lock:
            servers = list(cls._servers.values())
        if len(servers) > 1:
            ports = ", ".join(str(s.port) for s in servers)
            raise DeviceError(f"webxr: {len(servers)} page servers run (ports {ports}): say which port")
        return servers[0] if servers else None

    @classmethod
    def find(cls, port: int) -> WebXRServer | None:
        """The running server listening on ``port`` (its actual port), or None."""
        with cls._lock:
            return next((s for s in cls._servers.values() if s.port == port), None)

    def _check_compatible(self, s: WebXRServerSettings) -> None:
        mine = self.settings
        differ = [k for k in ("tls", "cert", "key") if getattr(s, k) != getattr(mine, k)]
        if s.token and s.token != self.token:
            differ.append("token")
        if differ:
            raise DeviceError(
                f"webxr: the page server on port {self.port} runs with other {', '.join(differ)}: "
                "give the XR source and the video sink the same settings"
            )

    # -- what plugins use ------------------------------------------------------------------------
    def add_socket(self, path: str, handler: SocketHandler) -> None:
        """A WebSocket endpoint: ``await handler(conn, page)`` runs on the server's loop for each
        socket opened on ``path`` after the token and origin checks (``conn``: a websockets
        ``ServerConnection``; the socket closes when the handler returns)."""
        if not path.startswith("/ws/") or path == TRACKING_PATH:
            raise ValueError(f"socket path {path!r}: must start with /ws/ and not be {TRACKING_PATH}")
        self._sockets[path] = handler

    def remove_socket(self, path: str) -> None:
        self._sockets.pop(path, None)

    def add_static(self, name: str, data: bytes | str | Path, content_type: str | None = None) -> None:
        """Serve ``data`` (bytes, or a file path) at ``/name`` besides the files of ``page/``."""
        body = Path(data).read_bytes() if isinstance(data, (str, Path)) else bytes(data)
        ctype = content_type or _TYPES.get(Path(name).suffix) or "application/octet-stream"
        self._static[name.lstrip("/")] = (body, ctype)

    def describe(self, **info: str) -> None:
        """What the page shows it drives (``robot``, ``pipeline``); pushed to open pages."""
        self.info.update({k: str(v) for k, v in info.items()})
        self.push_status()

    def call(self, fn: Callable[[], Any]) -> None:
        """Run ``fn()`` on the server's loop (thread-safe)."""
        if self.loop is not None and not self.loop.is_closed():
            try:
                self.loop.call_soon_threadsafe(fn)
            except RuntimeError:  # the loop closed meanwhile (the server stopped)
                pass

    def run(self, coro: Awaitable[Any]):
        """Run a coroutine on the server's loop from another thread (a concurrent Future)."""
        assert self.loop is not None
        return asyncio.run_coroutine_threadsafe(coro, self.loop)  # type: ignore[arg-type]

    @property
    def url(self) -> str:
        """The page URL (with the token) for this machine's first address (localhost for plain HTTP)."""
        return self.urls()[0]

    def urls(self) -> list[str]:
        """The page URL for every address it can be reached at (plain HTTP: localhost only, the one
        address where a browser grants WebXR without TLS)."""
        bind = self.settings.bind
        hosts: list[str]
        if not self.settings.tls:
            hosts = ["localhost" if bind in ("0.0.0.0", "127.0.0.1", "::", "localhost") else bind]
        elif bind in ("0.0.0.0", "::"):
            hosts = [a for a in self._addresses if a != "127.0.0.1"] + ["localhost"]
        else:
            hosts = [bind]
        return [f"{self.scheme}://{_url_host(h)}:{self.port}/?token={self.token}" for h in hosts]

    # -- the driving page (sticky; the rule of the app path's headset server) --------------------
    def claim(self, page: Page) -> bool:
        """Whether ``page`` drives, taking the drive if nobody does (trust on first use)."""
        with self._driver_lock:
            if self.driver is not None or (page.tracking is not None and page.tracking is self._released):
                return self.driver == page.id
            self.driver, self._released = page.id, None
        log.info(
            "webxr: page %s (%s, %s) drives this session (until released or restarted; other "
            "pages are listed but never drive)",
            page.id,
            page.address,
            page.profile.model,
        )
        self.push_status()
        return True

    def release_driver(self) -> str | None:
        """Let go of the driving page (the next other page to send tracking drives; the released
        one only after it reconnects). Returns its id, or None."""
        with self._driver_lock:
            pid, self.driver = self.driver, None
            page = self.pages.get(pid) if pid is not None else None
            self._released = page.tracking if page is not None else None
        if pid is not None:
            log.info("webxr: released page %s; the next other page to send tracking drives", pid)
            self.push_status()
        return pid

    def push_status(self) -> None:
        self.call(self._push_status)

    def _push_status(self) -> None:
        for page in list(self.pages.values()):
            if page.tracking is not None:
                self._send_status(page)

    def _send_status(self, page: Page) -> None:
        msg = {
            "type": "status",
            "page": page.id,
            "driving": page.driving,
            "driven": self.driver is not None,
            "token": "accepted",
            **self.info,
        }
        task = asyncio.ensure_future(_send_quietly(page.tracking, json.dumps(msg)))
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)

    def health(self) -> dict[str, Any]:
        return {
            "listen": f"{self.settings.bind}:{self.port}",
            "url": self.url,
            "tls": self.settings.tls,
            "selected": self.driver,
            "ever_connected": self.ever_connected,
            "pages": [p.info() for p in list(self.pages.values())],
            "accepted": self.accepted,
            "refused": self.refused,
            "disconnects": self.disconnects,
            "bad_input": self.bad.snapshot(),
        }

    # -- lifecycle -------------------------------------------------------------------------------
    def _ssl(self):
        if not self.settings.tls:
            return None
        s = self.settings
        cert, key = (s.cert, s.key) if s.cert else tls.ensure_certificate()
        try:
            return tls.server_context(cert, key)
        except (OSError, ValueError) as exc:
            raise DeviceError(f"webxr: cannot load the certificate {cert} / key {key}: {exc}") from None

    def _start(self) -> None:
        ssl_ctx = self._ssl()
        self.loop = asyncio.new_event_loop()
        self._thread = threading.Thread(
            target=self._run, args=(ssl_ctx,), name="xrtk-webxr-server", daemon=True
        )
        self._thread.start()
        if not self._started.wait(15.0):
            raise DeviceError("webxr: the page server did not start within 15 s")
        if self._error is not None:
            self._thread.join(5.0)
            s = self.settings
            err = self._error
            why = getattr(err, "strerror", None) or str(err)
            raise DeviceError(
                f"webxr: cannot listen on {s.bind}:{s.port}: {why} (is another xrtk running? "
                "`xrtk doctor` shows the webxr sessions)"
            ) from None
        log.info("webxr: serving the page on %s:%d (%s)", self.settings.bind, self.port, self.scheme)
        self._announce()

    def _run(self, ssl_ctx) -> None:
        assert self.loop is not None
        asyncio.set_event_loop(self.loop)
        try:
            self.loop.run_until_complete(self._main(ssl_ctx))
        except BaseException as exc:  # reported to _start (bind errors) or logged
            if not self._started.is_set():
                self._error = exc
                self._started.set()
            else:
                log.error("webxr: the page server stopped: %s", exc, exc_info=exc)
        finally:
            self.loop.close()

    async def _main(self, ssl_ctx) -> None:
        from websockets.asyncio.server import serve

        s = self.settings
        self._stop = asyncio.get_running_loop().create_future()
        async with serve(
            self._connection,
            s.bind,
            s.port,
            ssl=ssl_ctx,
            process_request=self._process_request,
            max_size=HARD_MAX_MESSAGE,
            ping_interval=s.keepalive_s,
            ping_timeout=2 * s.keepalive_s,
            server_header="xrtk",
            logger=_LibraryLog(self),
            compression=None,
        ) as server:
            self.port = next(iter(server.sockets)).getsockname()[1]
            self._started.set()
            waiting = asyncio.ensure_future(self._log_waiting())
            await self._stop
            waiting.cancel()

    async def _log_waiting(self) -> None:
        """Until a page connects: "waiting for a page" with its URL every WAITING_LOG_S (as pico does)."""
        while not self.ever_connected:
            await asyncio.sleep(WAITING_LOG_S)
            if not self.ever_connected:
                log.info("webxr: waiting for a page: open %s in the headset's browser", self.url)

    def _shutdown(self) -> None:
        if self.loop is not None and self._stop is not None and not self.loop.is_closed():
            try:
                self.loop.call_soon_threadsafe(lambda: self._stop.done() or self._stop.set_result(None))
            except RuntimeError:
                pass
        if self._thread is not None:
            self._thread.join(10.0)
            self._thread = None
        _remove_session_file(self.port)

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def _announce(self) -> None:
        urls = self.urls()
        for u in urls:
            log.info("webxr: open %s in the headset's browser", u)
        print(f"webxr: open {urls[0]} in the headset's browser", file=sys.stderr, flush=True)
        if self.settings.qr_code:
            print_qr(urls[0])
        _write_session_file(self.port, urls, self.token)

    # -- HTTP: the page files, and the checks before any upgrade ---------------------------------
    def _process_request(self, conn, request):
        from websockets.datastructures import Headers
        from websockets.http11 import Response

        u = urlsplit(request.path)
        query = parse_qs(u.query)
        token = (query.get("token") or [""])[0]
        upgrade = request.headers.get("Upgrade", "").lower() == "websocket"

        def respond(status: HTTPStatus, body: bytes, ctype: str = "text/plain; charset=utf-8"):
            headers = Headers(
                [
                    ("Content-Type", ctype),
                    ("Content-Length", str(len(body))),
                    ("Cache-Control", "no-store"),
                    ("Referrer-Policy", "no-referrer"),
                    ("X-Content-Type-Options", "nosniff"),
                    ("Content-Security-Policy", "frame-ancestors 'none'"),
                    ("Connection", "close"),
                ]
            )
            return Response(status.value, status.phrase, headers, body)

        if upgrade:
            if u.path not in self._sockets:
                return respond(HTTPStatus.NOT_FOUND, b"no such socket\n")
            if not self._token_ok(token):
                self.bad.add("bad_token", f"socket {u.path} from {_peer(conn)}")
                self.refused += 1
                return respond(HTTPStatus.FORBIDDEN, b"wrong or missing token\n")
            origins, hosts = request.headers.get_all("Origin"), request.headers.get_all("Host")
            if origins and (len(origins) > 1 or len(hosts) != 1 or not self._origin_ok(origins[0], hosts[0])):
                self.bad.add("bad_origin", f"{origins!r} (Host {hosts!r})")
                self.refused += 1
                return respond(HTTPStatus.FORBIDDEN, b"origin not allowed\n")
            page_id = (query.get("page") or [""])[0]
            if page_id and not _PAGE_ID.fullmatch(page_id):
                self.bad.add("bad_page_id", repr(page_id[:70]))
                self.refused += 1
                return respond(HTTPStatus.BAD_REQUEST, b"bad page id\n")
            if self._open >= self.settings.max_connections:
                self.bad.add("connection_cap", f"{self._open} open, {_peer(conn)} refused")
                self.refused += 1
                return respond(HTTPStatus.SERVICE_UNAVAILABLE, b"too many connections\n")
            return None
        name = u.path.lstrip("/") or "index.html"
        if name == "index.html":
            if not self._token_ok(token):
                self.bad.add("bad_token", f"page request from {_peer(conn)}")
                self.refused += 1
                return respond(HTTPStatus.FORBIDDEN, _NO_TOKEN_PAGE, "text/html; charset=utf-8")
        found = self._file(name)
        if found is None:
            return respond(HTTPStatus.NOT_FOUND, b"not found\n")
        return respond(HTTPStatus.OK, *found)

    def _file(self, name: str) -> tuple[bytes, str] | None:
        if name in self._static:
            return self._static[name]
        if "/" in name or name.startswith("."):
            return None
        path = PAGE_DIR / name
        if not path.is_file():
            return None
        ctype = _TYPES.get(path.suffix) or mimetypes.guess_type(name)[0] or "application/octet-stream"
        if ctype.startswith("text/"):
            ctype += "; charset=utf-8"
        return path.read_bytes(), ctype

    def _token_ok(self, token: str) -> bool:
        return hmac.compare_digest(token.encode(), self.token.encode())

    def _origin_ok(self, origin: str, host: str) -> bool:
        o = origin.rstrip("/").lower()
        if o in self._allowed:
            return True
        if o != f"{self.scheme}://{host}".lower():
            return False
        name = urlsplit(o).hostname or ""
        return name in self._names or _is_ip(name)

    # -- WebSockets ------------------------------------------------------------------------------
    async def _connection(self, conn) -> None:
        u = urlsplit(conn.request.path)
        handler = self._sockets.get(u.path)
        if handler is None:
            return
        query = parse_qs(u.query)
        page_id = (query.get("page") or [""])[0] or secrets.token_urlsafe(9)
        page = self.pages.get(page_id)
        if page is None:
            page = self.pages[page_id] = Page(self, page_id, _peer(conn))
        page.address = _peer(conn)
        page.sockets.add(conn)
        self._open += 1
        self.accepted += 1
        try:
            await handler(conn, page)
        except Exception as exc:  # noqa: BLE001 - a handler's bug costs its socket, not the server
            from websockets.exceptions import ConnectionClosed

            if not isinstance(exc, ConnectionClosed):
                self.bad.add(
                    "internal_error", f"{u.path} of page {page.id}: {type(exc).__name__}: {exc}", exc_info=exc
                )
        finally:
            self._open -= 1
            self.disconnects += 1
            page.sockets.discard(conn)
            if not page.sockets and page.id != self.driver:
                self.pages.pop(page.id, None)

    async def _tracking_socket(self, conn, page: Page) -> None:
        from websockets.exceptions import ConnectionClosed

        old = page.tracking
        page.tracking = conn
        if old is not None:
            log.info("webxr: page %s reconnected from %s; closing its old socket", page.id, page.address)
            await old.close(REPLACED, "replaced by a new socket of the same page")
        self.ever_connected = True
        log.info("webxr: page %s connected from %s", page.id, page.address)
        if page.id == self.driver:
            self.push_status()
        self._send_status(page)
        # the XR source may attach after the page connected (the video sink starts the server
        # first): its consumer is taken when it is there, and again if it changes
        sink: TrackingSink | None = None
        consume: Callable[[bytes], None] | None = None
        limit = self.settings.max_message_bytes
        try:
            async for msg in conn:
                if len(msg) > limit:
                    self.bad.add("oversize", f"{len(msg)} bytes from page {page.id}")
                    continue
                try:
                    if isinstance(msg, str):
                        self._text(page, msg)
                        continue
                    if self.tracking is not sink:
                        sink = self.tracking
                        consume = sink.open(page) if sink is not None else None
                    if consume is not None:
                        consume(msg)
                except Exception as exc:  # noqa: BLE001 - one bad message is dropped, the page stays
                    self.bad.add(
                        "internal_error",
                        f"message of page {page.id}: {type(exc).__name__}: {exc}",
                        exc_info=exc,
                    )
        except ConnectionClosed:
            pass
        finally:
            if page.tracking is conn:
                page.tracking = None
                page.session = ""
                if sink is not None:
                    sink.closed(page)
                log.info("webxr: page %s disconnected", page.id)
                if page.id == self.driver:
                    log.info(
                        "webxr: the driving page %s is gone: no frames (the robot holds) until it "
                        "reconnects or the session releases it",
                        page.id,
                    )
                    self.push_status()

    def _text(self, page: Page, text: str) -> None:
        try:
            msg = json.loads(text)
            if not isinstance(msg, dict) or not isinstance(msg.get("type"), str):
                raise ValueError("not an object with a type")
        except (ValueError, RecursionError) as exc:
            self.bad.add("json", f"page {page.id}: {exc}")
            return
        kind = msg["type"]
        if kind == "hello":
            page.user_agent = _bounded(msg.get("ua"), 300)
            xr = msg.get("xr")
            page.xr_modes = (
                {k: bool(v) for k, v in xr.items() if k in ("vr", "ar")} if isinstance(xr, dict) else {}
            )
            self._inputs(page, msg.get("inputs"))
        elif kind == "inputs":
            self._inputs(page, msg.get("inputs"))
        elif kind == "session":
            mode = msg.get("mode")
            page.session = mode if mode in ("immersive-vr", "immersive-ar") else ""
        elif kind == "report":
            page.reports = {str(k)[:64]: v for k, v in list(msg.items())[:64] if k != "type"}
        else:
            self.bad.add("json", f"page {page.id}: unknown message type {kind[:40]!r}")

    def _inputs(self, page: Page, inputs: Any) -> None:
        if not isinstance(inputs, list):
            return
        ids: list[str] = []
        modes: list[str] = []
        for src in inputs[:8]:
            if isinstance(src, dict):
                profs = src.get("profiles")
                ids += [
                    _bounded(p, 64)
                    for p in (profs if isinstance(profs, list) else [])[:8]
                    if isinstance(p, str)
                ]
                if isinstance(src.get("targetRayMode"), str):
                    modes.append(_bounded(src["targetRayMode"], 32))
        page.input_profiles, page.target_ray_modes = ids, modes
        before = page.profile
        page.profile = profiles.detect(page.user_agent, ids, modes)
        if page.profile is not before:
            log.info(
                "webxr: page %s is a %s (%s)", page.id, page.profile.model, ", ".join(ids) or page.user_agent
            )


async def _send_quietly(conn, data: str | bytes) -> None:
    from websockets.exceptions import ConnectionClosed

    if conn is None:
        return
    try:
        await conn.send(data)
    except ConnectionClosed:
        pass


def _bounded(value: Any, n: int) -> str:
    text = value if isinstance(value, str) else ""
    return "".join(ch for ch in text[:n] if ch.isprintable())


def _is_ip(text: str) -> bool:
    try:
        ipaddress.ip_address(text.strip("[]"))
    except ValueError:
        return False
    return True


def _url_host(host: str) -> str:
    return f"[{host}]" if ":" in host else host


def _peer(conn) -> str:
    try:
        a = conn.remote_address
        return f"{a[0]}:{a[1]}"
    except (AttributeError, TypeError, IndexError, OSError):
        return "?"


_NO_TOKEN_PAGE = (
    b"<!doctype html><meta charset=utf-8><title>xrtk webxr</title>"
    b"<p>This page needs the session token: open the URL that <code>xrtk</code> printed at start "
    b"(it ends in <code>?token=...</code>), or scan its QR code. A restarted xrtk prints a new one.</p>"
)


def print_qr(url: str, out=None) -> None:
    """``url`` as a QR code in the terminal (``segno``; nothing when it is missing)."""
    try:
        import segno
    except ImportError:
        return
    segno.make(url, error="l").terminal(out=out or sys.stderr, compact=True)


# ---- the running sessions, for `xrtk doctor` ----------------------------------------------------------


def sessions_dir() -> Path:
    return tls.config_dir() / "sessions"


def _write_session_file(port: int, urls: list[str], token: str) -> None:
    import os

    try:
        d = sessions_dir()
        d.mkdir(parents=True, exist_ok=True)
        path = d / f"{port}.json"
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
        with os.fdopen(fd, "w") as f:
            json.dump({"pid": os.getpid(), "port": port, "urls": urls, "token": token}, f)
    except OSError as exc:
        log.debug("webxr: cannot write the session file: %s", exc)


def _remove_session_file(port: int) -> None:
    import os

    path = sessions_dir() / f"{port}.json"
    try:
        data = json.loads(path.read_text())
        if data.get("pid") == os.getpid():
            path.unlink()
    except (OSError, ValueError):
        pass


def running_sessions() -> list[dict[str, Any]]:
    """The webxr page servers running on this machine (their URLs with token), from their session files."""
    import os

    out = []
    d = sessions_dir()
    for path in sorted(d.glob("*.json")) if d.is_dir() else []:
        try:
            data = json.loads(path.read_text())
            os.kill(int(data["pid"]), 0)
        except ProcessLookupError:
            path.unlink(missing_ok=True)
            continue
        except (OSError, ValueError, KeyError, TypeError):
            continue
        out.append(data)
    return out
