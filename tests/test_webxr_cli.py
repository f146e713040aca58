"""``xrtk xr dump/monitor --source webxr`` and ``xrtk doctor``'s webxr part (loopback, port 0, plain HTTP)."""

from __future__ import annotations

import json
import threading
import time

import numpy as np
from websockets.sync.client import connect
from webxr_browser import webxr_config  # noqa: F401 - the fixture

from xrtk.cli import main
from xrtk.devices.webxr import wire
from xrtk.devices.webxr.server import WebXRServer
from xrtk.devices.webxr.source import WebXRSettings, WebXRSource
from xrtk.devices.xrcli import doctor_report, render_monitor

WAIT_S = 10.0
LISTEN = ["--source", "webxr", "--bind", "127.0.0.1", "--port", "0", "--no-tls"]


def message(seq: int) -> bytes:
    poses = np.zeros((25, 7))
    poses[:, 3:] = (0, 0, 0, 1)
    poses[:, 0] = np.arange(25) * 0.01
    c = {
        "pose": (0.1, -0.3, -0.4, 0, 0, 0, 1),
        "trigger": 0.5,
        "squeeze": 1.0,
        "pressed": 1 << wire.B_PRIMARY,
    }
    return wire.encode(
        seq,
        1.7e12 + seq,
        head=(0, 0, 0, 0, 0, 0, 1),
        controllers={"left": c},
        hands={"right": (poses, np.full(25, 0.01), (1 << 25) - 1)},
    )


def page_in_background(n: int, page: str = "cli") -> threading.Thread:
    """Once the command's server runs: a page that sends ``n`` tracking messages, then waits to be closed."""

    def run() -> None:
        deadline = time.monotonic() + WAIT_S
        srv = None
        while srv is None and time.monotonic() < deadline:
            srv = WebXRServer.current()
            time.sleep(0.01)
        assert srv is not None
        with connect(f"ws://127.0.0.1:{srv.port}/ws/tracking?token={srv.token}&page={page}") as ws:
            ws.recv(timeout=WAIT_S)
            for k in range(n):
                ws.send(message(k + 1))
            try:
                ws.recv(timeout=WAIT_S)  # until the command stops the server
            except Exception:  # noqa: BLE001 - closed by the server, or the bound ran out
                pass

    t = threading.Thread(target=run, daemon=True)
    t.start()
    return t


def test_dump_prints_the_pico_schema(webxr_config, capsys):  # noqa: F811
    t = page_in_background(3)
    assert main(["xr", "dump", *LISTEN, "--count", "3", "--duration", "20"]) == 0
    t.join(WAIT_S)
    out = capsys.readouterr()
    lines = [json.loads(x) for x in out.out.splitlines()]
    assert [d["seq"] for d in lines] == [1, 2, 3]
    d = lines[0]
    assert d["schema"] == 1 and d["source"] == "webxr" and d["serial"] == "cli"
    assert d["timestamps"]["device_ns"] == round((1.7e12 + 1) * 1e6)
    left = d["controllers"]["left"]
    assert (
        left["p"] == [0.1, -0.3, -0.4] and left["grip"] == 1.0 and left["trigger"] == 0.5 and left["primary"]
    )
    hand = d["hands"]["right"]
    assert len(hand["joints"]) == 26 and hand["radii"][1] == 0.01 and hand["flags"] == [15] * 26
    assert d["body"] is None and d["trackers"] == {}
    assert "webxr: open http://localhost:" in out.err


def test_monitor_shows_the_pages(webxr_config, capsys):  # noqa: F811
    assert main(["xr", "monitor", *LISTEN, "--once"]) == 0
    assert "xrtk xr monitor  webxr on 127.0.0.1:" in capsys.readouterr().out
    src = WebXRSource(WebXRSettings(bind="127.0.0.1", port=0, tls=False, qr_code=False))
    src.connect()
    try:
        with connect(f"ws://127.0.0.1:{src.port}/ws/tracking?token={src.server.token}&page=mon") as ws:
            ws.recv(timeout=WAIT_S)
            ws.send(message(1))
            assert src.wait_frame(None, WAIT_S) is not None
            screen = render_monitor(src.health())
        assert f"page: {src.server.url}" in screen
        row = next(line for line in screen.splitlines() if line.startswith("mon"))
        assert " yes " in row and "L: grip 1.00 trig 0.50" in row and "n/a" in row  # body: n/a
        assert doctor_report("127.0.0.1")["webxr"]["sessions"][0]["urls"] == src.server.urls()
        main(["doctor", "--bind", "127.0.0.1"])
        assert src.server.url in capsys.readouterr().out
    finally:
        src.close()
    assert doctor_report("127.0.0.1")["webxr"]["sessions"] == []


def test_record_refuses_webxr(webxr_config, capsys):  # noqa: F811
    assert main(["xr", "record", *LISTEN]) == 2
    assert "--source webxr has no raw session log" in capsys.readouterr().err
