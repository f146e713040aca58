"""The messages xrtk processes exchange over Zenoh: one versioned schema, checked on receipt.

Every message is a :class:`Message` (a ``msgspec.Struct``) encoded as a MessagePack map. The
envelope, common to every kind:

============  ===========================================================================================
``kind``      the message kind (the tag: ``command``, ``state``, ``description``, ``release``, ...)
``v``         :data:`SCHEMA_VERSION`; a message of another version is refused (counted, one clear log line)
``seq``       the sender's sequence number for this kind, from 1, +1 per message (receivers drop older ones)
``sent_ns``   ``time.time_ns()`` when sent (wall clock: an age across machines is as good as their clocks)
``sender``    the sending session's id (random per process: tells two operators apart)
============  ===========================================================================================

Arrays travel as raw little-endian float64 buffers (:func:`pack` / :func:`unpack`), not as lists.
:class:`Codec` decodes with every check: the envelope first (so another version is named as such,
not reported as garbage), then the kind's fields and types, then the kind's own :meth:`Message.check`
(finite numbers, array lengths). Whatever fails is dropped and counted by reason in
:attr:`Codec.dropped`, never handed on. :class:`Freshness` keeps only messages newer than the last one
accepted from the same sender. Version history: 1 = this module.
"""

from __future__ import annotations

import dataclasses
import logging
import time
import uuid
from pathlib import Path
from typing import Any, Union

import msgspec
import numpy as np

from xrtk.types import (
    ArmDescription,
    HandDescription,
    MimicJoint,
    RobotDescription,
    RobotState,
)

SCHEMA_VERSION = 1
#: reasons a received message is dropped (keys of :attr:`Codec.dropped`)
DROP_REASONS = ("malformed", "version", "kind", "invalid", "stale")
_F64 = np.dtype("<f8")

log = logging.getLogger("xrtk.remote")


def new_sender_id() -> str:
    """A fresh id for one session (12 hex digits)."""
    return uuid.uuid4().hex[:12]


def pack(a: np.ndarray | None) -> bytes | None:
    """A float64 array as its raw little-endian buffer (None stays None)."""
    if a is None:
        return None
    return np.ascontiguousarray(a, dtype=_F64).tobytes()


def unpack(buf: bytes | None, n: int | None = None, what: str = "array") -> np.ndarray | None:
    """The float64 array of ``buf`` (read-only; None stays None); ValueError when it holds a value that
    is not finite, or not ``n`` numbers."""
    if buf is None:
        return None
    if len(buf) % 8:
        raise ValueError(f"{what}: {len(buf)} bytes is not a whole number of float64")
    a = np.frombuffer(buf, dtype=_F64)
    if n is not None and a.size != n:
        raise ValueError(f"{what}: {a.size} values, expected {n}")
    if not np.isfinite(a).all():
        raise ValueError(f"{what}: holds a value that is not finite")
    return a


class Message(msgspec.Struct, tag_field="kind", kw_only=True):
    """The envelope (see the module docstring); every kind adds its fields."""

    v: int = SCHEMA_VERSION
    seq: int = 0
    sent_ns: int = 0
    sender: str = ""

    def check(self) -> None:
        """Raise ValueError when the fields are unusable (not finite, wrong lengths). Types are msgspec's."""


class Command(Message, tag="command"):
    """Operator -> robot: joint position targets over the robot's ``joint_names``.

    ``epoch`` is the operator's engagement epoch: the served robot applies commands only of the epoch it
    asks for in its state (``State.epoch``) or later; after a hold it asks for one more than it last
    applied, and the operator side moves to that epoch only after resetting its clutches, so motion
    resumes only on a fresh clutch. ``hold`` asks the robot to hold (the operator's e-stop).
    """

    epoch: int
    position: bytes
    base_velocity: bytes | None = None
    hold: bool = False

    def check(self) -> None:
        if self.epoch < 0:
            raise ValueError(f"epoch: {self.epoch} is negative")
        unpack(self.position, None, "position")
        unpack(self.base_velocity, 3, "base_velocity")


class Release(Message, tag="release"):
    """Operator -> robot: this operator stops driving (another may take over at once)."""


class State(Message, tag="state"):
    """Robot -> operators: the measured state and who drives.

    ``driver`` is the sender id of the operator that drives ("" = nobody: the first command of any
    operator takes over); ``epoch`` the engagement epoch the robot accepts next; ``holding`` and
    ``reason`` why it holds (``waiting``: no operator yet, ``timeout``: no valid command for
    ``hold_after_s``, ``link``: the operator's session was lost, ``estop``, ``released``);
    ``applied_seq`` / ``applied_sent_ns`` identify the last command applied (for round trips).
    """

    position: bytes
    velocity: bytes
    effort: bytes | None = None
    base_pose: bytes | None = None
    base_velocity: bytes | None = None
    driver: str = ""
    epoch: int = 0
    holding: bool = True
    reason: str = "waiting"
    applied_seq: int = 0
    applied_sent_ns: int = 0

    def check(self) -> None:
        n = len(self.position) // 8
        unpack(self.position, None, "position")
        unpack(self.velocity, n, "velocity")
        unpack(self.effort, n, "effort")
        unpack(self.base_pose, 3, "base_pose")
        unpack(self.base_velocity, 3, "base_velocity")


class Description(Message, tag="description"):
    """Robot -> operator, answering a query: the :class:`~xrtk.types.RobotDescription`, with the
    kinematic model's text (``urdf_text``, and ``hand_urdf_texts`` per side) instead of local paths.
    ``rate_hz`` is the serve loop's rate; ``schema`` every kind the robot side speaks."""

    name: str
    joint_names: tuple[str, ...]
    lower: list[float]
    upper: list[float]
    velocity_limit: list[float]
    urdf_text: str | None = None
    urdf_name: str = "robot.urdf"
    arms: dict[str, ArmDescription] = {}
    head: tuple[str, str] | None = None
    base: bool = False
    hands: dict[str, HandDescription] = {}
    hand_urdf_texts: dict[str, str] = {}
    mimic: dict[str, MimicJoint] = {}
    home: dict[str, float] = {}
    cameras: tuple[str, ...] = ()
    rate_hz: float = 0.0

    def check(self) -> None:
        n = len(self.joint_names)
        for name in ("lower", "upper", "velocity_limit"):
            values = getattr(self, name)
            if len(values) != n or not np.isfinite(np.asarray(values, dtype=float)).all():
                raise ValueError(f"{name}: expected {n} finite numbers")


class _Envelope(msgspec.Struct):
    """What is read first of every message (unknown fields ignored): its version and kind."""

    v: int = -1
    kind: str = ""
    sender: str = ""


_ENVELOPE = msgspec.msgpack.Decoder(_Envelope)


class Codec:
    """Encodes messages and decodes received ones with every check, counting what it drops.

    ``Codec(Command, Release)`` accepts only those kinds; :meth:`decode` returns the message or None
    (dropped: counted in :attr:`dropped` by reason, with the last reason's text in :attr:`last_error`).
    A message of another schema version is refused with one log line per sender.
    """

    def __init__(self, *kinds: type[Message], name: str = "remote"):
        if not kinds:
            raise ValueError("Codec needs at least one message kind")
        self.kinds = {k.__struct_config__.tag: k for k in kinds}
        self.name = name
        self._decoder = msgspec.msgpack.Decoder(Union[tuple(kinds)])  # noqa: UP007 - a runtime union
        self._encoder = msgspec.msgpack.Encoder()
        self.received = 0
        self.dropped = dict.fromkeys(DROP_REASONS, 0)
        self.last_error = ""
        self._warned: set[tuple[str, str]] = set()

    def encode(self, msg: Message) -> bytes:
        return self._encoder.encode(msg)

    def decode(self, buf: bytes | bytearray | memoryview) -> Message | None:
        """The checked message in ``buf``, or None (dropped and counted)."""
        self.received += 1
        try:
            env = _ENVELOPE.decode(buf)
        except (msgspec.DecodeError, msgspec.ValidationError) as exc:
            return self._drop("malformed", f"not a message of the xrtk remote schema: {exc}")
        if env.v != SCHEMA_VERSION:
            return self._drop(
                "version",
                f"refused a {env.kind or '?'} message of schema v{env.v} from {env.sender or 'a peer'}: this "
                f"side speaks v{SCHEMA_VERSION}; run the same xrtk version on both sides",
                warn=(env.sender, str(env.v)),
            )
        if env.kind not in self.kinds:
            return self._drop("kind", f"unexpected message kind {env.kind!r} on {self.name}")
        try:
            msg: Message = self._decoder.decode(buf)
            msg.check()
        except (msgspec.DecodeError, msgspec.ValidationError) as exc:
            return self._drop("malformed", f"malformed {env.kind} message: {exc}")
        except ValueError as exc:
            return self._drop("invalid", f"invalid {env.kind} message: {exc}")
        return msg

    def count_stale(self) -> None:
        """Count a message the caller drops for its age or order (``dropped['stale']``)."""
        self.dropped["stale"] += 1

    def _drop(self, reason: str, text: str, warn: tuple[str, str] | None = None) -> None:
        self.dropped[reason] += 1
        self.last_error = text
        key = warn or (reason, "")
        if key not in self._warned:  # one line per reason (per sender and version for a version)
            self._warned.add(key)
            log.warning("%s: %s (further ones are only counted)", self.name, text)
        return None

    def report(self) -> dict[str, Any]:
        return {"received": self.received, "dropped": dict(self.dropped), "last_error": self.last_error}


class Freshness:
    """Accepts a message only if it is newer (a higher ``seq``) than the last accepted one of its kind
    from its sender.

    ``max_age_s`` (optional) also refuses messages sent longer ago than that by the wall clock.
    """

    def __init__(self, max_age_s: float | None = None, clock: Any = time.time_ns):
        self.max_age_ns = None if max_age_s is None else int(max_age_s * 1e9)
        self.clock = clock
        self.last: dict[tuple[str, type], int] = {}

    def accept(self, msg: Message) -> bool:
        stream = (msg.sender, type(msg))  # a sender numbers each kind on its own (Stamper)
        if msg.seq <= self.last.get(stream, 0):
            return False
        if self.max_age_ns is not None and self.clock() - msg.sent_ns > self.max_age_ns:
            return False
        self.last[stream] = msg.seq
        return True


class Stamper:
    """Fills the envelope of outgoing messages of one sender: ``seq`` +1 per kind, ``sent_ns``, ``sender``."""

    def __init__(self, sender: str | None = None, clock: Any = time.time_ns):
        self.sender = sender or new_sender_id()
        self.clock = clock
        self._seq: dict[type, int] = {}

    def stamp(self, msg: Message) -> Message:
        n = self._seq.get(type(msg), 0) + 1
        self._seq[type(msg)] = n
        msg.seq, msg.sent_ns, msg.sender = n, self.clock(), self.sender
        return msg


# -- the robot description and state, to and from messages -------------------------------------------


def description_message(desc: RobotDescription, rate_hz: float = 0.0) -> Description:
    """The :class:`Description` of ``desc``, with the text of its URDF (and its hands' own URDFs)."""
    hands, texts = {}, {}
    for side, hand in desc.hands.items():
        if hand.urdf:
            texts[side] = _read_text(hand.urdf)
        hands[side] = dataclasses.replace(hand, urdf=None)
    return Description(
        name=desc.name,
        joint_names=tuple(desc.joint_names),
        lower=[float(x) for x in desc.lower],
        upper=[float(x) for x in desc.upper],
        velocity_limit=[float(x) for x in desc.velocity_limit],
        urdf_text=_read_text(desc.urdf) if desc.urdf else None,
        urdf_name=str(desc.urdf).rsplit("/", 1)[-1] if desc.urdf else "robot.urdf",
        arms=dict(desc.arms),
        head=desc.head,
        base=desc.base,
        hands=hands,
        hand_urdf_texts=texts,
        mimic=dict(desc.mimic),
        home=dict(desc.home),
        cameras=tuple(desc.cameras),
        rate_hz=rate_hz,
    )


def _read_text(path: str) -> str:
    return Path(path).read_text(encoding="utf-8")


def robot_description(msg: Description, urdf: str | None, hand_urdfs: dict[str, str]) -> RobotDescription:
    """The :class:`RobotDescription` of ``msg`` with the model texts written to local files ``urdf`` and
    ``hand_urdfs`` (side -> path) by the caller."""
    return RobotDescription(
        name=msg.name,
        joint_names=tuple(msg.joint_names),
        lower=np.asarray(msg.lower, dtype=float),
        upper=np.asarray(msg.upper, dtype=float),
        velocity_limit=np.asarray(msg.velocity_limit, dtype=float),
        urdf=urdf,
        arms=dict(msg.arms),
        head=msg.head,
        base=msg.base,
        hands={s: dataclasses.replace(h, urdf=hand_urdfs.get(s)) for s, h in msg.hands.items()},
        mimic=dict(msg.mimic),
        home=dict(msg.home),
        cameras=tuple(msg.cameras),
    )


def robot_state(msg: State, joint_names: tuple[str, ...], stamp_ns: int) -> RobotState:
    """The :class:`RobotState` of ``msg`` (``stamp_ns`` on the receiver's monotonic clock)."""
    n = len(joint_names)
    pos = unpack(msg.position, n, "position")
    vel = unpack(msg.velocity, n, "velocity")
    assert pos is not None and vel is not None
    return RobotState(
        joint_names,
        pos.copy(),
        vel.copy(),
        stamp_ns,
        _copy(unpack(msg.effort, n, "effort")),
        _copy(unpack(msg.base_pose, 3, "base_pose")),
        _copy(unpack(msg.base_velocity, 3, "base_velocity")),
    )


def _copy(a: np.ndarray | None) -> np.ndarray | None:
    return None if a is None else a.copy()
