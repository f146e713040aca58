"""Robot backend ``remote``: drive a robot that ``xrtk serve`` serves, as if it were local.

``robot: {type: remote, key: NAME}`` joins the pipeline's ``zenoh:`` network and asks
``{prefix}/NAME/description`` for the robot's :class:`~xrtk.types.RobotDescription` when the pipeline
is built (the URDF text arrives with it and is written to a private temporary file, so the IK and the
console need no local copy of the model); when nothing answers within ``connect_timeout_s`` the build
fails with one line naming the key and the endpoints. ``connect()`` declares this operator's liveliness
token and waits for the first state; a robot another operator drives refuses it.

``read()`` returns the newest state the robot published. No state for ``link_timeout_s`` counts as a
lost link: logged once, counted in ``health()['link_losses']`` (the robot side holds by itself). The
robot asks for a fresh clutch after every hold (``State.epoch`` one past the last epoch it applied):
:meth:`take_interruption` then reports True once, the control loop resets every control mode and
re-seeds its safety layer from the measured state, and the commands carry the new epoch, so the robot
moves again only when the operator engages afresh. ``close()`` releases the robot for other operators.
"""

from __future__ import annotations

import logging
import shutil
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from xrtk.capabilities import Interruptible
from xrtk.errors import DeviceError
from xrtk.hookspecs import Plugin, hookimpl
from xrtk.interfaces import BuildContext, RobotBackend
from xrtk.plugins.remote import schema
from xrtk.plugins.remote.session import (
    base_dir,
    key,
    release_session,
    shared_session,
    undeclare_all,
    zenoh_settings,
)
from xrtk.settings import setting
from xrtk.types import RobotCommand, RobotDescription, RobotState

log = logging.getLogger("xrtk.remote.robot")
#: how long ``close()`` waits for the robot to confirm the release
RELEASE_WAIT_S = 1.0


@dataclass
class RemoteRobotSettings:
    """A robot served by ``xrtk serve`` elsewhere (the endpoints are in the pipeline's ``zenoh:``)."""

    key: str = setting(doc="the served robot's name (its serve.key; by default its pipeline's name)")
    connect_timeout_s: float = setting(
        5.0, "wait this long for the served robot's description and first state", min=0.1, max=120.0
    )
    link_timeout_s: float = setting(
        0.25, "no state from the robot for this long: the link counts as lost (reported)", min=0.02
    )


class RemoteRobot(RobotBackend, Interruptible):
    """The operator side of a served robot (see the module docstring)."""

    def __init__(self, settings: RemoteRobotSettings, ctx: BuildContext | None = None):
        self.settings = settings
        self.zenoh = zenoh_settings(ctx)
        self.name = settings.key
        self.full_key = key(self.zenoh, settings.key)
        self.rate_hz = ctx.rate_hz if ctx is not None else 0.0
        self.stamper = schema.Stamper()
        self.sender = self.stamper.sender
        self.codec = schema.Codec(schema.Description, schema.State, name=f"robot {settings.key}")
        self._cmd_codec = schema.Codec(schema.Command, schema.Release)
        self._fresh = schema.Freshness()
        self._lock = threading.Lock()
        self._got_state = threading.Event()
        self._state_msg: schema.State | None = None
        self._state_recv_ns = 0
        self._state: RobotState | None = None
        self._decl: list[Any] = []
        self._pub: Any = None
        self._tmp: Path | None = None
        self.epoch = 0
        self.link_lost = False
        self._reengage = False  # this side saw the link back, or another robot process
        self.counts = {
            "commands_sent": 0,
            "states_received": 0,
            "link_losses": 0,
            "interruptions": 0,
            "lagging_reads": 0,
        }
        self._last_sent_seq = 0
        self._refused_logged = False
        self._session = shared_session(self.zenoh, base_dir(ctx))
        try:
            self._desc = self._fetch_description()
        except BaseException:
            self.close()
            raise

    # -- the description (at build time) -------------------------------------------------------
    def _fetch_description(self) -> RobotDescription:
        deadline = time.monotonic() + self.settings.connect_timeout_s
        selector = f"{self.full_key}/description"
        while True:
            left = deadline - time.monotonic()
            for reply in self._session.get(selector, timeout=max(min(left, 0.5), 0.05)):
                if reply.ok is None:
                    continue
                msg = self.codec.decode(reply.ok.payload.to_bytes())
                if isinstance(msg, schema.Description):
                    return self._description(msg)
                if self.codec.dropped["version"]:
                    raise DeviceError(f"robot {self.name!r} ({self.full_key}): {self.codec.last_error}")
                raise DeviceError(
                    f"robot {self.name!r}: the description from {self.full_key} is unusable: {self.codec.last_error}"
                )
            if time.monotonic() >= deadline:
                raise DeviceError(
                    f"robot {self.name!r}: nothing serves {self.full_key} (waited "
                    f"{self.settings.connect_timeout_s:g} s; zenoh: {self.zenoh.endpoints()}); start "
                    "`xrtk serve` there, or check zenoh.connect and the key"
                )

    def _description(self, msg: schema.Description) -> RobotDescription:
        if self.rate_hz and msg.rate_hz and abs(self.rate_hz - msg.rate_hz) > 0.01 * msg.rate_hz:
            # the robot side limits velocity per write of its own period: commands must come at its rate
            raise DeviceError(
                f"robot {self.name!r}: served at {msg.rate_hz:g} Hz, this pipeline runs at "
                f"{self.rate_hz:g} Hz; set rate_hz: {msg.rate_hz:g}"
            )
        self._tmp = Path(tempfile.mkdtemp(prefix=f"xrtk-remote-{self.name}-"))
        urdf = None
        if msg.urdf_text is not None:
            urdf = self._tmp / Path(msg.urdf_name).name
            urdf.write_text(msg.urdf_text, encoding="utf-8")
        hands = {}
        for side, text in msg.hand_urdf_texts.items():
            path = self._tmp / f"hand_{side}.urdf"
            path.write_text(text, encoding="utf-8")
            hands[side] = str(path)
        return schema.robot_description(msg, str(urdf) if urdf else None, hands)

    @property
    def description(self) -> RobotDescription:
        return self._desc

    # -- the link ------------------------------------------------------------------------------
    def connect(self) -> None:
        import zenoh

        s, z = self._session, self.zenoh
        self._pub = s.declare_publisher(
            f"{self.full_key}/command",
            congestion_control=zenoh.CongestionControl.DROP,
            priority=zenoh.Priority.REAL_TIME,
            express=True,
        )
        self._decl += [
            self._pub,
            s.declare_subscriber(f"{self.full_key}/state", self._on_state),
            s.liveliness().declare_token(key(z, self.name, "operator", self.sender)),
        ]
        if not self._got_state.wait(self.settings.connect_timeout_s):
            raise DeviceError(
                f"robot {self.name!r}: no state from {self.full_key} within "
                f"{self.settings.connect_timeout_s:g} s (zenoh: {z.endpoints()})"
            )
        msg = self._latest()
        assert msg is not None
        if msg.driver and msg.driver != self.sender:
            raise DeviceError(
                f"robot {self.name!r} ({self.full_key}) is driven by another operator ({msg.driver}); "
                "refused until it releases (its xrtk run stops)"
            )
        self.epoch = msg.epoch

    def _on_state(self, sample: Any) -> None:
        now = time.monotonic_ns()
        msg = self.codec.decode(sample.payload.to_bytes())
        if not isinstance(msg, schema.State):
            return
        with self._lock:
            if not self._fresh.accept(msg):
                self.codec.count_stale()
                return
            if len(msg.position) != 8 * len(self._desc.joint_names):
                self.codec.dropped["invalid"] += 1
                return
            if self._state_msg is not None and msg.sender != self._state_msg.sender:
                self._reengage = True  # another robot process (xrtk serve restarted): engage afresh
            self._state_msg, self._state_recv_ns = msg, now
            self._state = None
            self.counts["states_received"] += 1
        self._got_state.set()

    def _latest(self) -> schema.State | None:
        with self._lock:
            return self._state_msg

    def _check_link(self) -> None:
        age_ns = time.monotonic_ns() - self._state_recv_ns
        lost = age_ns > self.settings.link_timeout_s * 1e9
        if lost and not self.link_lost:
            self.counts["link_losses"] += 1
            log.warning(
                "robot %s: link lost (no state for %.0f ms); the robot holds until this side engages afresh",
                self.name,
                age_ns / 1e6,
            )
        elif self.link_lost and not lost:
            log.warning("robot %s: link restored", self.name)
            self._reengage = True  # whatever the robot side saw, this side engages afresh
        self.link_lost = lost

    def read(self) -> RobotState:
        self._check_link()
        with self._lock:
            if self._state_msg is not None and self._state_msg.applied_seq < self._last_sent_seq:
                self.counts["lagging_reads"] += 1  # the state does not show the last command yet
            if self._state is None:
                if self._state_msg is None:
                    raise DeviceError(f"robot {self.name!r}: no state yet (call connect() first)")
                self._state = schema.robot_state(self._state_msg, self._desc.joint_names, self._state_recv_ns)
            st = self._state
        # a new object per read (the interface's contract), sharing nothing mutable with the next one
        return RobotState(
            st.joint_names,
            st.position.copy(),
            st.velocity.copy(),
            st.stamp_ns,
            None if st.effort is None else st.effort.copy(),
            None if st.base_pose is None else st.base_pose.copy(),
            None if st.base_velocity is None else st.base_velocity.copy(),
        )

    def take_interruption(self) -> bool:
        """True once when the robot asks for a fresh clutch (it held: timeout, link, release, e-stop),
        and once when this side saw the link come back or another robot process answer (a restarted
        ``xrtk serve``); from then on the commands carry a new epoch (at least the one it asks for)."""
        msg = self._latest()
        if msg is None or msg.driver not in ("", self.sender):
            return False
        asked = msg.epoch > self.epoch
        if not (asked or self._reengage):
            return False
        self.epoch = max(msg.epoch, self.epoch + (0 if asked else 1))
        self._reengage = False
        self.counts["interruptions"] += 1
        log.info("robot %s held (%s): engage afresh to move it", self.name, msg.reason or "link")
        return True

    def write(self, command: RobotCommand) -> None:
        self._send(command, important=False)

    def _send(self, command: RobotCommand, important: bool) -> None:
        """One command; ``important`` (the hold of a stop) waits for room instead of being dropped."""
        if self._pub is None:
            raise DeviceError(f"robot {self.name!r}: write before connect()")
        msg = self._latest()
        if msg is not None and msg.driver and msg.driver != self.sender and not self._refused_logged:
            self._refused_logged = True
            log.warning("robot %s: refused: operator %s drives it", self.name, msg.driver)
        base = command.base_velocity if self._desc.base else None
        cmd = schema.Command(
            epoch=self.epoch,
            position=schema.pack(command.position) or b"",
            base_velocity=schema.pack(None if base is None else np.asarray(base, dtype=float)),
            hold=command.hold,
        )
        self._put(self._cmd_codec.encode(self.stamper.stamp(cmd)), important)
        self._last_sent_seq = cmd.seq
        self.counts["commands_sent"] += 1

    def hold(self) -> None:
        """Ask the robot to hold where it is (its measured position rides along: every field is finite)."""
        if self._pub is None or self._latest() is None:
            return
        self._send(
            RobotCommand(self._desc.joint_names, self.read().position, None, hold=True), important=True
        )

    def _put(self, payload: bytes, important: bool) -> None:
        """Stream commands drop under congestion (the next one is newer); a stop's hold and the
        release block until sent (the same priority, so they stay in order)."""
        if not important:
            self._pub.put(payload)
            return
        import zenoh

        self._session.put(
            f"{self.full_key}/command",
            payload,
            congestion_control=zenoh.CongestionControl.BLOCK,
            priority=zenoh.Priority.REAL_TIME,
            express=True,
        )

    def close(self) -> None:
        if self._pub is not None:
            self._release()
        undeclare_all(self._decl)
        self._pub = None
        release_session(self._session)
        self._session = None
        if self._tmp is not None:
            shutil.rmtree(self._tmp, ignore_errors=True)
            self._tmp = None

    def _release(self) -> None:
        """Tell the robot this operator lets go, and wait (bounded) until its state says so: the
        liveliness token goes away after that, so the robot counts a release, not a lost link."""
        msg = self._latest()
        driving = msg is not None and msg.driver == self.sender
        self._got_state.clear()
        try:
            self._put(self._cmd_codec.encode(self.stamper.stamp(schema.Release())), important=True)
        except Exception as exc:  # noqa: BLE001 - the robot holds on the lost session anyway
            log.debug("robot %s: release: %s", self.name, exc)
            return
        deadline = time.monotonic() + RELEASE_WAIT_S
        while driving and time.monotonic() < deadline:
            self._got_state.wait(max(deadline - time.monotonic(), 0.0))
            self._got_state.clear()
            msg = self._latest()
            driving = msg is not None and msg.driver == self.sender

    def health(self) -> dict[str, Any]:
        msg = self._latest()
        age = (time.monotonic_ns() - self._state_recv_ns) / 1e6 if msg is not None else None
        return {
            "key": self.full_key,
            "link": "lost" if self.link_lost else "ok",
            **self.counts,
            "epoch": self.epoch,
            "driver": msg.driver if msg else "",
            "driving": bool(msg and msg.driver == self.sender),
            "robot_holding": msg.holding if msg else None,
            "robot_reason": msg.reason if msg else "",
            "state_age_ms": None if age is None else round(age, 1),
            "dropped": self.codec.report()["dropped"],
        }


@hookimpl
def xrtk_robot_backends() -> list[Plugin]:
    return [
        Plugin(
            "remote",
            RemoteRobot,
            RemoteRobotSettings,
            "a robot served by `xrtk serve` in another process or on another machine, over Zenoh",
        )
    ]
