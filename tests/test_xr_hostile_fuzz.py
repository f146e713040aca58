"""Bounded, seeded fuzzing of the headset link: hostile traffic never reaches a control mode.

Two parts: the decoder alone on a few thousand hostile payloads (no network), then the server on
loopback with several hostile clients flooding while one good headset (the emulator) keeps
streaming. The traffic comes from :mod:`xr_hostile` so later tests (a robot, a recording) can
reuse it. Seeds are fixed: a failure replays exactly.
"""

from __future__ import annotations

import threading
import time

import numpy as np
import xr_hostile
from test_xr_frames import frame_arrays

from xrtk.devices.synthetic import SyntheticOperator, SyntheticSettings
from xrtk.devices.xrobotoolkit.decode import TrackingDecoder
from xrtk.devices.xrobotoolkit.emulator import HeadsetEmulator
from xrtk.devices.xrobotoolkit.encode import tracking_payload
from xrtk.devices.xrobotoolkit.framing import FrameParser
from xrtk.devices.xrobotoolkit.server import ServerSettings
from xrtk.devices.xrobotoolkit.source import PicoSource
from xrtk.plausibility import PlausibilityLimits, problems
from xrtk.settings import from_dict
from xrtk.types import XRFrame

SEED = 20260
LIMITS = PlausibilityLimits()


def frame_violations(f: XRFrame, limits: PlausibilityLimits = LIMITS) -> list[str]:
    """Everything wrong with a frame a control mode could be handed: out of range, not finite, not
    unit quaternions, ints beyond int64, writable arrays."""
    out = [f"{s}: {k}" for s, k in problems(f, limits)]
    poses = []
    if f.head is not None:
        poses.append(f.head.pose.to_array()[None])
    for c in (f.left, f.right):
        if c is not None:
            poses.append(c.pose.to_array()[None])
            if not np.isfinite([c.grip, c.trigger, *c.axis]).all():
                out.append("controller scalar not finite")
    for h in (f.left_hand, f.right_hand):
        if h is not None:
            poses.append(h.poses)
            if not (np.isfinite(h.radii).all() and np.isfinite(h.scale) and h.flags.dtype == np.int64):
                out.append("hand scalars")
    if f.body is not None:
        poses.append(f.body.poses)
    poses += [t.pose.to_array()[None] for t in f.trackers.values()]
    for p in poses:
        if not np.isfinite(p).all():
            out.append("pose not finite")
        elif np.abs(np.linalg.norm(p[:, 3:], axis=1) - 1.0).max() > 0.02:
            out.append("quaternion not unit")
    if not all(-(2**63) <= v < 2**63 for v in (f.device_stamp_ns, f.input_mode, f.seq)):
        out.append("int beyond int64")
    if any(a.flags.writeable for a in frame_arrays(f).values()):
        out.append("writable array")
    return out


def test_the_decoder_survives_thousands_of_hostile_payloads():
    rng = np.random.default_rng(SEED)
    dec = TrackingDecoder()
    parser = FrameParser()
    kinds: dict[str, int] = {}
    frames = 0
    for kind, data in xr_hostile.hostile_traffic(rng, 3000):
        kinds[kind] = kinds.get(kind, 0) + 1
        for fr in parser.feed(data):  # whatever framing survives goes to the decoder
            msg = dec.decode_payload(fr.payload, time.monotonic_ns())
            if msg.frame is not None:
                frames += 1
                assert frame_violations(msg.frame) == [], kind
    # every family was tried, and the bad ones were counted rather than passed on
    assert sum(kinds.values()) == 3000 and len(kinds) > 40
    assert frames > 100
    seen = set(dec.bad.snapshot()) | set(dec.implausible.snapshot())
    assert {"json", "nesting", "bad_number", "number", "position", "grip"} <= seen, seen
    assert "internal_error" not in seen


def good_headset(port: int, stop: threading.Event, sent: list[int]) -> HeadsetEmulator:
    """The good headset: identifies first, then streams the synthetic operator until ``stop``."""
    op = SyntheticOperator(SyntheticSettings(engage_at_s=0.0, cycle_s=60.0, engaged_s=50.0))
    hs = HeadsetEmulator("127.0.0.1", port, serial="GOOD").connect()

    def run() -> None:
        t0 = time.monotonic()
        k = 0
        while not stop.is_set():
            t = time.monotonic() - t0
            f = op.frame_at(t)
            f.predict_time_us, f.device_stamp_ns = t * 1e6, time.time_ns()
            try:
                hs.send_tracking(tracking_payload(f, exact=False))
                if k % 50 == 0:
                    hs.heartbeat()
            except OSError:
                return
            sent.append(k)
            k += 1
            stop.wait(1 / 200)  # pacing, not synchronisation

    threading.Thread(target=run, name="good-headset", daemon=True).start()
    return hs


def _pico_source() -> PicoSource:
    settings = {
        "bind": "127.0.0.1",
        "port": 0,
        "discovery": False,
        "rtt_interval_s": 0.0,
        "max_connections": 16,
    }
    return PicoSource(from_dict(ServerSettings, settings), None)


def _read_like_the_loop(src: PicoSource, done: threading.Event) -> list[XRFrame]:
    """Every new frame ``latest()`` returns until ``done`` is set, polled as the control loop does."""
    seen: list[XRFrame] = []
    last = None
    while not done.wait(0.002):
        f = src.latest()
        if f is not None and f is not last:
            seen.append(f)
            last = f
    return seen


def test_hostile_clients_never_drive_and_never_cut_the_good_headset_off():
    src = _pico_source()
    published: dict[str, list[XRFrame]] = {}  # every frame each headset published, in order
    src.server.on_frame = lambda sn, f: published.setdefault(sn, []).append(f)
    src.connect()
    stop = threading.Event()
    sent: list[int] = []
    hs = good_headset(src.port, stop, sent)
    try:
        assert wait_until(lambda: src.health()["selected"] == "GOOD")
        good_conn = src.server._by_serial["GOOD"]
        done = threading.Event()
        result = {}

        def attack() -> None:
            result["kinds"] = xr_hostile.flood(src.port, SEED, 1600, clients=4)
            done.set()

        threading.Thread(target=attack, name="flood").start()
        seen = _read_like_the_loop(src, done)
        n_sent = len(sent)
        assert wait_until(lambda: len(sent) > n_sent + 5)  # the good headset is still streaming
        f = src.latest()
        assert f is not None and (not seen or f is not seen[-1])
        seen.append(f)
        running, cut_off = src.server.running, hs.peer_closed.is_set()
        same_socket = src.server._by_serial.get("GOOD") is good_conn and not good_conn.closed
    finally:
        stop.set()
        health = src.health()
        src.close()
        hs.close()
    assert sum(result["kinds"].values()) == 1600
    assert running and not cut_off and same_socket  # the server thread is up, the good socket never closed
    assert health["selected"] == "GOOD" and health["accepted"] > 4
    assert any(h["serial"] == "GOOD" and h["driving"] for h in health["headsets"])
    assert "internal_error" not in health["bad_input"] and "heartbeat_timeout" not in health["bad_input"]
    good_ids = {id(x) for x in published["GOOD"]}
    assert len(seen) >= 2 and all(id(x) in good_ids for x in seen)  # latest() only ever gave GOOD's frames
    assert [(x.seq, frame_violations(x)) for x in published["GOOD"] if frame_violations(x)] == []
    hostile = [x for sn, fs in published.items() if sn != "GOOD" for x in fs]
    assert all(frame_violations(x) == [] for x in hostile)  # listed, never driving, and still checked


def wait_until(pred, timeout: float = 10.0) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(0.005)
    return bool(pred())
