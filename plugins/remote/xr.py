"""XR fan-out over Zenoh: a pipeline publishes the XR frames it gets, XR source ``remote`` takes them.

One headset can so drive several robot processes or machines (two arms on two PCs mirroring, a
recorder on a third). The pipeline with the headset writes ``publish: {xr: NAME}``; every other one
writes ``xr: {type: remote, key: NAME}``; both need a ``zenoh:`` section that links them
(:mod:`xrtk.plugins.remote.session`).

**Publishing** (:class:`PublishedXRSource`) wraps the pipeline's XR source: each new frame the loop
takes from it (``latest()``) is handed to a publisher thread through a one-frame slot (the loop
pays an identity test and a notify, ~2 us); that thread encodes and puts it on ``PREFIX/NAME/xr``
(congestion control DROP, express: a slow link loses frames, it never blocks or queues them). A
frame that is replaced in the slot before it was sent is counted (``superseded``).

**The message** is the remote schema's envelope (:mod:`xrtk.plugins.remote.schema`: version,
``seq``, sender) with kind ``xr-frame`` (:class:`XRFrameMessage`): every section of the
:class:`~xrtk.types.XRFrame` (head, controllers, hands, body, trackers, the scalars), arrays as raw
little-endian buffers, plus two stamps of the publisher's monotonic clock: ``recv_mono_ns`` (when the
frame reached the publisher, i.e. the frame's own ``recv_ns``) and ``sent_mono_ns``.

**Frame age end to end.** The receiver puts the frame's receive time on its own clock through the
link clock (:mod:`xrtk.plugins.remote.clock`: the offset between the publisher's clock and ours,
probed over the link, taken on the safe side), so the operator gate's ``clock() - recv_ns`` is the
age since the headset's message reached the first xrtk process, transit included, never younger
than the truth (older by at most the probe's round-trip uncertainty). Frames that arrive before the
first probe answered are dropped (``unsynced``). ``health()`` reports the publisher-side age at
send and the transit on the link clock.

**Checks on receipt** (each drop counted, never applied): the schema's (another version, malformed,
non-finite, wrong array sizes: :class:`~xrtk.plugins.remote.schema.Codec`), order (a ``seq`` not newer
than the last accepted from that publisher: ``stale``), one publisher at a time (frames of another
publisher on the same key are dropped until the current one was silent for ``switch_after_s``:
``other_publisher``), unit quaternions (within the headset decoder's tolerance: the message is refused)
and the plausibility limits (:mod:`xrtk.plausibility`, as for a headset).
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import msgspec
import numpy as np

from xrtk import xrframe
from xrtk.errors import ConfigError
from xrtk.hookspecs import Plugin, hookimpl
from xrtk.interfaces import BuildContext, XRSource
from xrtk.plausibility import KINDS as IMPLAUSIBLE_KINDS
from xrtk.plausibility import KindCounter, PlausibilityChecker, PlausibilityLimits
from xrtk.plugins.remote import session as zs
from xrtk.plugins.remote.clock import ClockServer, LinkReceiver, SenderFollower
from xrtk.plugins.remote.schema import Codec, Message, Stamper, pack
from xrtk.settings import setting, validate
from xrtk.stats import LatencyHistogram
from xrtk.types import BODY_JOINT_COUNT, HAND_JOINT_COUNT, XRFrame

log = logging.getLogger("xrtk.remote.xr")

Clock = Callable[[], int]
_I64 = np.dtype("<i8")
_HAND_POSES = HAND_JOINT_COUNT * 7
_BODY_POSES = BODY_JOINT_COUNT * 7
_BODY_VECTORS = BODY_JOINT_COUNT * 3

# controller buttons as bits of WireController.buttons
_BUTTONS = ("axis_click", "primary", "secondary", "menu")
#: how far from 1 a quaternion's norm may be (the headset decoder's default ``quat_tolerance``)
QUAT_TOLERANCE = 0.02


# --- the message ---------------------------------------------------------------------------------
class WireHead(msgspec.Struct, array_like=True, frozen=True):
    pose: bytes  # 7 float64: x, y, z, qx, qy, qz, qw
    status: int


class WireController(msgspec.Struct, array_like=True, frozen=True):
    pose: bytes  # 7 float64
    axis: bytes  # 2 float64
    grip: float
    trigger: float
    buttons: int  # bit i = _BUTTONS[i]


class WireHand(msgspec.Struct, array_like=True, frozen=True):
    poses: bytes  # 26 x 7 float64
    flags: bytes  # 26 int64
    radii: bytes  # 26 float64
    active: bool
    scale: float
    fresh: bool
    updated_ns: int


class WireBody(msgspec.Struct, array_like=True, frozen=True):
    poses: bytes  # 24 x 7 float64
    linear_velocity: bytes  # 24 x 3 float64 each
    linear_acceleration: bytes
    angular_velocity: bytes
    angular_acceleration: bytes
    timestamps: bytes  # 24 int64


class WireTracker(msgspec.Struct, array_like=True, frozen=True):
    serial: str
    pose: bytes  # 7 float64
    velocity: bytes  # 6 float64: linear + angular
    acceleration: bytes  # 6 float64


class XRFrameMessage(Message, tag="xr-frame"):
    """One :class:`~xrtk.types.XRFrame` (publisher -> every ``remote`` XR source on the key).

    ``recv_mono_ns`` / ``sent_mono_ns`` are the publisher's ``time.monotonic_ns()`` when the frame
    reached it and when it was sent; ``frame_seq`` and ``source`` are the frame's own.
    """

    recv_mono_ns: int
    sent_mono_ns: int
    frame_seq: int = 0
    source: str = ""
    input_mode: int = 1
    app_focus: bool = True
    device_stamp_ns: int = 0
    predict_time_us: float = 0.0
    head: WireHead | None = None
    left: WireController | None = None
    right: WireController | None = None
    left_hand: WireHand | None = None
    right_hand: WireHand | None = None
    body: WireBody | None = None
    trackers: list[WireTracker] = msgspec.field(default_factory=list)

    def check(self) -> None:
        """Every array of the right size, every number finite, every quaternion a unit one (one
        vectorised pass over the whole frame; the slow search for the culprit only on failure)."""
        poses, others, ints = self._buffers()
        for buf, n, what in (*poses, *others, *ints):
            if len(buf) != n * 8:
                raise ValueError(f"{what}: {len(buf)} bytes, expected {n} numbers")
        scalars = [self.predict_time_us]
        scalars += [v for c in (self.left, self.right) if c is not None for v in (c.grip, c.trigger)]
        scalars += [h.scale for h in (self.left_hand, self.right_hand) if h is not None]
        numbers = np.frombuffer(b"".join(buf for buf, _, _ in (*poses, *others)), dtype="<f8")
        if not (np.isfinite(numbers).all() and all(map(math.isfinite, scalars))):
            raise ValueError(f"{self._nonfinite(poses, others)}: holds a value that is not finite")
        q = numbers[: sum(n for _, n, _ in poses)].reshape(-1, 7)[:, 3:]
        off = np.abs(np.einsum("ij,ij->i", q, q) - 1.0) > 2 * QUAT_TOLERANCE  # |q|^2 - 1 ~ 2 (|q| - 1)
        if off.any():
            raise ValueError(
                f"{self._row_owner(poses, int(np.argmax(off)))}: a quaternion that is not a unit one"
            )

    def _buffers(self) -> tuple[list, list, list]:
        """(pose buffers, rows of 7), (other float buffers), (int64 buffers): (bytes, count, name) each."""
        poses: list[tuple[bytes, int, str]] = []
        others: list[tuple[bytes, int, str]] = []
        ints: list[tuple[bytes, int, str]] = []
        if self.head is not None:
            poses.append((self.head.pose, 7, "head.pose"))
        for side in ("left", "right"):
            c = getattr(self, side)
            if c is not None:
                poses.append((c.pose, 7, f"{side}.pose"))
                others.append((c.axis, 2, f"{side}.axis"))
            h = getattr(self, f"{side}_hand")
            if h is not None:
                poses.append((h.poses, _HAND_POSES, f"{side}_hand.poses"))
                others.append((h.radii, HAND_JOINT_COUNT, f"{side}_hand.radii"))
                ints.append((h.flags, HAND_JOINT_COUNT, f"{side}_hand.flags"))
        b = self.body
        if b is not None:
            poses.append((b.poses, _BODY_POSES, "body.poses"))
            for name in (
                "linear_velocity",
                "linear_acceleration",
                "angular_velocity",
                "angular_acceleration",
            ):
                others.append((getattr(b, name), _BODY_VECTORS, f"body.{name}"))
            ints.append((b.timestamps, BODY_JOINT_COUNT, "body.timestamps"))
        for t in self.trackers:
            poses.append((t.pose, 7, f"tracker {t.serial}.pose"))
            others += [
                (t.velocity, 6, f"tracker {t.serial}.velocity"),
                (t.acceleration, 6, f"tracker {t.serial}.acceleration"),
            ]
        return poses, others, ints

    def _nonfinite(self, poses: list, others: list) -> str:
        for buf, _, what in (*poses, *others):
            if not np.isfinite(np.frombuffer(buf, dtype="<f8")).all():
                return what
        return "a scalar (predict_time_us, grip, trigger or hand scale)"

    @staticmethod
    def _row_owner(poses: list, row: int) -> str:
        for _, n, what in poses:
            if row < n // 7:
                return what
            row -= n // 7
        return "a pose"


def _ints(buf: bytes, n: int, what: str) -> np.ndarray:
    """The int64 array of ``buf`` (read-only); ValueError when it is not ``n`` numbers."""
    if len(buf) != n * 8:
        raise ValueError(f"{what}: {len(buf)} bytes, expected {n} int64")
    return np.frombuffer(buf, dtype=_I64)


def _f(buf: bytes, shape: tuple[int, ...]) -> np.ndarray:
    """The read-only float64 view of a checked buffer."""
    return np.frombuffer(buf, dtype="<f8").reshape(shape)


def _pose_bytes(p: Any) -> bytes:
    return np.concatenate([p.position, p.quaternion]).astype("<f8", copy=False).tobytes()


def _i64(a: np.ndarray) -> bytes:
    return np.ascontiguousarray(a, dtype=_I64).tobytes()


def frame_message(frame: XRFrame, sent_mono_ns: int) -> XRFrameMessage:
    """The message of ``frame`` (the envelope's seq/sender are the stamper's business)."""

    def controller(c: Any) -> WireController | None:
        if c is None:
            return None
        bits = sum(1 << i for i, name in enumerate(_BUTTONS) if getattr(c, name))
        return WireController(_pose_bytes(c.pose), pack(c.axis) or b"", float(c.grip), float(c.trigger), bits)

    def hand(h: Any) -> WireHand | None:
        if h is None:
            return None
        return WireHand(
            pack(h.poses) or b"",
            _i64(h.flags),
            pack(h.radii) or b"",
            h.active,
            h.scale,
            h.fresh,
            h.updated_ns,
        )

    b = frame.body
    body = None
    if b is not None:
        body = WireBody(
            *(
                pack(a) or b""
                for a in (
                    b.poses,
                    b.linear_velocity,
                    b.linear_acceleration,
                    b.angular_velocity,
                    b.angular_acceleration,
                )
            ),
            _i64(b.timestamps),
        )
    return XRFrameMessage(
        recv_mono_ns=frame.recv_ns,
        sent_mono_ns=sent_mono_ns,
        frame_seq=frame.seq,
        source=frame.source,
        input_mode=frame.input_mode,
        app_focus=frame.app_focus,
        device_stamp_ns=frame.device_stamp_ns,
        predict_time_us=frame.predict_time_us,
        head=None if frame.head is None else WireHead(_pose_bytes(frame.head.pose), frame.head.status),
        left=controller(frame.left),
        right=controller(frame.right),
        left_hand=hand(frame.left_hand),
        right_hand=hand(frame.right_hand),
        body=body,
        trackers=[
            WireTracker(sn, _pose_bytes(t.pose), pack(t.velocity) or b"", pack(t.acceleration) or b"")
            for sn, t in frame.trackers.items()
        ],
    )


def message_frame(msg: XRFrameMessage, recv_ns: int) -> XRFrame:
    """The frame of a checked message, its ``recv_ns`` set to ``recv_ns`` (the receiver's clock).
    Arrays are read-only views of the message's buffers (no copy)."""

    def controller(c: WireController | None, what: str) -> Any:
        if c is None:
            return None
        bits = {name: bool(c.buttons >> i & 1) for i, name in enumerate(_BUTTONS)}
        return xrframe.controller(
            xrframe.pose7(_f(c.pose, (7,)), what),
            _f(c.axis, (2,)),
            grip=c.grip,
            trigger=c.trigger,
            what=what,
            **bits,
        )

    def hand(h: WireHand | None, what: str) -> Any:
        if h is None:
            return None
        return xrframe.hand(
            _f(h.poses, (HAND_JOINT_COUNT, 7)),
            _ints(h.flags, HAND_JOINT_COUNT, what),
            _f(h.radii, (HAND_JOINT_COUNT,)),
            active=h.active,
            scale=h.scale,
            fresh=h.fresh,
            updated_ns=h.updated_ns,
            what=what,
        )

    b = msg.body
    body = None
    if b is not None:
        vec = (BODY_JOINT_COUNT, 3)
        body = xrframe.body(
            _f(b.poses, (BODY_JOINT_COUNT, 7)),
            _f(b.linear_velocity, vec),
            _f(b.linear_acceleration, vec),
            _f(b.angular_velocity, vec),
            _f(b.angular_acceleration, vec),
            _ints(b.timestamps, BODY_JOINT_COUNT, "body.timestamps"),
        )
    return xrframe.frame(
        head=None
        if msg.head is None
        else xrframe.head(xrframe.pose7(_f(msg.head.pose, (7,)), "head"), msg.head.status),
        left=controller(msg.left, "left"),
        right=controller(msg.right, "right"),
        left_hand=hand(msg.left_hand, "left_hand"),
        right_hand=hand(msg.right_hand, "right_hand"),
        body=body,
        trackers=[
            xrframe.tracker(
                t.serial,
                xrframe.pose7(_f(t.pose, (7,)), t.serial),
                _f(t.velocity, (6,)),
                _f(t.acceleration, (6,)),
            )
            for t in msg.trackers
        ],
        input_mode=msg.input_mode,
        app_focus=msg.app_focus,
        device_stamp_ns=msg.device_stamp_ns,
        predict_time_us=msg.predict_time_us,
        recv_ns=recv_ns,
        seq=msg.frame_seq,
        source=msg.source,
    )


# --- publishing ----------------------------------------------------------------------------------
def xr_key(settings: zs.ZenohSettings, name: str) -> str:
    """The key the XR frames of ``name`` travel on (``PREFIX/NAME/xr``; probes on ``.../xr/clock``)."""
    return zs.key(settings, name, "xr")


class XRPublisher:
    """Puts the frames handed to :meth:`offer` on ``key`` from its own thread (the caller never waits
    for the network), and answers clock probes on ``key/clock``. One frame is pending at most: a
    newer one replaces it (``superseded``)."""

    def __init__(self, session: Any, key: str, clock: Clock = time.monotonic_ns):
        import zenoh

        self.key = key
        self._clock = clock
        self._stamper = Stamper()
        self._codec = Codec(XRFrameMessage, name=key)
        self._pub = session.declare_publisher(
            key, congestion_control=zenoh.CongestionControl.DROP, express=True
        )
        self._clock_server = ClockServer(session, f"{key}/clock", self._stamper, clock)
        self._cv = threading.Condition()
        self._pending: XRFrame | None = None
        self._stop = False
        self.offered = 0
        self.sent = 0
        self.superseded = 0
        self.failed = 0
        self.put_cost = LatencyHistogram()  # encode + put, on the publisher thread
        self._thread = threading.Thread(target=self._run, name=f"xrtk-publish-{key}", daemon=True)
        self._thread.start()

    @property
    def sender(self) -> str:
        return self._stamper.sender

    def offer(self, frame: XRFrame) -> None:
        """Hand over a frame; never blocks."""
        with self._cv:
            if self._pending is not None:
                self.superseded += 1
            self._pending = frame
            self.offered += 1
            self._cv.notify()

    def _run(self) -> None:
        while True:
            with self._cv:
                while self._pending is None and not self._stop:
                    self._cv.wait()
                if self._stop:
                    return
                frame, self._pending = self._pending, None
            self.publish(frame)

    def publish(self, frame: XRFrame) -> None:
        """Encode and put one frame now (on the caller's thread)."""
        t0 = self._clock()
        try:
            payload = self._codec.encode(self._stamper.stamp(frame_message(frame, t0)))
            self._pub.put(payload)
        except Exception as exc:  # noqa: BLE001 - a frame that cannot be sent is lost, the next one may go
            self.failed += 1
            if self.failed == 1:
                log.warning(
                    "publishing XR frames on %s failed: %s (further failures only counted)", self.key, exc
                )
            return
        self.sent += 1
        self.put_cost.add(self._clock() - t0)

    def close(self) -> None:
        with self._cv:
            self._stop = True
            self._cv.notify_all()
        if self._thread.is_alive():
            self._thread.join(timeout=2.0)
        zs.undeclare_all([self._clock_server, self._pub])

    def summary(self) -> dict[str, Any]:
        return {
            "key": self.key,
            "sender": self.sender,
            "offered": self.offered,
            "sent": self.sent,
            "superseded": self.superseded,
            "failed": self.failed,
            "put_us": self.put_cost.summary_us(),
        }


class PublishedXRSource(XRSource):
    """The pipeline's XR source, unchanged, whose new frames are also published (``publish: {xr: NAME}``).

    ``latest()`` returns what the wrapped source returns; a frame not seen before is offered to the
    :class:`XRPublisher` (two comparisons and a notify on the loop thread). Other attributes are the
    wrapped source's (read through).
    """

    def __init__(self, inner: XRSource, name: str, ctx: BuildContext, clock: Clock = time.monotonic_ns):
        self.inner = inner
        self.name = name
        self.live = inner.live
        self.signals_frames = inner.signals_frames  # the loop's sync: xr (docs/latency.md)
        self._ctx = ctx
        self._clock = clock
        self._settings = zs.zenoh_settings(ctx)
        self.key = xr_key(self._settings, name)
        self._session: Any = None
        self.publisher: XRPublisher | None = None
        self._published: dict[str, Any] = {}  # the closed publisher's summary
        self._last: XRFrame | None = None

    def __getattr__(self, attr: str) -> Any:  # only called for attributes this wrapper lacks
        if attr == "inner":
            raise AttributeError(attr)
        return getattr(self.inner, attr)

    def connect(self) -> None:
        self._session = zs.shared_session(self._settings, zs.base_dir(self._ctx))
        try:
            self.publisher = XRPublisher(self._session, self.key, self._clock)
            log.info("publishing XR frames on %s (%s)", self.key, self._settings.endpoints())
            self.inner.connect()
        except BaseException:
            self.close()  # a device whose connect() failed is never closed by the loop
            raise

    def latest(self) -> XRFrame | None:
        return self._offered(self.inner.latest())

    def _offered(self, f: XRFrame | None) -> XRFrame | None:
        """``f``, offered to the publisher when it is new."""
        if f is not None and f is not self._last and self.publisher is not None:
            self._last = f
            self.publisher.offer(f)
        return f

    def wait_frame(self, after: XRFrame | None, timeout_s: float) -> XRFrame | None:
        """The wrapped source's wait (a ``sync: xr`` loop), its new frame published like ``latest()``'s."""
        return self._offered(self.inner.wait_frame(after, timeout_s))

    def release_headset(self) -> str | None:
        return self.inner.release_headset()

    def close(self) -> None:
        try:
            self.inner.close()
        finally:
            pub, self.publisher = self.publisher, None
            if pub is not None:
                pub.close()
                self._published = pub.summary()  # the run summary is made after close
            session, self._session = self._session, None
            zs.release_session(session)

    def health(self) -> dict[str, Any]:
        h = dict(self.inner.health())
        h["publish"] = self.publisher.summary() if self.publisher is not None else self._published
        return h


@dataclass
class PublishSettings:
    """What a pipeline publishes for other pipelines (section ``publish:``; needs a ``zenoh:`` link)."""

    xr: str = setting(
        doc="publish every XR frame this pipeline gets under this NAME (others read it: xr: {type: remote, key: NAME})"
    )

    def __post_init__(self) -> None:
        if not self.xr or any(c in self.xr for c in "*$?#/"):
            raise ValueError(f"xr: {self.xr!r} is not a plain name (no '/', no wildcards)")


def publish_settings(ctx: BuildContext) -> PublishSettings:
    """The validated ``publish:`` section of the pipeline ``ctx`` was built from (file:line:col errors)."""
    located = ctx.spec.located if ctx.spec is not None else None
    data = located.data.get("publish") if located is not None and isinstance(located.data, dict) else None
    if located is None or data is None:
        raise ConfigError("publish: no publish: section in this pipeline")
    return validate(PublishSettings, located, ("publish",), data)


def published(inner: XRSource, ctx: BuildContext) -> XRSource:
    """What the pipeline builds for ``publish: {xr: NAME}`` (:func:`xrtk.pipeline.build_pipeline`)."""
    return PublishedXRSource(inner, publish_settings(ctx).xr, ctx)


# --- receiving -----------------------------------------------------------------------------------
#: reasons the remote XR source drops a message itself (beside the schema's: Codec.dropped)
XR_DROPS = {
    "stale": "frames not newer than the last one accepted from their publisher (reordered or repeated)",
    "unsynced": "frames that arrived before the publisher answered a clock probe (their age is unknown)",
    "other_publisher": "frames of a second publisher on the key while the first one is still publishing",
    "implausible": "frames the plausibility limits refused as a whole (timestamps)",
    "internal_error": "exceptions inside xrtk while taking one frame (that frame is dropped; a bug: please report)",
}


@dataclass
class RemoteXRSettings:
    """XR frames published by another pipeline (``publish: {xr: NAME}``) over the ``zenoh:`` link."""

    key: str = setting(doc="the NAME the other pipeline publishes under (its publish: {xr: NAME})")
    switch_after_s: float = setting(
        0.5,
        "frames of a second publisher on the key are refused until the current one was silent this long",
        min=0.0,
    )
    clock_period_s: float = setting(
        0.5, "how often the publisher's clock is probed (frame ages across machines)", min=0.05, max=10.0
    )
    limits: PlausibilityLimits = setting(
        factory=PlausibilityLimits, doc="plausibility limits on the received values (docs/xr-protocol.md)"
    )

    def __post_init__(self) -> None:
        if not self.key or any(c in self.key for c in "*$?#/"):
            raise ValueError(f"key: {self.key!r} is not a plain name (no '/', no wildcards)")


class RemoteXRSource(LinkReceiver, XRSource):
    """XR source ``remote``: the newest frame published on ``PREFIX/KEY/xr``, checked, its age kept.

    ``clock`` (monotonic ns) is the receiver's clock; the loop's gate must use the same one.
    """

    live = True
    signals_frames = True

    def __init__(
        self, settings: RemoteXRSettings, ctx: BuildContext | None = None, clock: Clock = time.monotonic_ns
    ):
        self.settings = settings
        self._ctx = ctx
        self._clock = clock
        self._zenoh = zs.zenoh_settings(ctx)
        self.key = xr_key(self._zenoh, settings.key)
        self.codec = Codec(XRFrameMessage, name=f"remote XR source {self.key}")
        self.drops = KindCounter(XR_DROPS, log, f"remote XR source {self.key}", quiet=frozenset({"unsynced"}))
        self.implausible = KindCounter(IMPLAUSIBLE_KINDS, log, f"remote XR source {self.key}: implausible")
        self.checker = PlausibilityChecker(settings.limits, self.implausible)
        self._lock = threading.Lock()
        self._latest: XRFrame | None = None
        self.follower = SenderFollower(settings.switch_after_s)
        self.accepted = 0
        self.age_at_send = LatencyHistogram()  # publisher: sent - recv (its clock)
        self.transit = LatencyHistogram()  # our arrival - the send, on the link clock (upper bound)
        self.arrived = threading.Condition(self._lock)

    def receive(self, payload: bytes, now_ns: int) -> XRFrame | None:
        """Check one received message (arrived at ``now_ns``) and make it the newest frame; returns the
        frame, or None when it was dropped (counted)."""
        msg = self.codec.decode(payload)
        if not isinstance(msg, XRFrameMessage):
            return None
        with self._lock:
            follower = self.follower
            switching = msg.sender != follower.sender
            why = follower.check(msg.sender, msg.seq, now_ns)
            if why:
                self.drops.add(
                    why, f"{msg.sender}: seq {msg.seq} (following {follower.sender} at {follower.last_seq})"
                )
                return None
            if switching:
                self.checker.reset()
            lc = self.probe.clock(msg.sender) if self.probe is not None else None
            if lc is None:
                self.drops.add("unsynced", f"publisher {msg.sender}")
                return None
            frame = message_frame(msg, lc.to_local(msg.recv_mono_ns))
            checked = self.checker.check(frame)
            if checked is None:
                self.drops.add("implausible")
                return None
            follower.accepted(msg.seq, now_ns)
            self._latest = checked
            self.accepted += 1
            self.age_at_send.add(msg.sent_mono_ns - msg.recv_mono_ns)
            self.transit.add(now_ns - lc.to_local(msg.sent_mono_ns))
            self.arrived.notify_all()
            return checked

    def latest(self) -> XRFrame | None:
        return self._latest

    def wait_frame(self, after: XRFrame | None, timeout_s: float) -> XRFrame | None:
        """The newest frame once it is not ``after``, waiting at most ``timeout_s`` (then the newest as
        it is); woken by each accepted frame (:attr:`signals_frames`: a ``sync: xr`` loop ticks on them)."""
        with self.arrived:
            self.arrived.wait_for(lambda: self._latest is not None and self._latest is not after, timeout_s)
            return self._latest

    def health(self) -> dict[str, Any]:
        return {
            "key": self.key,
            "publisher": self.follower.sender,
            "accepted": self.accepted,
            "schema": self.codec.report(),
            "dropped": self.drops.snapshot(),
            "implausible": self.implausible.snapshot(),
            "clock": self.probe.summary() if self.probe is not None else {},
            "age_at_send_us": self.age_at_send.summary_us(),
            "transit_us": self.transit.summary_us(),
        }


@hookimpl
def xrtk_xr_sources() -> list[Plugin]:
    return [
        Plugin(
            "remote",
            RemoteXRSource,
            RemoteXRSettings,
            "XR frames another pipeline publishes (publish: {xr: NAME}) over Zenoh, their age kept end to end",
            requires=("zenoh",),
        )
    ]
