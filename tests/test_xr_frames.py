"""XR frames are read-only: built by ``xrtk.xrframe`` in every XR source, never changed by a consumer."""

from __future__ import annotations

import sys

import numpy as np
import pytest

from xrtk import xrframe
from xrtk.devices.synthetic import SyntheticOperator, SyntheticSettings
from xrtk.devices.xrobotoolkit.decode import TrackingDecoder
from xrtk.devices.xrobotoolkit.emulator import full_frame
from xrtk.devices.xrobotoolkit.encode import tracking_json, tracking_payload
from xrtk.types import BODY_JOINT_COUNT, HAND_JOINT_COUNT, Pose, XRFrame

IDENTITY = [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]


def frame_arrays(f: XRFrame) -> dict[str, np.ndarray]:
    """Every array of a frame, by a readable name."""
    out: dict[str, np.ndarray] = {}
    if f.head is not None:
        out |= {"head.position": f.head.pose.position, "head.quaternion": f.head.pose.quaternion}
    for side in ("left", "right"):
        c, h = f.controller(side), f.hand(side)
        if c is not None:
            out |= {f"{side}.position": c.pose.position, f"{side}.quaternion": c.pose.quaternion}
            out[f"{side}.axis"] = c.axis
        if h is not None:
            out |= {f"{side}_hand.{k}": getattr(h, k) for k in ("poses", "flags", "radii")}
    if f.body is not None:
        for k in ("poses", "linear_velocity", "linear_acceleration", "angular_velocity"):
            out[f"body.{k}"] = getattr(f.body, k)
        out |= {
            "body.angular_acceleration": f.body.angular_acceleration,
            "body.timestamps": f.body.timestamps,
        }
    for sn, t in f.trackers.items():
        out |= {f"{sn}.position": t.pose.position, f"{sn}.quaternion": t.pose.quaternion}
        out |= {f"{sn}.velocity": t.velocity, f"{sn}.acceleration": t.acceleration}
    return out


def assert_read_only(f: XRFrame, sections: int = 1) -> None:
    arrays = frame_arrays(f)
    assert len(arrays) >= sections
    writable = [name for name, a in arrays.items() if a.flags.writeable]
    assert not writable, f"writable arrays in a published {f.source} frame: {writable}"
    for a in arrays.values():
        with pytest.raises(ValueError, match="read-only"):
            a[(0,) * a.ndim] = 1  # the write of a consumer transforming in place


# ---- the builder ---------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "build, message",
    [
        (lambda: xrframe.hand(np.zeros((25, 7)), np.zeros(26), active=True), r"hand.poses: shape \(25, 7\)"),
        (lambda: xrframe.hand(np.zeros((26, 7)), ["a"] * 26, active=True), r"hand.flags: invalid literal"),
        (lambda: xrframe.pose7([0.0] * 6, "head"), r"head.pose: shape \(6,\), expected \(7,\)"),
        (lambda: xrframe.controller(Pose(), axis=(0.0, 0.0, 1.0), what="left"), r"left.axis: shape \(3,\)"),
        (lambda: xrframe.controller(Pose(np.zeros(2))), r"controller.position: shape \(2,\)"),
        (lambda: xrframe.body(np.zeros((24, 7)), np.zeros((24, 4))), r"body.linear_velocity: shape"),
        (
            lambda: xrframe.body_from_wire(np.zeros((24, 7)), np.zeros((24, 6)), np.zeros((23, 6)), None),
            "wva",
        ),
        (lambda: xrframe.tracker("PC01", Pose(), np.zeros(5)), r"tracker PC01.velocity: shape \(5,\)"),
        (lambda: xrframe.frame(left=xrframe.head(Pose())), "left: a HeadState, expected a ControllerState"),
    ],
)
def test_the_builder_names_what_has_the_wrong_shape(build, message):
    with pytest.raises(xrframe.FrameLayoutError, match=message):
        build()


def test_the_builder_hands_arrays_over_and_converts_the_rest():
    poses = np.tile(IDENTITY, (HAND_JOINT_COUNT, 1))
    flags = np.full(HAND_JOINT_COUNT, 15.0)  # floats, as the headset writes them
    h = xrframe.hand(poses, flags, active=True)
    assert h.poses is poses and not poses.flags.writeable  # no copy: frozen in place
    assert h.flags.dtype == np.int64 and (h.flags == 15).all() and flags.flags.writeable  # converted
    assert (h.radii == 0).all() and not h.radii.flags.writeable  # not measured
    p32 = np.array(IDENTITY, dtype=np.float32)
    pose = xrframe.pose7(p32)
    assert pose.position.dtype == np.float64 and p32.flags.writeable
    b = xrframe.body(np.tile(IDENTITY, (BODY_JOINT_COUNT, 1)))
    assert b.timestamps.dtype == np.int64 and not b.linear_velocity.any()
    assert_read_only(xrframe.frame(left=xrframe.controller(pose), left_hand=h, body=b), 10)


def test_body_wire_rows_round_trip():
    rng = np.random.default_rng(3)
    va, wva = rng.normal(size=(24, 6)), rng.normal(size=(24, 6))
    b = xrframe.body_from_wire(np.tile(IDENTITY, (24, 1)), va, wva, np.arange(24))
    assert np.array_equal(b.linear_velocity, va[:, :3]) and np.array_equal(b.angular_acceleration, wva[:, 3:])
    va2, wva2 = xrframe.body_to_wire(b)
    assert np.array_equal(va2, va) and np.array_equal(wva2, wva)


def test_a_section_is_taken_out_by_name():
    f = full_frame()
    sn = next(iter(f.trackers))
    xrframe.without(f, "left_hand")
    xrframe.without(f, f"tracker {sn}")
    assert f.left_hand is None and sn not in f.trackers
    with pytest.raises(KeyError, match="no section 'elbow'"):
        xrframe.without(f, "elbow")


# ---- every source publishes read-only frames -------------------------------------------------------


def _pico():
    return TrackingDecoder().decode_payload(tracking_payload(full_frame()), 1).frame


def _quest():
    return TrackingDecoder(source="quest").decode_payload(tracking_payload(full_frame()), 1).frame


def _stale_hands():
    dec = TrackingDecoder()
    dec.decode_payload(tracking_payload(full_frame(1.0)), 1)
    f = full_frame(1.0)
    f.predict_time_us = 5.0  # same hands, another frame: the hands are stale (their arrays reused)
    out = dec.decode_payload(tracking_payload(f), 2).frame
    assert not out.left_hand.fresh
    return out


def _rejected_quaternion():  # the slow path: one section refused, the rest parsed string by string
    text = tracking_json(full_frame()).replace('"pose":"', '"pose":"x', 1)
    return TrackingDecoder().decode_tracking(text, 1)


def _synthetic():
    return SyntheticOperator(SyntheticSettings()).frame_at(1.5)


def _replay(tmp_path):
    from xrtk.devices.replay import ReplaySettings, ReplaySource

    path = tmp_path / "trackingData_20250101_000000.txt"
    path.write_text(tracking_json(full_frame()) + "\n")
    src = ReplaySource(ReplaySettings(path=str(path), speed=0.0))
    src.connect()
    try:
        return src.latest()
    finally:
        src.close()


def _replay_builtin():
    from xrtk.devices.replay import ReplaySettings, ReplaySource

    src = ReplaySource(ReplaySettings(speed=0.0))
    src.connect()
    try:
        return src.latest()
    finally:
        src.close()


def _sdk(monkeypatch):
    from test_xr_sdk import fake_sdk

    from xrtk.devices.xr_sdk import XRSdkSettings, XRSdkSource

    monkeypatch.setitem(sys.modules, "xrobotoolkit_sdk", fake_sdk())
    src = XRSdkSource(XRSdkSettings())
    src.connect()
    try:
        return src.latest()
    finally:
        src.close()


@pytest.mark.parametrize(
    "make, sections",
    [
        (_pico, 32),  # head 2, controllers 6, hands 6, body 6, 3 trackers 12
        (_quest, 32),
        (_stale_hands, 32),
        (_rejected_quaternion, 30),  # without the head
        (_synthetic, 28),  # 2 trackers
        (_replay, 32),
        (_replay_builtin, 28),
        (_sdk, 24),  # 1 tracker
    ],
    ids=["pico", "quest", "stale-hands", "slow-path", "synthetic", "replay", "replay-builtin", "sdk"],
)
def test_every_xr_source_publishes_read_only_frames(make, sections, request):
    args = [request.getfixturevalue(a) for a in make.__code__.co_varnames[: make.__code__.co_argcount]]
    f = make(*args)
    assert f is not None
    assert_read_only(f, sections)


# ---- no consumer changes a frame ---------------------------------------------------------------------


def fingerprint(o):
    """Everything an object holds, with the identity of every part (a reassigned attribute changes it)."""
    import dataclasses

    if isinstance(o, np.ndarray):
        return ("array", id(o), o.dtype.str, o.shape, o.tobytes())
    if dataclasses.is_dataclass(o):
        return (
            type(o).__name__,
            id(o),
            tuple((f.name, fingerprint(getattr(o, f.name))) for f in dataclasses.fields(o)),
        )
    if isinstance(o, dict):
        return ("dict", id(o), tuple((k, fingerprint(v)) for k, v in o.items()))
    return o


class WatchedOperator:
    """The synthetic operator as a source on the loop's clock: each frame is handed to ``repeat``
    ticks (as a headset slower than the loop), and remembered with its fingerprint."""

    live = False

    def __init__(self, operator: SyntheticOperator, clock, rate_hz: float, repeat: int = 3):
        self.operator, self.clock, self.rate_hz, self.repeat = operator, clock, rate_hz, repeat
        self.calls = 0
        self.handed: list[tuple[XRFrame, tuple]] = []

    def connect(self) -> None:
        pass

    def close(self) -> None:
        pass

    def health(self) -> dict:
        return {}

    def release_headset(self):
        return None

    def latest(self) -> XRFrame:
        if self.calls % self.repeat == 0:
            f = self.operator.frame_at(self.calls / self.rate_hz)
            f.seq, f.recv_ns = self.calls, self.clock()
            self.handed.append((f, fingerprint(f)))
        self.calls += 1
        return self.handed[-1][0]


class FakeClock:
    def __init__(self) -> None:
        self.ns = 1_000_000_000

    def __call__(self) -> int:
        return self.ns


def _wait_for_every_camera(pipe, timeout_s: float = 120.0) -> None:
    """Until each video source delivered an image (what ``await_sources`` waits for in a real run)."""
    import time

    names = {s.name for s in pipe.spec.video_sources}
    deadline = time.monotonic() + timeout_s
    while not names <= set(pipe.video.latest()):
        assert time.monotonic() < deadline, f"no image from {sorted(names - set(pipe.video.latest()))}"
        time.sleep(0.01)  # polling a condition with a generous deadline, not timing anything


@pytest.mark.parametrize(
    "pipeline, overrides",
    [
        ("default", []),  # arm IK with grippers
        ("mobile_dual_arm", []),  # arm IK, head gimbal, base
        ("g1_upper_body", []),  # elbow tasks from the body
        ("allegro_hand", []),  # hand retargeting
        ("record", ["recorder.episode_s=1.0"]),  # the recorder's packer thread reads frames later
    ],
)
def test_no_consumer_changes_a_frame(pipeline, overrides, tmp_path):
    """The control modes, the safety layer and the recorder of the shipped pipelines, over frames
    each handed to three ticks: every frame is exactly as its source built it (values, and every
    part's identity), also after the recorder has packed them."""
    from xrtk.loop import ControlLoop
    from xrtk.pipeline import build_pipeline, load_pipeline

    if pipeline == "record":
        overrides = [*overrides, f"recorder.root={tmp_path / 'dataset'}"]
    pipe = build_pipeline(load_pipeline(pipeline, overrides=["xr.engage_at_s=0.2", *overrides]))
    clock = FakeClock()
    src = WatchedOperator(pipe.xr.operator, clock, pipe.spec.rate_hz)
    pipe.xr = src
    loop = ControlLoop(pipe, clock=clock)
    loop.connect()
    try:
        _wait_for_every_camera(pipe)  # the fake clock runs ahead of the cameras' real time
        for _ in range(round(1.5 * pipe.spec.rate_hz)):
            loop.tick()
            clock.ns += loop.period_ns
    finally:
        loop.close()
    assert len(src.handed) >= 40
    assert loop.gate.seen_frame
    if pipe.recorder is not None:
        assert pipe.recorder.health()["frames_saved"] > 0
    changed = [f.seq for f, fp in src.handed if fingerprint(f) != fp]
    assert not changed, f"frames changed by a consumer: seq {changed[:10]}"
