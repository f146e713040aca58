"""XR fan-out over Zenoh: ``publish: {xr: NAME}`` and XR source ``remote``, on loopback only.

Sessions listen on tcp/127.0.0.1 port 0 (read back from the session), connect explicitly, multicast
scouting off. Nothing waits by sleeping: every wait is on a condition (a frame arrived, a clock
probe answered) with a generous timeout, and publishing repeats until the first frame is in.
"""

from __future__ import annotations

import sys
import threading
import time

import fakes
import msgspec
import numpy as np
import pytest

from xrtk import xrframe
from xrtk.devices.xrobotoolkit.emulator import full_frame
from xrtk.errors import ConfigError, DeviceError
from xrtk.hookspecs import Plugin, hookimpl
from xrtk.interfaces import BuildContext, XRSource
from xrtk.operator import GateSettings, OperatorGate
from xrtk.pipeline import build_pipeline, load_pipeline
from xrtk.plugins.remote import xr as rxr
from xrtk.plugins.remote.clock import ClockProbe, LinkClock
from xrtk.plugins.remote.schema import SCHEMA_VERSION, Codec, Stamper
from xrtk.plugins.remote.session import ZenohSettings, close_session, listening_endpoints, open_session
from xrtk.registry import Registry
from xrtk.types import XRFrame

TIMEOUT_S = 10.0
LISTEN = {"listen": ["tcp/127.0.0.1:0"]}


def _frame(seq: int = 1, recv_ns: int = 0) -> XRFrame:
    """A full frame numbered ``seq``; all in one pose (frames sent faster than real time must not trip
    the receiver's speed check, which would take sections out of them)."""
    f = full_frame(0.5)
    f.seq, f.recv_ns, f.source = seq, recv_ns, "pico"
    return f


def _same_frame(a: XRFrame, b: XRFrame) -> None:
    """Every section and scalar of ``b`` equals ``a``'s (recv_ns aside: it is the receiver's)."""
    assert (a.input_mode, a.app_focus, a.device_stamp_ns, a.predict_time_us, a.seq, a.source) == (
        b.input_mode,
        b.app_focus,
        b.device_stamp_ns,
        b.predict_time_us,
        b.seq,
        b.source,
    )
    assert a.head is not None and b.head is not None
    assert np.array_equal(a.head.pose.to_array(), b.head.pose.to_array()) and a.head.status == b.head.status
    for side in ("left", "right"):
        ca, cb = a.controller(side), b.controller(side)
        assert ca is not None and cb is not None
        assert np.array_equal(ca.pose.to_array(), cb.pose.to_array())
        assert np.array_equal(ca.axis, cb.axis)
        for name in ("axis_click", "grip", "trigger", "primary", "secondary", "menu"):
            assert getattr(ca, name) == getattr(cb, name), name
        ha, hb = a.hand(side), b.hand(side)
        assert ha is not None and hb is not None
        for name in ("poses", "flags", "radii"):
            assert np.array_equal(getattr(ha, name), getattr(hb, name)), name
            assert not getattr(hb, name).flags.writeable
        assert (ha.active, ha.scale, ha.fresh, ha.updated_ns) == (
            hb.active,
            hb.scale,
            hb.fresh,
            hb.updated_ns,
        )
    assert a.body is not None and b.body is not None
    for name in (
        "poses",
        "linear_velocity",
        "linear_acceleration",
        "angular_velocity",
        "angular_acceleration",
    ):
        assert np.array_equal(getattr(a.body, name), getattr(b.body, name)), name
    assert np.array_equal(a.body.timestamps, b.body.timestamps)
    assert a.trackers.keys() == b.trackers.keys() and len(a.trackers) == 3
    for sn, ta in a.trackers.items():
        tb = b.trackers[sn]
        assert np.array_equal(ta.pose.to_array(), tb.pose.to_array())
        assert np.array_equal(ta.velocity, tb.velocity) and np.array_equal(ta.acceleration, tb.acceleration)


# --- the message alone ---------------------------------------------------------------------------
def test_a_frame_round_trips_through_its_message_with_every_section():
    f = _frame(7, recv_ns=123)
    f.left = xrframe.controller(f.left.pose, f.left.axis, True, 0.5, 0.25, True, False, True, what="left")
    codec = Codec(rxr.XRFrameMessage)
    msg = codec.decode(codec.encode(Stamper("pub").stamp(rxr.frame_message(f, 456))))
    assert isinstance(msg, rxr.XRFrameMessage)
    assert (msg.recv_mono_ns, msg.sent_mono_ns, msg.v) == (123, 456, SCHEMA_VERSION)
    g = rxr.message_frame(msg, 999)
    assert g.recv_ns == 999
    _same_frame(f, g)


def _encoded(f: XRFrame, stamper: Stamper, sent: int = 0, **change) -> bytes:
    msg = stamper.stamp(rxr.frame_message(f, sent or f.recv_ns))
    for k, v in change.items():
        setattr(msg, k, v)
    return Codec(rxr.XRFrameMessage).encode(msg)


def _offline_source(offset_ns: int | None = 0, **settings) -> rxr.RemoteXRSource:
    """A remote source fed through receive(); publisher 'pub' runs ``offset_ns`` ahead of us (a probe
    of zero round trip: the offset exactly; None: never probed)."""
    src = rxr.RemoteXRSource(rxr.RemoteXRSettings(key="arm", **settings), BuildContext())
    src.probe = ClockProbe(None, "test/clock")  # never started: the test adds its probes
    if offset_ns is not None:
        src.probe.add("pub", 1000, 1000 + offset_ns, 1000)
    return src


def test_garbage_old_versions_non_finite_and_bad_sizes_are_dropped_and_counted():
    src = _offline_source()
    st = Stamper("pub")
    good = _frame(1, recv_ns=5_000_000)
    nan_pose = np.array(good.left.pose.to_array())
    nan_pose[0] = np.nan
    bad = [
        b"garbage",
        b"",
        msgspec.msgpack.encode({"kind": "xr-frame", "v": SCHEMA_VERSION + 1, "sender": "pub"}),
        _encoded(good, st, v=SCHEMA_VERSION + 1),
        _encoded(good, st, left=rxr.WireController(nan_pose.tobytes(), b"\0" * 16, 0.0, 0.0, 0)),
        _encoded(good, st, left=rxr.WireController(b"\0" * 8, b"\0" * 16, 0.0, 0.0, 0)),
        _encoded(good, st, predict_time_us=float("inf")),
        _encoded(good, st, head=rxr.WireHead(np.array([0, 1.6, 0, 0, 0, 0, 2.0]).tobytes(), 3)),
        _encoded(good, st, recv_mono_ns="soon"),
    ]
    why = []
    for payload in bad:
        assert src.receive(payload, 6_000_000) is None
        why.append(src.codec.last_error)
    assert src.latest() is None
    dropped = src.codec.report()["dropped"]
    assert dropped["malformed"] == 3 and dropped["version"] == 2 and dropped["invalid"] == 4
    assert "left.pose: holds a value that is not finite" in why[4]
    assert "left.pose: 8 bytes, expected 7 numbers" in why[5]
    assert "head.pose: a quaternion that is not a unit one" in why[7]
    assert src.receive(_encoded(good, st), 6_000_000) is not None  # the link still works


def test_frames_out_of_order_or_from_a_second_publisher_are_dropped():
    src = _offline_source(switch_after_s=0.5)
    assert src.probe is not None and src.probe.add("other", 1000, 1000, 1000)
    pub, other = Stamper("pub"), Stamper("other")
    first, second = _encoded(_frame(1, 1000), pub), _encoded(_frame(2, 2000), pub)
    assert src.receive(second, 10_000) is not None
    assert src.receive(first, 11_000) is None  # older seq
    assert src.receive(second, 12_000) is None  # repeated
    assert src.drops.get("stale") == 2
    assert src.receive(_encoded(_frame(3, 3000), other), 13_000) is None
    assert src.drops.get("other_publisher") == 1
    later = 13_000 + int(0.6e9)  # the first publisher silent for longer than switch_after_s
    assert src.receive(_encoded(_frame(4, 4000), other), later) is not None
    assert src.health()["publisher"] == "other"


def test_frames_before_the_first_clock_answer_are_dropped_as_unsynced():
    src = _offline_source(offset_ns=None)
    assert src.receive(_encoded(_frame(1, 1000), Stamper("pub")), 2000) is None
    assert src.drops.get("unsynced") == 1


def test_plausibility_limits_apply_to_received_frames():
    src = _offline_source()
    f = _frame(1, 1000)
    far = xrframe.pose((100.0, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0), "left")
    f.left = xrframe.controller(far, what="left")
    got = src.receive(_encoded(f, Stamper("pub")), 2000)
    assert got is not None and got.left is None and got.right is not None
    assert src.health()["implausible"] == {"position": 1}


def test_a_received_frame_is_aged_on_the_receivers_clock():
    # the publisher's clock reads 7 s more than ours: its stamps are moved onto ours
    src = _offline_source(offset_ns=7_000_000_000)
    got = src.receive(_encoded(_frame(1, recv_ns=7_000_000_000 + 50_000), Stamper("pub")), 90_000)
    assert got is not None and got.recv_ns == 50_000


def test_the_watchdog_sees_the_age_the_frame_had_at_the_publisher_plus_the_link():
    """A frame 80 ms old when the publisher (whose clock reads 7 s more) sent it, then 30 ms on the link:
    110 ms old, so the receiving pipeline's operator gate (max_xr_age_s 0.1) holds; 20 ms sooner it
    would have been fresh."""
    src = _offline_source(offset_ns=7_000_000_000)
    now = [1_000_000_000]
    gate = OperatorGate(GateSettings(max_xr_age_s=0.1), clock=lambda: now[0])
    recv_pub = 7_000_000_000 + now[0] - 110_000_000  # reached the publisher 110 ms before our now
    got = src.receive(_encoded(_frame(1, recv_pub), Stamper("pub"), sent=recv_pub + 80_000_000), now[0])
    assert got is not None
    assert gate.age_s(got) == pytest.approx(0.110) and gate.fresh(got) is False
    now[0] -= 20_000_000  # had it arrived 20 ms sooner
    assert gate.fresh(got)


def test_the_link_clock_brackets_the_offset_and_never_makes_a_frame_younger():
    lc = LinkClock(window=4)
    assert not lc.synced
    true_offset = 5_000  # the sender's clock reads 5 us more than ours
    # probes: (t1, one-way out, one-way back) on our clock; the sender stamps at t1 + out
    for t1, out, back in [(0, 300, 100), (10_000, 50, 900), (20_000, 400, 400)]:
        t2 = t1 + out + true_offset
        assert lc.add(t1, t2, t1 + out + back)
    lo, hi = lc.interval_ns
    assert lo <= true_offset <= hi
    assert hi - lo == lc.uncertainty_ns <= lc.min_rtt_ns
    sender_stamp = 1_000_000 + true_offset  # taken at our 1_000_000
    assert lc.to_local(sender_stamp) <= 1_000_000  # never later than the truth: ages never too young
    assert 1_000_000 - lc.to_local(sender_stamp) <= lc.uncertainty_ns
    assert not lc.add(5, 0, 4)  # a reply before its query


# --- over Zenoh on loopback ----------------------------------------------------------------------
class _FakeHeadset(XRSource):
    """An XR source whose newest frame the test sets."""

    live = False

    def __init__(self, settings=None, ctx=None):
        self.frame: XRFrame | None = None

    def latest(self) -> XRFrame | None:
        return self.frame


@pytest.fixture
def publisher_session():
    s = open_session(ZenohSettings(**LISTEN))
    try:
        yield s, listening_endpoints(s)[0]
    finally:
        close_session(s)


def _connecting(endpoint: str) -> BuildContext:
    spec = load_pipeline(
        text=f"xr: {{type: remote, key: arm}}\nrobot: {{type: fake-robot}}\nzenoh: {{connect: [{endpoint}]}}\n",
        registry=_registry(),
    )
    return BuildContext(spec=spec)


def _registry() -> Registry:
    reg = Registry()
    reg.register(fakes, name="tests:fakes", distribution="tests", version="0")
    reg.register(rxr, name="xrtk:remote-xr", distribution="xrtk", version="test")
    return reg


def _publish_until_received(pub: rxr.XRPublisher, sources: list[rxr.RemoteXRSource], frames) -> list[XRFrame]:
    """Publish frames one at a time until every source holds one (frames sent before a subscriber
    matched, or before its clock probe was answered, are lost by design)."""
    for f in frames:
        pub.publish(f)
        got = [s.wait_frame(None, 0.05) for s in sources]
        if all(g is not None for g in got):
            return got
    raise AssertionError(f"not every source received a frame: {[s.health() for s in sources]}")


def test_a_published_frame_reaches_two_subscribers_intact(publisher_session):
    session, endpoint = publisher_session
    pub = rxr.XRPublisher(session, rxr.xr_key(ZenohSettings(), "arm"))
    sources = [rxr.RemoteXRSource(rxr.RemoteXRSettings(key="arm"), _connecting(endpoint)) for _ in range(2)]
    try:
        for s in sources:
            s.connect()
        for s in sources:
            assert s.probe is not None and s.probe.wait_synced(pub.sender, TIMEOUT_S)
        now = time.monotonic_ns()
        frames = [_frame(i, now) for i in range(1, 400)]
        got = _publish_until_received(pub, sources, frames)
        for g in got:
            _same_frame(next(f for f in frames if f.seq == g.seq), g)
        for s in sources:
            h = s.health()
            assert h["accepted"] >= 1 and h["schema"]["dropped"] == dict.fromkeys(h["schema"]["dropped"], 0)
            assert h["clock"]["publishers"][pub.sender]["synced"]
    finally:
        for s in sources:
            s.close()
        pub.close()


def test_ages_across_clocks_stay_true_end_to_end(publisher_session):
    """The publisher's clock runs 7 s ahead of the real one, the receiver's 3 s behind: the frame's
    age on the receiver's clock is the true age (never less, more by at most the probe uncertainty)."""
    session, endpoint = publisher_session
    pub_clock = lambda: time.monotonic_ns() + 7_000_000_000  # noqa: E731
    rx_clock = lambda: time.monotonic_ns() - 3_000_000_000  # noqa: E731
    pub = rxr.XRPublisher(session, rxr.xr_key(ZenohSettings(), "arm"), clock=pub_clock)
    src = rxr.RemoteXRSource(rxr.RemoteXRSettings(key="arm"), _connecting(endpoint), clock=rx_clock)
    age_ns = 40_000_000  # each frame is 40 ms old when the publisher gets it
    try:
        src.connect()
        assert src.probe is not None and src.probe.wait_synced(pub.sender, TIMEOUT_S)
        arrived_real: dict[int, int] = {}  # seq -> real time the headset's message arrived
        frames = []
        for i in range(1, 400):
            arrived_real[i] = time.monotonic_ns() - age_ns
            frames.append(_frame(i, arrived_real[i] + 7_000_000_000))  # on the publisher's clock
        (got,) = _publish_until_received(pub, [src], frames)
        before = time.monotonic_ns()
        age = rx_clock() - got.recv_ns
        after = time.monotonic_ns()
        lc = src.probe.clock(pub.sender)
        assert lc is not None
        assert age >= before - arrived_real[got.seq]  # never younger than the truth
        assert age <= after - arrived_real[got.seq] + lc.uncertainty_ns
        assert src.health()["age_at_send_us"]["count"] >= 1
    finally:
        src.close()
        pub.close()


def test_a_pipeline_with_publish_wraps_its_xr_source_and_publishes(publisher_session):
    session, endpoint = publisher_session
    reg = _registry()
    reg.register(sys.modules[__name__], name="tests:headset", distribution="tests", version="0")
    spec = load_pipeline(
        text=(
            "xr: {type: test-headset}\nrobot: {type: fake-robot}\npublish: {xr: arm}\n"
            f"zenoh: {{connect: [{endpoint}]}}\n"
        ),
        registry=reg,
    )
    pipe = build_pipeline(spec)
    assert isinstance(pipe.xr, rxr.PublishedXRSource)
    src = rxr.RemoteXRSource(rxr.RemoteXRSettings(key="arm"), BuildContext())
    src.attach(session)  # the receiving side on the listening session
    try:
        pipe.xr.connect()
        assert src.probe is not None and src.probe.wait_synced(pipe.xr.publisher.sender, TIMEOUT_S)
        inner, sent = pipe.xr.inner, {}
        for i in range(1, 400):
            inner.frame = sent[i] = _frame(i, time.monotonic_ns())
            assert pipe.xr.latest() is inner.frame  # the loop's view is unchanged
            if src.wait_frame(None, 0.05) is not None:
                break
        got = src.latest()
        assert got is not None
        _same_frame(sent[got.seq], got)
        assert pipe.xr.health()["publish"]["sent"] >= 1
    finally:
        src.close()
        pipe.xr.close()


@hookimpl
def xrtk_xr_sources():
    """This module as a plugin: the fake headset."""
    return [Plugin("test-headset", _FakeHeadset, fakes.FakeRobotSettings, "a headset the test drives")]


def test_publish_names_are_checked_with_their_location():
    reg = _registry()
    spec = load_pipeline(
        text="xr: {type: remote, key: arm}\nrobot: {type: fake-robot}\npublish: {xr: a/b}\n", registry=reg
    )
    with pytest.raises(ConfigError, match=r"<pipeline>:3:\d+ publish\.xr: .*'a/b' is not a plain name"):
        build_pipeline(spec)
    with pytest.raises(ConfigError, match="key"):
        load_pipeline(text="xr: {type: remote}\nrobot: {type: fake-robot}\n", registry=reg)


class _BrokenHeadset(_FakeHeadset):
    def connect(self):
        raise DeviceError("cannot listen on 0.0.0.0:63901: in use")


def test_a_failed_connect_of_the_wrapped_source_leaves_nothing_open():
    spec = load_pipeline(
        text="xr: {type: remote, key: x}\nrobot: {type: fake-robot}\nzenoh: {listen: [tcp/127.0.0.1:0]}\n",
        registry=_registry(),
    )
    src = rxr.PublishedXRSource(_BrokenHeadset(), "arm", BuildContext(spec=spec))
    with pytest.raises(DeviceError, match="in use"):
        src.connect()  # the loop never closes a device whose connect() failed
    assert src.publisher is None and src._session is None
    assert not [t for t in threading.enumerate() if t.name.startswith("xrtk-publish-")]
