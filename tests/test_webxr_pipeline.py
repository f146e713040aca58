"""The shipped ``pico`` pipeline with its one ``type:`` line switched to ``webxr``, driven by a page
played from Python on loopback: the frame mapping, the clutch and the arm IK work unchanged."""

from __future__ import annotations

import threading
import time

from websockets.sync.client import connect
from webxr_browser import webxr_config  # noqa: F401 - the fixture


def test_a_pipeline_switches_to_webxr_by_its_type_line(webxr_config):  # noqa: F811
    from xrtk.devices.synthetic import SyntheticOperator, SyntheticSettings
    from xrtk.devices.webxr import wire
    from xrtk.loop import ControlLoop
    from xrtk.pipeline import build_pipeline, load_pipeline

    spec = load_pipeline(
        "pico", ["xr.type=webxr", "xr.port=0", "xr.bind=127.0.0.1", "xr.tls=false", "xr.qr_code=false"]
    )
    pipe = build_pipeline(spec)
    op = SyntheticOperator(SyntheticSettings(engage_at_s=0.5, cycle_s=3.0, engaged_s=2.0))
    stop = threading.Event()

    def page() -> None:
        end = time.monotonic() + 30
        while pipe.xr.port == 0 and not stop.is_set():  # the loop connects the source when it starts
            if time.monotonic() > end:
                return
            stop.wait(0.01)
        if stop.is_set():
            return
        srv = pipe.xr.server
        with connect(f"ws://127.0.0.1:{srv.port}/ws/tracking?token={srv.token}&page=pipe") as ws:
            t0 = time.monotonic()
            seq = 0
            while not stop.is_set():
                t = time.monotonic() - t0
                seq += 1
                ws.send(wire.encode_xrframe(op.frame_at(t), seq, time.time() * 1e3, t * 1e3))
                stop.wait(1 / 90)

    th = threading.Thread(target=page, daemon=True)
    th.start()
    arms = next(m for m in pipe.modes if hasattr(m, "arms")).arms
    loop = ControlLoop(pipe)
    loop.on_tick = lambda lp: all(a.engaged_s > 1.5 for a in arms.values()) and lp.stop("followed")
    try:
        summary = loop.run(120.0)
    finally:
        stop.set()
        th.join(5)
    assert summary["stop_reason"] == "followed"
    for side in ("left", "right"):
        arm = summary["control_modes"]["arms"][side]
        assert arm["engaged_s"] > 1.0, arm
        assert arm["position_error_mm_mean"] < 10.0, arm
    xr = summary["xr"]
    assert xr["profile"] == "webxr" and xr["bad_input"] == {} and xr["implausible"] == {}
    assert xr["selected"] == "pipe" and xr["ever_connected"]
