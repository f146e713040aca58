"""The shipped ``pico`` pipeline driven by a headset played on loopback: the arms engage and follow."""

from __future__ import annotations

import threading
import time


def test_pico_pipeline_follows_a_loopback_headset():
    from xrtk.devices.synthetic import SyntheticOperator, SyntheticSettings
    from xrtk.devices.xrobotoolkit.emulator import HeadsetEmulator
    from xrtk.devices.xrobotoolkit.encode import tracking_payload
    from xrtk.loop import ControlLoop
    from xrtk.pipeline import build_pipeline, load_pipeline

    spec = load_pipeline("pico", ["xr.port=0", "xr.bind=127.0.0.1", "xr.discovery=false"])
    pipe = build_pipeline(spec)
    # grip cycles of 3 s: a watchdog reset on a loaded machine (a stale frame drops the clutch) is
    # followed by a fresh clutch in the next cycle; one 50 s hold would never re-engage (a 120 s hang)
    op = SyntheticOperator(SyntheticSettings(engage_at_s=0.5, cycle_s=3.0, engaged_s=2.0))
    stop = threading.Event()

    def headset():
        # the loop connects the XR source when it starts: its port (ephemeral, bound) is known then
        end = time.monotonic() + 30
        while pipe.xr.port == 0 and not stop.is_set():
            if time.monotonic() > end:
                return
            stop.wait(0.01)
        if stop.is_set():
            return
        hs = HeadsetEmulator("127.0.0.1", pipe.xr.port, serial="PIPE").connect()
        t0 = time.monotonic()
        try:
            while not stop.is_set():
                t = time.monotonic() - t0
                f = op.frame_at(t)
                f.predict_time_us, f.device_stamp_ns = t * 1e6, time.time_ns()
                hs.send_tracking(tracking_payload(f, exact=False))
                stop.wait(1 / 90)  # pacing at the app's rate
        except OSError:
            pass
        hs.close()

    th = threading.Thread(target=headset, daemon=True)
    th.start()
    arms = next(m for m in pipe.modes if hasattr(m, "arms")).arms
    loop = ControlLoop(pipe)
    # stop once both arms followed for 1.5 s of loop time, however long the machine takes to get there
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
    assert xr["profile"] == "pico" and set(xr["bad_input"]) <= {"superseded"} and xr["implausible"] == {}
    assert xr["selected"] == "PIPE" and xr["ever_connected"]
