"""Building XR frames: the one place that knows the layout of an :class:`~xrtk.types.XRFrame`.

Every XR source builds the frames it publishes with these functions (the pico/quest decoder, the
synthetic operator, replay, the official SDK wrapper, the dataset replay). Each one checks the
shape of every array it is given (:class:`FrameLayoutError`, a ``ValueError`` naming the section
and the field) and makes it read-only, so one frame can be handed to every tick, to each control
mode and to the recorder's packer thread without a copy.

**Lifetime.** A source publishes a frame and never changes it again; ``XRSource.latest()`` hands
the same object to every tick until a newer frame arrives, and the recorder's packer thread reads
it later. Frames are read-only for everyone else:

* every array (poses, axes, hand poses/flags/radii, body arrays, tracker velocities) refuses
  in-place writes (``pose.position += offset`` raises ``ValueError: assignment destination is
  read-only``): compute into new arrays (``pose.position + offset``, ``np.array(hand.poses)``);
* attributes are not enforced (the section classes are plain slotted dataclasses, and a source
  fills and prunes a frame before publishing it): never reassign an attribute of a frame or of one
  of its sections (``frame.left = None``, ``frame.left.pose = p``, ``frame.trackers.pop(sn)``).
  ``tests/test_xr_frames.py`` runs the shipped pipelines and checks that no consumer does;
* data kept past the tick: keep the frame itself (it never changes) or a copy of what you need.

**Arrays are handed over, not copied.** An ``ndarray`` of the expected dtype (float64; int64 for
hand flags and body stamps) and shape becomes read-only in place; anything else (lists, float32)
is converted into a new array. ``Pose`` objects given to a section are handed over the same way
(kept, their arrays frozen). A view shares its base's memory: the
base must not be written afterwards either (the decoder makes its number buffers read-only first).

**Layout** (the headset's own orders, spec section 3): a pose is 7 numbers ``x, y, z, qx, qy, qz,
qw`` (metres, unit quaternion); a hand 26 joints (``HAND_JOINT_NAMES``) of poses, flags and radii;
the body 24 joints (``BODY_JOINT_NAMES``), whose wire rows ``va`` are linear velocity + linear
acceleration and ``wva`` angular velocity + angular acceleration (:func:`body_from_wire`,
:func:`body_to_wire`); a motion tracker's ``velocity`` is linear + angular velocity and its
``acceleration`` linear + angular acceleration (its wire ``va`` / ``wva``).
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any

import numpy as np

from xrtk.types import (
    BODY_JOINT_COUNT,
    HAND_JOINT_COUNT,
    INPUT_CONTROLLERS,
    BodyState,
    ControllerState,
    HandState,
    HeadState,
    Pose,
    TrackerState,
    XRFrame,
)

POSE_SIZE = 7  # x, y, z, qx, qy, qz, qw
HAND_POSES = (HAND_JOINT_COUNT, POSE_SIZE)
BODY_POSES = (BODY_JOINT_COUNT, POSE_SIZE)
BODY_VECTORS = (BODY_JOINT_COUNT, 3)
#: the sections of a frame by name (``tracker <serial>`` for each motion tracker)
SECTIONS = ("head", "left", "right", "left_hand", "right_hand", "body")

_F64 = np.dtype(np.float64)
_I64 = np.dtype(np.int64)


class FrameLayoutError(ValueError):
    """An array of the wrong shape (or not numbers) given to the frame builder."""


def array(value: Any, shape: tuple[int, ...], what: str, field: str, dtype: np.dtype = _F64) -> np.ndarray:
    """``value`` as a read-only array of ``shape`` and ``dtype`` (an ndarray of both is frozen in
    place, anything else converted); :class:`FrameLayoutError` names ``what.field`` otherwise."""
    if type(value) is not np.ndarray or value.dtype is not dtype or value.shape != shape:
        value = _converted(value, shape, what, field, dtype)
    if value.flags.writeable:  # views of a frozen buffer (the decoder's) are read-only already
        value.setflags(write=False)
    return value


def _converted(value: Any, shape: tuple[int, ...], what: str, field: str, dtype: np.dtype) -> np.ndarray:
    try:
        a = np.array(value, dtype=dtype)
    except (TypeError, ValueError, OverflowError) as exc:
        raise FrameLayoutError(f"{what}.{field}: {exc}") from None
    if a.shape != shape:
        raise FrameLayoutError(f"{what}.{field}: shape {a.shape}, expected {shape}")
    return a


def _zeros(shape: tuple[int, ...], dtype: np.dtype = _F64) -> np.ndarray:
    a = np.zeros(shape, dtype=dtype)
    a.setflags(write=False)
    return a


def pose(position: Any, quaternion: Any, what: str = "pose") -> Pose:
    """A pose with read-only ``position`` (3,) and ``quaternion`` (4,) (x, y, z, w)."""
    return Pose(array(position, (3,), what, "position"), array(quaternion, (4,), what, "quaternion"))


def pose7(values: Any, what: str = "pose") -> Pose:
    """A pose from 7 numbers x, y, z, qx, qy, qz, qw (the headset's pose string order)."""
    a = array(values, (POSE_SIZE,), what, "pose")
    return Pose(a[:3], a[3:])


def _sealed(p: Pose, what: str) -> Pose:
    """A Pose made elsewhere, handed over: its arrays checked and frozen (converted ones replace
    the originals in the same object)."""
    pos, q = p.position, p.quaternion
    if (  # the common case inline (once per pose of every frame)
        type(pos) is np.ndarray
        and type(q) is np.ndarray
        and pos.dtype is _F64
        and q.dtype is _F64
        and pos.shape == (3,)
        and q.shape == (4,)
    ):
        if pos.flags.writeable:
            pos.setflags(write=False)
        if q.flags.writeable:
            q.setflags(write=False)
        return p
    p.position = array(pos, (3,), what, "position")
    p.quaternion = array(q, (4,), what, "quaternion")
    return p


def head(p: Pose, status: int = 0) -> HeadState:
    """The headset's pose and its tracking ``status`` (passed through as the headset sends it)."""
    return HeadState(_sealed(p, "head"), int(status))


def controller(
    p: Pose,
    axis: Any = (0.0, 0.0),
    axis_click: bool = False,
    grip: float = 0.0,
    trigger: float = 0.0,
    primary: bool = False,
    secondary: bool = False,
    menu: bool = False,
    what: str = "controller",
) -> ControllerState:
    """One controller: pose, joystick ``axis`` (x, y), analog ``grip``/``trigger``, buttons
    (``primary`` X/A, ``secondary`` Y/B). Ranges are the plausibility checker's business."""
    return ControllerState(
        _sealed(p, what),
        array(axis, (2,), what, "axis"),
        bool(axis_click),
        float(grip),
        float(trigger),
        bool(primary),
        bool(secondary),
        bool(menu),
    )


def hand(
    poses: Any,
    flags: Any,
    radii: Any = None,
    *,
    active: bool,
    scale: float = 1.0,
    fresh: bool = True,
    updated_ns: int = 0,
    what: str = "hand",
) -> HandState:
    """26 hand joints: ``poses`` (26, 7), ``flags`` (26,) int64 bit masks, ``radii`` (26,) metres
    (None: not measured, zeros). ``fresh`` False marks a repeated (stale) sample."""
    return HandState(
        array(poses, HAND_POSES, what, "poses"),
        array(flags, (HAND_JOINT_COUNT,), what, "flags", _I64),
        _zeros((HAND_JOINT_COUNT,)) if radii is None else array(radii, (HAND_JOINT_COUNT,), what, "radii"),
        bool(active),
        float(scale),
        bool(fresh),
        int(updated_ns),
    )


def body(
    poses: Any,
    linear_velocity: Any = None,
    linear_acceleration: Any = None,
    angular_velocity: Any = None,
    angular_acceleration: Any = None,
    timestamps: Any = None,
) -> BodyState:
    """24 body joints: ``poses`` (24, 7), velocities and accelerations (24, 3) each, ``timestamps``
    (24,) int64; those left None are zeros (not recorded)."""

    def vectors(value: Any, field: str) -> np.ndarray:
        return _zeros(BODY_VECTORS) if value is None else array(value, BODY_VECTORS, "body", field)

    return BodyState(
        array(poses, BODY_POSES, "body", "poses"),
        vectors(linear_velocity, "linear_velocity"),
        vectors(linear_acceleration, "linear_acceleration"),
        vectors(angular_velocity, "angular_velocity"),
        vectors(angular_acceleration, "angular_acceleration"),
        _zeros((BODY_JOINT_COUNT,), _I64)
        if timestamps is None
        else array(timestamps, (BODY_JOINT_COUNT,), "body", "timestamps", _I64),
    )


def body_from_wire(poses: Any, va: Any, wva: Any, timestamps: Any) -> BodyState:
    """The body from the headset's rows (spec 3.7): ``va`` (24, 6) linear velocity + linear
    acceleration, ``wva`` (24, 6) angular velocity + angular acceleration."""
    va = array(va, (BODY_JOINT_COUNT, 6), "body", "va")
    wva = array(wva, (BODY_JOINT_COUNT, 6), "body", "wva")
    return BodyState(  # the halves of frozen (24, 6) arrays are frozen (24, 3) arrays
        array(poses, BODY_POSES, "body", "poses"),
        va[:, :3],
        va[:, 3:],
        wva[:, :3],
        wva[:, 3:],
        array(timestamps, (BODY_JOINT_COUNT,), "body", "timestamps", _I64),
    )


def body_to_wire(b: BodyState) -> tuple[np.ndarray, np.ndarray]:
    """The inverse of :func:`body_from_wire`: (va, wva), (24, 6) each."""
    return (
        np.concatenate([b.linear_velocity, b.linear_acceleration], axis=1),
        np.concatenate([b.angular_velocity, b.angular_acceleration], axis=1),
    )


def tracker(serial: str, p: Pose, velocity: Any = None, acceleration: Any = None) -> TrackerState:
    """A PICO motion tracker: pose, ``velocity`` (6,) linear + angular, ``acceleration`` (6,)
    linear + angular (the wire's ``va`` / ``wva``); None: zeros."""
    what = f"tracker {serial}"
    return TrackerState(
        str(serial),
        _sealed(p, what),
        _zeros((6,)) if velocity is None else array(velocity, (6,), what, "velocity"),
        _zeros((6,)) if acceleration is None else array(acceleration, (6,), what, "acceleration"),
    )


def frame(
    *,
    head: HeadState | None = None,
    left: ControllerState | None = None,
    right: ControllerState | None = None,
    left_hand: HandState | None = None,
    right_hand: HandState | None = None,
    body: BodyState | None = None,
    trackers: Iterable[TrackerState] = (),
    input_mode: int = INPUT_CONTROLLERS,
    app_focus: bool = True,
    device_stamp_ns: int = 0,
    predict_time_us: float = 0.0,
    recv_ns: int = 0,
    seq: int = 0,
    source: str = "",
) -> XRFrame:
    """A frame from sections made by the functions above (trackers keyed by their serial)."""
    _expect("head", head, HeadState)
    _expect("left", left, ControllerState)
    _expect("right", right, ControllerState)
    _expect("left_hand", left_hand, HandState)
    _expect("right_hand", right_hand, HandState)
    _expect("body", body, BodyState)
    return XRFrame(
        head,
        left,
        right,
        left_hand,
        right_hand,
        body,
        {t.serial: t for t in trackers},
        int(input_mode),
        bool(app_focus),
        int(device_stamp_ns),
        float(predict_time_us),
        int(recv_ns),
        int(seq),
        source,
    )


def _expect(name: str, section: object, cls: type) -> None:
    if section is not None and not isinstance(section, cls):
        raise FrameLayoutError(f"{name}: a {type(section).__name__}, expected a {cls.__name__}")


def without(f: XRFrame, section: str) -> None:
    """Take one section (a name of :data:`SECTIONS`, or ``tracker <serial>``) out of a frame that
    is being built (never out of a published one)."""
    if section.startswith("tracker "):
        f.trackers.pop(section[len("tracker ") :], None)
    elif section in SECTIONS:
        setattr(f, section, None)
    else:
        raise KeyError(f"no section {section!r}; sections: {', '.join(SECTIONS)}, tracker <serial>")
