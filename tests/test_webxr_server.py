"""The webxr source's server from Python clients (no browser): the page files, the token, the origin,
the driving page, bad input on the socket, the watchdog, the shared server, TLS. Loopback, port 0."""

from __future__ import annotations

import base64
import json
import logging
import os
import socket
import ssl
import time
import urllib.error
import urllib.request

import pytest
from websockets.exceptions import InvalidStatus
from websockets.sync.client import connect
from webxr_browser import frame_where, webxr_config  # noqa: F401 - the fixture

from xrtk.devices.webxr import tls, wire
from xrtk.devices.webxr.server import WebXRServer, WebXRServerSettings, running_sessions
from xrtk.devices.webxr.source import WebXRSettings, WebXRSource
from xrtk.errors import DeviceError
from xrtk.operator import GateSettings, OperatorGate

WAIT_S = 10.0  # a bound on waits, never a measurement
HEAD = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0)


@pytest.fixture
def source(webxr_config):  # noqa: F811
    src = WebXRSource(WebXRSettings(bind="127.0.0.1", port=0, tls=False, qr_code=False))
    src.connect()
    yield src
    src.close()


def ws_url(src: WebXRSource, page: str = "p1", token: str | None = None, path: str = "/ws/tracking") -> str:
    return f"ws://127.0.0.1:{src.port}{path}?token={token if token is not None else src.server.token}&page={page}"


def status(ws) -> dict:
    return json.loads(ws.recv(timeout=WAIT_S))


def tracking(seq: int, x: float = 0.0) -> bytes:
    return wire.encode(seq, time.time() * 1e3, head=(x, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0))


def next_frame(src: WebXRSource, after, what: str = "a frame"):
    f = src.wait_frame(after, WAIT_S)
    assert f is not None and f is not after, f"no new frame: {what}"
    return f


def raw_upgrade(src: WebXRSource, host: str, origin: str) -> int:
    """The status of a WebSocket upgrade sent byte by byte (a browser tab on a rebound name sends
    its own Host and Origin)."""
    key = base64.b64encode(os.urandom(16)).decode()
    req = (
        f"GET /ws/tracking?token={src.server.token}&page=raw HTTP/1.1\r\nHost: {host}\r\nOrigin: {origin}\r\n"
        f"Upgrade: websocket\r\nConnection: Upgrade\r\nSec-WebSocket-Key: {key}\r\n"
        "Sec-WebSocket-Version: 13\r\n\r\n"
    )
    with socket.create_connection(("127.0.0.1", src.port), timeout=WAIT_S) as s:
        s.sendall(req.encode())
        return int(s.recv(64).split()[1])


def get(url: str) -> tuple[int, str, bytes]:
    try:
        with urllib.request.urlopen(url, timeout=WAIT_S) as r:
            return r.status, r.headers["Content-Type"], r.read()
    except urllib.error.HTTPError as e:
        return e.code, e.headers["Content-Type"], e.read()


def test_the_page_needs_the_token_and_its_files_are_served(source):
    base = f"http://127.0.0.1:{source.port}/"
    code, _, body = get(base)
    assert code == 403 and b"token" in body
    assert get(base + "?token=wrong")[0] == 403
    code, ctype, body = get(f"{base}?token={source.server.token}")
    assert code == 200 and ctype.startswith("text/html") and b"Enter VR" in body
    code, ctype, _ = get(base + "xr.js")
    assert code == 200 and ctype.startswith("text/javascript")
    assert get(base + "nothing.js")[0] == 404
    assert get(base + "..%2fserver.py")[0] == 404
    with urllib.request.urlopen(f"{base}?token={source.server.token}", timeout=WAIT_S) as r:
        assert r.headers["Referrer-Policy"] == "no-referrer" and r.headers["Cache-Control"] == "no-store"
    assert source.health()["bad_input"]["bad_token"] == 2
    assert source.server.url == f"http://localhost:{source.port}/?token={source.server.token}"


def test_sockets_need_the_token_and_the_pages_own_origin(source):
    with pytest.raises(InvalidStatus) as e:
        connect(ws_url(source, token="nope"), open_timeout=WAIT_S)
    assert e.value.response.status_code == 403
    own = f"http://127.0.0.1:{source.port}"
    with connect(ws_url(source), origin=own, open_timeout=WAIT_S) as ws:
        assert status(ws)["token"] == "accepted"
    with pytest.raises(InvalidStatus):
        connect(ws_url(source), origin="https://evil.example", open_timeout=WAIT_S)
    # a rebound name (DNS rebinding): Origin and Host agree but the host is not this machine's
    assert raw_upgrade(source, f"evil.example:{source.port}", f"http://evil.example:{source.port}") == 403
    assert raw_upgrade(source, f"127.0.0.1:{source.port}", own) == 101
    with pytest.raises(InvalidStatus):
        connect(ws_url(source, page="bad.id"), open_timeout=WAIT_S)
    bad = source.health()["bad_input"]
    assert bad["bad_token"] == 1 and bad["bad_origin"] == 2 and bad["bad_page_id"] == 1


def test_a_request_that_is_not_http_is_counted_not_logged_as_an_error(source, caplog):
    for junk in (
        b"\x16\x03\x01\x02\x00\x01\x00\x01\xfc\x03\x03" + bytes(40),
        b"POST / HTTP/1.1\r\nHost: x\r\n\r\n",
    ):
        with socket.create_connection(("127.0.0.1", source.port), timeout=WAIT_S) as s:
            s.sendall(junk)
            s.shutdown(socket.SHUT_WR)
            while s.recv(4096):  # until the server closes it
                pass
    # the server still serves, and said nothing louder than the one warning per kind
    assert get(f"http://127.0.0.1:{source.port}/xr.js")[0] == 200
    deadline = time.monotonic() + WAIT_S  # counted when the server's handshake task resumes
    while source.health()["bad_input"].get("bad_request", 0) < 2 and time.monotonic() < deadline:
        time.sleep(0.01)
    assert source.health()["bad_input"]["bad_request"] == 2
    assert not [r for r in caplog.records if r.levelno >= logging.ERROR]


def test_allowed_origins_are_accepted(webxr_config):  # noqa: F811
    src = WebXRSource(
        WebXRSettings(
            bind="127.0.0.1", port=0, tls=False, qr_code=False, allowed_origins=["https://ui.lab:9000"]
        )
    )
    src.connect()
    try:
        with connect(ws_url(src), origin="https://ui.lab:9000", open_timeout=WAIT_S) as ws:
            assert status(ws)["type"] == "status"
    finally:
        src.close()


def test_one_page_drives_and_the_choice_is_sticky(source):
    source.server.describe(robot="dual_ur5e", pipeline="webxr")
    a = connect(ws_url(source, "pageA"), open_timeout=WAIT_S)
    b = connect(ws_url(source, "pageB"), open_timeout=WAIT_S)
    assert status(a)["driving"] is False and status(b)["robot"] == "dual_ur5e"
    a.send(tracking(1, 0.1))
    fa = next_frame(source, None, "page A")
    assert source.health()["selected"] == "pageA"
    assert status(a)["driving"] is True  # pushed when the drive was taken
    b.send(tracking(1, 0.9))
    a.send(tracking(2, 0.2))
    fa2 = next_frame(source, fa, "page A again")
    assert fa2.head.pose.position[0] == pytest.approx(0.2)  # B's frame never reaches latest()
    rows = {r["serial"]: r for r in source.headsets()}
    assert rows["pageA"]["driving"] and not rows["pageB"]["driving"]
    # A vanishes: nothing drives, the robot holds; B does not take over
    a.close()
    deadline = time.monotonic() + WAIT_S
    while source.latest() is not None and time.monotonic() < deadline:
        source.wait_frame(fa2, 0.05)
    assert source.latest() is None
    b.send(tracking(2, 0.9))
    assert source.wait_frame(None, 0.2) is None and source.health()["selected"] == "pageA"
    # A comes back (a reload: same page id) and drives again
    a = connect(ws_url(source, "pageA"), open_timeout=WAIT_S)
    a.send(tracking(1, 0.3))
    f = next_frame(source, None, "page A back")
    assert f.head.pose.position[0] == pytest.approx(0.3)
    # released: the next *other* page to send drives; A (still connected) does not take it back
    assert source.release_headset() == "pageA"
    a.send(tracking(2, 0.4))
    b.send(tracking(3, 0.8))
    f = next_frame(source, f, "page B after the release")
    assert source.health()["selected"] == "pageB" and f.head.pose.position[0] == pytest.approx(0.8)
    a.close()
    b.close()
    deadline = time.monotonic() + WAIT_S
    while source.headsets() and time.monotonic() < deadline:
        time.sleep(0.01)
    # pages that come and go leave nothing behind but the driver's record
    assert set(source._streams) <= {"pageB"} and set(source.server.pages) <= {"pageB"}


def test_a_second_socket_of_one_page_replaces_the_first_which_is_told_so(source):
    from websockets.exceptions import ConnectionClosed

    from xrtk.devices.webxr.server import REPLACED

    first = connect(ws_url(source, "dup"), open_timeout=WAIT_S)
    status(first)
    with connect(ws_url(source, "dup"), open_timeout=WAIT_S) as second:
        with pytest.raises(ConnectionClosed) as e:
            while True:
                first.recv(timeout=WAIT_S)
        assert e.value.rcvd.code == REPLACED
        second.send(tracking(1))
        assert next_frame(source, None, "the newer socket").seq == 1


def test_bad_messages_are_dropped_and_counted_and_the_socket_stays(source):
    with connect(ws_url(source), open_timeout=WAIT_S, max_size=None) as ws:
        status(ws)
        ws.send(tracking(5))
        f = next_frame(source, None)
        ws.send(b"\0" * 9000)  # beyond max_message_bytes (8192): dropped, the socket stays
        ws.send(b"WX\x01\x01junk")
        ws.send(tracking(5))  # seq not increasing
        ws.send(wire.encode(6, time.time() * 1e3, head=(float("nan"), 0, 0, 0, 0, 0, 1)))
        ws.send("{not json")
        ws.send(json.dumps({"type": "what"}))
        ws.send(tracking(7, 0.05))
        f = frame_where(source, lambda f: f.seq == 7, "the good message after the bad ones")
        assert f.head.pose.position[0] == pytest.approx(0.05) and f.seq == 7
    bad = source.health()["bad_input"]
    assert bad == {"oversize": 1, "malformed": 1, "out_of_order": 1, "nonfinite": 1, "json": 2}


def test_the_pages_text_messages(source):
    quest = "Mozilla/5.0 (X11; Linux x86_64; Quest 3) OculusBrowser/33.0 Chrome/126.0 VR Safari/537.36"
    with connect(ws_url(source, "txt"), open_timeout=WAIT_S) as ws:
        status(ws)
        for odd in (
            {"type": "hello", "xr": 5, "inputs": {"x": 1}},
            {"type": "inputs", "inputs": [{"profiles": 7}]},
        ):
            ws.send(json.dumps(odd))  # odd shapes are ignored, the page stays
        ws.send(json.dumps({"type": "hello", "ua": quest, "xr": {"vr": True, "ar": True}, "inputs": []}))
        ws.send(json.dumps({"type": "session", "mode": "immersive-vr"}))
        ws.send(json.dumps({"type": "report", "decode_ms": 1.5, "frames": 30}))
        ws.send(tracking(1))
        frame_where(source, lambda f: f.seq == 1, "the frame after the text messages")
    page = source.server.pages["txt"]  # the driving page stays listed while it is away
    assert page.profile.name == "quest3" and page.xr_modes == {"vr": True, "ar": True}
    assert page.reports == {"decode_ms": 1.5, "frames": 30}
    assert source.health()["device"]["model"] == "Meta Quest 3"
    assert "internal_error" not in source.health()["bad_input"]


def test_a_page_that_closes_trips_the_watchdog_like_a_vanished_headset(source):
    now = [0]
    gate = OperatorGate(GateSettings(max_xr_age_s=0.1), clock=lambda: now[0])
    with connect(ws_url(source), open_timeout=WAIT_S) as ws:
        ws.send(tracking(1))
        f = next_frame(source, None)
        now[0] = f.recv_ns + 10_000_000
        assert gate.step(source.latest()).reason == "ok"
        now[0] = f.recv_ns + 500_000_000  # silent: the frame ages out
        assert gate.step(source.latest()).reason == "stale"
    deadline = time.monotonic() + WAIT_S
    while source.latest() is not None and time.monotonic() < deadline:
        source.wait_frame(f, 0.05)
    now[0] = f.recv_ns + 10_000_000
    ti = gate.step(source.latest())
    assert source.latest() is None and ti.reason == "stale"
    assert gate.counters["watchdog_holds"] == 1


def test_connection_cap(webxr_config):  # noqa: F811
    src = WebXRSource(WebXRSettings(bind="127.0.0.1", port=0, tls=False, qr_code=False, max_connections=1))
    src.connect()
    try:
        with connect(ws_url(src, "one"), open_timeout=WAIT_S) as ws:
            status(ws)
            with pytest.raises(InvalidStatus) as e:
                connect(ws_url(src, "two"), open_timeout=WAIT_S)
            assert e.value.response.status_code == 503
        assert src.health()["bad_input"]["connection_cap"] == 1
    finally:
        src.close()


def test_the_server_is_shared_refcounted_and_found_by_the_sink(source, webxr_config):  # noqa: F811
    srv = source.server
    assert WebXRServer.current() is srv and WebXRServer.find(srv.port) is srv
    again = WebXRServer.acquire(WebXRServerSettings(bind="127.0.0.1", port=srv.port, tls=False))
    assert again is srv
    seen = []

    async def echo(conn, page):
        seen.append(page.id)
        await conn.send(f"hello {page.id} driving={page.driving}")

    srv.add_socket("/ws/video", echo)
    with connect(ws_url(source, "v1", path="/ws/video"), open_timeout=WAIT_S) as ws:
        assert ws.recv(timeout=WAIT_S) == "hello v1 driving=False"
    with pytest.raises(InvalidStatus):
        connect(ws_url(source, "v1", token="bad", path="/ws/video"), open_timeout=WAIT_S)
    with pytest.raises(DeviceError, match="tls"):
        WebXRServer.acquire(WebXRServerSettings(bind="127.0.0.1", port=srv.port, tls=True))
    again.release()
    assert srv.running  # the source still holds it
    other = WebXRServer.acquire(WebXRServerSettings(bind="127.0.0.2", port=0, tls=False, qr_code=False))
    try:
        assert (
            other is not srv and WebXRServer.find(other.port) is other
        )  # port 0 on 127.0.0.1 would share srv
        with pytest.raises(DeviceError, match="say which port"):
            WebXRServer.current()
    finally:
        other.release()
    assert not other.running and WebXRServer.current() is srv
    sessions = running_sessions()
    assert [s["port"] for s in sessions] == [srv.port] and srv.token in sessions[0]["urls"][0]


def test_a_page_that_connects_before_the_source_attaches_is_decoded_once_it_does(webxr_config):  # noqa: F811
    """The video sink starts the server before the XR source connects (the pipeline's order)."""
    settings = WebXRSettings(bind="127.0.0.1", port=0, tls=False, qr_code=False)
    sink_side = WebXRServer.acquire(settings)
    try:
        url = f"ws://127.0.0.1:{sink_side.port}/ws/tracking?token={sink_side.token}&page=early"
        with connect(url, open_timeout=WAIT_S) as ws:
            status(ws)
            ws.send(tracking(1))  # nobody decodes it yet
            src = WebXRSource(settings)
            src.connect()
            try:
                assert src.server is sink_side
                ws.send(tracking(2))
                assert frame_where(src, lambda f: f.seq == 2, "the early page's frame").source == "webxr"
            finally:
                src.close()
    finally:
        sink_side.release()


def test_tls_with_the_generated_certificate(webxr_config):  # noqa: F811
    src = WebXRSource(WebXRSettings(bind="127.0.0.1", port=0, tls=True, qr_code=False))
    src.connect()
    try:
        cert = tls.config_dir() / tls.CERT_NAME
        assert cert.exists() and (tls.config_dir() / tls.KEY_NAME).stat().st_mode & 0o077 == 0
        ctx = ssl.create_default_context(cafile=str(cert))
        url = f"wss://localhost:{src.port}/ws/tracking?token={src.server.token}&page=tls"
        with connect(url, ssl=ctx, open_timeout=WAIT_S) as ws:
            assert status(ws)["token"] == "accepted"
            ws.send(tracking(1))
            assert next_frame(src, None).source == "webxr"
        with pytest.raises(ssl.SSLError):  # without the certificate as CA the handshake fails
            connect(url, ssl=ssl.create_default_context(), open_timeout=WAIT_S)
        assert src.server.url.startswith("https://")
    finally:
        src.close()
    # cached: the same certificate next time; one lacking this host's names is made again
    pem = cert.read_bytes()
    assert tls.ensure_certificate() == (cert, tls.config_dir() / tls.KEY_NAME) and cert.read_bytes() == pem
    other, _key = tls.make_certificate(["elsewhere"], ["10.9.8.7"])
    cert.write_bytes(other)
    tls.ensure_certificate()
    assert cert.read_bytes() not in (other, pem)


def test_an_unreadable_certificate_is_a_one_line_error(tmp_path, webxr_config):  # noqa: F811
    (tmp_path / "c.pem").write_text("not a certificate")
    src = WebXRSource(
        WebXRSettings(bind="127.0.0.1", port=0, cert=str(tmp_path / "c.pem"), key=str(tmp_path / "k.pem"))
    )
    with pytest.raises(DeviceError, match="cannot load the certificate"):
        src.connect()
    assert WebXRServer.current() is None


def test_a_busy_port_is_a_one_line_error(webxr_config):  # noqa: F811
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        src = WebXRSource(WebXRSettings(bind="127.0.0.1", port=port, tls=False, qr_code=False))
        with pytest.raises(DeviceError, match=f"cannot listen on 127.0.0.1:{port}"):
            src.connect()
    assert WebXRServer.current() is None


def test_cert_and_key_come_together():
    with pytest.raises(ValueError, match="cert and key"):
        WebXRServerSettings(cert="/x.pem")
