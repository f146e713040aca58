"""A console bound to an address other than loopback requires its token (plugins/console/gate.py).

The address is a veth end inside the test's own network namespace (CI runs the suite as root
under ``unshare -n``); outside such a namespace (any interface but lo) the test is skipped rather
than touch the machine's network. The loop is built, not run: the gate is what is tested.
"""

from __future__ import annotations

import http.client
import os
import socket
import subprocess

import browser
import pytest
from browser import open_page

from xrtk.loop import ControlLoop
from xrtk.pipeline import ConsoleSettings, build_pipeline, load_pipeline
from xrtk.plugins.console.gate import cookie_name
from xrtk.plugins.console.server import Console

chromium = browser.chromium  # the fixture
ADDRESS = "10.254.7.1"
PIPELINE = (
    "name: token-test\nxr: {type: synthetic}\nrobot: {type: kinematic, scene: dual_ur5e}\ncontrol: []\n"
)


def _links() -> list[str]:
    out = subprocess.run(["ip", "-o", "link"], capture_output=True, text=True, check=True).stdout
    return [line.split(":")[1].strip().split("@")[0] for line in out.splitlines() if line.strip()]


@pytest.fixture(scope="module")
def address():
    """ADDRESS on a veth pair of this private network namespace (removed afterwards)."""
    if os.geteuid() != 0 or _links() != ["lo"]:
        pytest.skip("needs root in a private network namespace (run under unshare -n, as CI does)")
    subprocess.run(["ip", "link", "add", "xrtkc0", "type", "veth", "peer", "name", "xrtkc1"], check=True)
    try:
        for cmd in (
            ["ip", "addr", "add", f"{ADDRESS}/24", "dev", "xrtkc0"],
            ["ip", "link", "set", "xrtkc0", "up"],
            ["ip", "link", "set", "xrtkc1", "up"],
        ):
            subprocess.run(cmd, check=True)
        yield ADDRESS
    finally:
        subprocess.run(["ip", "link", "del", "xrtkc0"], check=False)


@pytest.fixture(scope="module")
def console(address):
    spec = load_pipeline("token-test.yaml", text=PIPELINE)
    c = Console(ControlLoop(build_pipeline(spec)), ConsoleSettings(bind=address, port=0))
    c.start()
    yield c
    c.stop()


def _get(console: Console, target: str, headers: dict[str, str] | None = None) -> http.client.HTTPResponse:
    conn = http.client.HTTPConnection(ADDRESS, console.gate.port, timeout=30)
    conn.request("GET", target, headers=headers or {})
    resp = conn.getresponse()
    resp.body = resp.read()  # type: ignore[attr-defined]
    conn.close()
    return resp


def test_a_token_is_generated_and_printed_in_the_url(console):
    assert console.token and len(console.token) >= 20
    assert console.url == f"http://{ADDRESS}:{console.gate.port}/?token={console.token}"


def test_without_the_token_the_page_and_the_websocket_are_refused(console):
    before = console.gate.refused
    for target, headers in (
        ("/", {}),
        ("/?token=wrong", {}),
        ("/", {"Cookie": f"{cookie_name(console.gate.port)}=wrong"}),
        ("/", {"Upgrade": "websocket", "Connection": "Upgrade", "Sec-WebSocket-Version": "13"}),
    ):
        resp = _get(console, target, headers)
        assert resp.status == 403, (target, headers)
        assert b"<html" not in resp.body and b"token" in resp.body
    assert console.gate.refused == before + 4
    assert console.report()["refused_connections"] == console.gate.refused


def test_the_token_sets_a_cookie_that_opens_the_page(console):
    resp = _get(console, f"/?token={console.token}")
    assert resp.status == 303 and resp.getheader("Location") == "/"
    cookie = resp.getheader("Set-Cookie").split(";")[0]
    assert cookie == f"{cookie_name(console.gate.port)}={console.token}"
    page = _get(console, "/", {"Cookie": cookie})
    assert page.status == 200 and b"<html" in page.body


def test_a_client_that_sends_nothing_is_dropped_not_served(console):
    with socket.create_connection((ADDRESS, console.gate.port), timeout=30) as s:
        s.sendall(b"GET / HTTP/1.1\r\nHost: x\r\n\r\n")
        assert b"403" in s.recv(1024)


def test_a_browser_with_the_url_gets_the_live_page_and_without_it_nothing(console, chromium):
    page = open_page(chromium, console.url)
    page.wait_for("() => document.querySelector('[data-xrtk=ticks]') !== null")  # the websocket works
    assert page.external == []
    page.close()
    refused = open_page(chromium, f"http://{ADDRESS}:{console.gate.port}/")
    assert "needs the token" in refused.page.content()
    assert refused.page.locator("canvas").count() == 0
    refused.close()


def test_loopback_needs_no_token():
    spec = load_pipeline("token-test.yaml", text=PIPELINE)
    c = Console(ControlLoop(build_pipeline(spec)), ConsoleSettings(port=0))
    try:
        url = c.start()
        assert c.gate is None and c.token == "" and url.startswith("http://127.0.0.1:") and "token" not in url
    finally:
        c.stop()


def test_an_address_it_cannot_listen_on_is_a_one_line_error(address):
    from xrtk.errors import DeviceError

    spec = load_pipeline("token-test.yaml", text=PIPELINE)
    c = Console(ControlLoop(build_pipeline(spec)), ConsoleSettings(bind="10.254.99.1", port=0))
    with pytest.raises(DeviceError, match=r"console: cannot listen on 10.254.99.1:0: "):
        c.start()
    c.stop()
