"""The shipped ``pico`` pipeline driven by a headset played on loopback: the arms engage and follow."""

from __future__ import annotations

import socket
import threading
import time


def test_pico_pipeline_follows_a_loopback_headset():
    from xrtk.devices.synthetic import SyntheticOperator, SyntheticSettings
    from xrtk.devices.xrobotoolkit.emulator import HeadsetEmulator
    from xrtk.devices.xrobotoolkit.encode import tracking_payload
    from xrtk.loop import ControlLoop
    from xrtk.pipeline import build_pipeline, load_pipeline

    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    spec = load_pipeline("pico", [f"xr.port={port}", "xr.bind=127.0.0.1", "xr.discovery=false"])
    pipe = build_pipeline(spec)
    op = SyntheticOperator(SyntheticSettings(engage_at_s=0.5, cycle_s=60.0, engaged_s=50.0))
    stop = threading.Event()

    def headset():
        end = time.monotonic() + 10
        while time.monotonic() < end and not stop.is_set():
            try:
                hs = HeadsetEmulator("127.0.0.1", port, serial="PIPE").connect()
                break
            except OSError:
                time.sleep(0.05)
        else:
            return
        t0 = time.monotonic()
        try:
            while not stop.is_set():
                t = time.monotonic() - t0
                f = op.frame_at(t)
                f.predict_time_us, f.device_stamp_ns = t * 1e6, time.time_ns()
                hs.send_tracking(tracking_payload(f, exact=False))
                time.sleep(1 / 90)
        except OSError:
            pass
        hs.close()

    th = threading.Thread(target=headset, daemon=True)
    th.start()
    try:
        summary = ControlLoop(pipe).run(4.0)
    finally:
        stop.set()
        th.join(5)
    assert summary["stop_reason"] == "duration reached"
    for side in ("left", "right"):
        arm = summary["control_modes"]["arms"][side]
        assert arm["engaged_s"] > 1.0, arm
        assert arm["position_error_mm_mean"] < 10.0, arm
    assert summary["xr"]["profile"] == "pico" and set(summary["xr"]["bad_input"]) <= {"superseded"}
