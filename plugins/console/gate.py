"""A token check in front of the console, for a console bound to an address other than loopback.

viser has no hook to refuse a page request or a websocket, so the console's viser server listens
on 127.0.0.1 (an ephemeral port) and :class:`TokenGate` listens on the public address. Every TCP
connection's first HTTP request must carry the token: as ``?token=...`` (the printed URL; answered
with a redirect to the same page without it and a cookie) or as that cookie (every later request of
the page: its script, its websocket). Anything else gets ``403`` and the connection is closed; only
then are bytes passed on, both ways, untouched. The token is compared in constant time.
"""

from __future__ import annotations

import asyncio
import hmac
import logging
import threading
from http.cookies import CookieError, SimpleCookie
from urllib.parse import parse_qsl, urlencode, urlsplit

log = logging.getLogger("xrtk.console")

MAX_HEAD = 64 * 1024
HEAD_TIMEOUT_S = 10.0


def cookie_name(port: int) -> str:
    """The cookie per console port (browsers share cookies between ports of one host)."""
    return f"xrtk_console_{port}"


class TokenGate:
    """Listens on ``bind:port`` (0: any free port, read back as :attr:`port`) and forwards requests
    that carry ``token`` to ``127.0.0.1:upstream_port``. ``refused`` / ``admitted`` count connections."""

    def __init__(self, bind: str, port: int, upstream_port: int, token: str):
        self.bind, self.port, self.upstream_port = bind, port, upstream_port
        self.token = token.encode()
        self.refused = 0
        self.admitted = 0
        self._loop: asyncio.AbstractEventLoop | None = None
        self._server: asyncio.Server | None = None
        self._thread: threading.Thread | None = None
        self._ready = threading.Event()
        self._error: BaseException | None = None

    # -- lifecycle -----------------------------------------------------------------------------
    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, name="xrtk-console-gate", daemon=True)
        self._thread.start()
        self._ready.wait(10.0)
        if self._error is not None:
            raise self._error
        if self._server is None:
            raise OSError(f"console: the token gate on {self.bind}:{self.port} did not start")

    def _run(self) -> None:
        loop = self._loop = asyncio.new_event_loop()
        try:
            self._server = loop.run_until_complete(
                asyncio.start_server(self._handle, self.bind, self.port, limit=MAX_HEAD)
            )
            self.port = self._server.sockets[0].getsockname()[1]
        except BaseException as exc:  # noqa: BLE001 - reported by start()
            self._error = exc
            self._ready.set()
            loop.close()
            return
        self._ready.set()
        try:
            loop.run_forever()
        finally:
            self._server.close()
            loop.run_until_complete(self._server.wait_closed())
            loop.close()

    def stop(self) -> None:
        if self._loop is not None and self._thread is not None and self._thread.is_alive():
            self._loop.call_soon_threadsafe(self._loop.stop)
            self._thread.join(5.0)

    # -- one connection ------------------------------------------------------------------------
    def allows(self, target: str, cookie_header: str) -> str:
        """``query`` (the token is in the URL), ``cookie`` (in the cookie), or "" (refused)."""
        query = dict(parse_qsl(urlsplit(target).query))
        if hmac.compare_digest(query.get("token", "").encode(), self.token):
            return "query"
        try:
            jar = SimpleCookie(cookie_header)
        except CookieError:
            return ""
        morsel = jar.get(cookie_name(self.port))
        if morsel is not None and hmac.compare_digest(morsel.value.encode(), self.token):
            return "cookie"
        return ""

    async def _handle(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        try:
            head = await asyncio.wait_for(reader.readuntil(b"\r\n\r\n"), HEAD_TIMEOUT_S)
        except (asyncio.IncompleteReadError, asyncio.LimitOverrunError, asyncio.TimeoutError, OSError):
            writer.close()
            return
        lines = head.decode("latin-1").split("\r\n")
        parts = lines[0].split(" ")
        target = parts[1] if len(parts) == 3 else ""
        headers = {k.strip().lower(): v.strip() for k, _, v in (ln.partition(":") for ln in lines[1:] if ln)}
        how = self.allows(target, headers.get("cookie", ""))
        if how == "query" and headers.get("upgrade", "").lower() != "websocket":
            await self._redirect(writer, target)
        elif how:
            self.admitted += 1
            await self._forward(head, reader, writer)
        else:
            self.refused += 1
            log.warning(
                "console: refused a request without the token from %s", writer.get_extra_info("peername")
            )
            await self._reply(
                writer, "403 Forbidden", b"xrtk console: this address needs the token in the console URL\n"
            )

    async def _redirect(self, writer: asyncio.StreamWriter, target: str) -> None:
        """Set the cookie and send the page to the same URL without the token (out of the address bar)."""
        self.admitted += 1
        u = urlsplit(target)
        rest = urlencode([(k, v) for k, v in parse_qsl(u.query) if k != "token"])
        location = (u.path or "/") + (f"?{rest}" if rest else "")
        cookie = f"{cookie_name(self.port)}={self.token.decode()}; Path=/; HttpOnly; SameSite=Strict"
        await self._reply(writer, "303 See Other", b"", [("Location", location), ("Set-Cookie", cookie)])

    @staticmethod
    async def _reply(
        writer: asyncio.StreamWriter,
        status: str,
        body: bytes,
        headers: list[tuple[str, str]] = (),  # type: ignore[assignment]
    ) -> None:
        head = [
            f"HTTP/1.1 {status}",
            f"Content-Length: {len(body)}",
            "Content-Type: text/plain",
            "Connection: close",
        ]
        head += [f"{k}: {v}" for k, v in headers]
        try:
            writer.write(("\r\n".join(head) + "\r\n\r\n").encode("latin-1") + body)
            await writer.drain()
        except OSError:
            pass
        writer.close()

    async def _forward(self, head: bytes, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        try:
            up_reader, up_writer = await asyncio.open_connection("127.0.0.1", self.upstream_port)
        except OSError as exc:
            await self._reply(writer, "502 Bad Gateway", f"xrtk console: {exc}\n".encode())
            return
        up_writer.write(head)
        await asyncio.gather(_pipe(reader, up_writer), _pipe(up_reader, writer))


async def _pipe(src: asyncio.StreamReader, dst: asyncio.StreamWriter) -> None:
    try:
        while data := await src.read(65536):
            dst.write(data)
            await dst.drain()
    except OSError:
        pass
    finally:
        try:
            dst.close()
        except OSError:
            pass
