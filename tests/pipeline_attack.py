"""Pieces of the whole-pipeline fuzz test (tests/test_hostile_pipeline.py).

* :class:`VirtualClock` and :class:`LockstepHeadset`: the control loop runs on a virtual clock, one
  period per tick; the real ``pico`` source is wrapped only to stamp each published frame with the
  virtual time at which it arrived (the server stamps ``recv_ns`` with the machine's clock), so the
  watchdog and the recorder see the same ages whatever the load.
* :class:`CommandGuard`: wraps the robot backend's ``write()`` and checks every command against the
  description's joint and velocity limits before the robot gets it.
* :class:`Pacer`: holds the attacking threads to the loop's ticks, so the attack spans a known
  stretch of the run however fast the machine is.
* the attackers: :func:`button_masher` (a second, well-formed headset streaming at several times
  the app's rate with the e-stop and recording buttons pressed), :func:`junk_flood` (64 KiB chunks of random bytes),
  :func:`connection_churn` (more sockets than ``max_connections`` at once); the malformed traffic
  itself comes from :mod:`xr_hostile`.
"""

from __future__ import annotations

import dataclasses
import json
import socket
import threading
from collections import defaultdict

import numpy as np
from xr_hostile import _mutate_value, identification

from xrtk.devices.synthetic import SyntheticOperator, SyntheticSettings
from xrtk.devices.xrobotoolkit.emulator import HeadsetEmulator, headset_frame
from xrtk.devices.xrobotoolkit.encode import envelope, tracking_object, tracking_payload
from xrtk.devices.xrobotoolkit.framing import CMD_CUSTOM_TO_PC, CMD_STATE_JSON
from xrtk.interfaces import XRSource
from xrtk.types import Pose, RobotCommand, XRFrame

WAIT_S = 60.0  # generous: only ever reached when something is broken


class VirtualClock:
    """Monotonic ns that advance only when told (one control period per tick)."""

    def __init__(self, start_ns: int, period_ns: int):
        self.now_ns, self.period_ns = start_ns, period_ns

    def __call__(self) -> int:
        return self.now_ns

    def advance(self) -> None:
        self.now_ns += self.period_ns


class LockstepHeadset(XRSource):
    """The real ``pico`` source as the loop sees it in lockstep.

    ``latest()`` is the source's own ``latest()``; the frame is handed on as a copy whose
    ``recv_ns`` is the virtual time at which the server published it. Every published frame of
    every headset is kept (``published``) and every frame ``latest()`` returned is remembered
    (``returned``, by identity), so a test can tell whose frames reached the control modes.
    """

    live = True

    def __init__(self, source, clock: VirtualClock, good: str = "GOOD"):
        self.source, self.clock, self.good = source, clock, good
        self.published: dict[str, list[XRFrame]] = defaultdict(list)
        self.returned: list[int] = []  # id() of each frame the source's latest() gave the loop
        self._stamp: dict[int, int] = {}
        self.markers = 0  # SYNC frames of the good headset handled (see :func:`glitch_with_sync`)
        self._cond = threading.Condition()
        source.server.on_frame = self._on_frame
        source.server.on_raw = self._on_raw

    def _on_frame(self, serial: str, frame: XRFrame) -> None:  # the server thread
        with self._cond:
            self.published[serial].append(frame)
            self._stamp[id(frame)] = self.clock()
            self._cond.notify_all()

    def _on_raw(self, serial: str, fr, _recv_ns: int) -> None:  # the server thread, every frame in order
        if serial == self.good and fr.cmd == CMD_CUSTOM_TO_PC and fr.payload == SYNC:
            with self._cond:
                self.markers += 1
                self._cond.notify_all()

    def wait_markers(self, count: int, timeout: float = WAIT_S) -> bool:
        """Wait until the good headset's ``count``-th SYNC frame was handled (so was all it sent before)."""
        with self._cond:
            return self._cond.wait_for(lambda: self.markers >= count, timeout)

    def wait_published(self, serial: str, count: int, timeout: float = WAIT_S) -> bool:
        """Wait until ``serial`` has published ``count`` frames (a condition, not a delay)."""
        with self._cond:
            return self._cond.wait_for(lambda: len(self.published[serial]) >= count, timeout)

    def connect(self) -> None:
        self.source.connect()

    def close(self) -> None:
        self.source.close()

    def health(self) -> dict:
        return self.source.health()

    def release_headset(self) -> str | None:
        return self.source.release_headset()

    def latest(self) -> XRFrame | None:
        f = self.source.latest()
        if f is None:
            return None
        self.returned.append(id(f))
        with self._cond:
            stamp = self._stamp.get(id(f), 0)  # 0: never published (then it is very stale)
        return dataclasses.replace(f, recv_ns=stamp)


class CommandGuard:
    """Replaces ``robot.write``: checks each command, then passes it on unchanged.

    A command must be finite, within [lower, upper] and move each joint at most
    ``velocity_limit / rate_hz`` from the previous command (from the measured state for the first),
    each with ``tol`` of slack for rounding. ``sent`` keeps every command's targets.
    """

    def __init__(self, robot, rate_hz: float, tol: float = 1e-7):
        d = robot.description
        self.lower, self.upper = np.asarray(d.lower, float), np.asarray(d.upper, float)
        self.max_step = np.asarray(d.velocity_limit, float) / rate_hz
        self.names, self.tol = d.joint_names, tol
        self.previous: np.ndarray | None = None
        self.checked = 0
        self.violations: list[str] = []
        self.sent: list[np.ndarray] = []  # every command's targets, in order
        self._write = robot.write
        robot.write = self

    def start(self, measured: np.ndarray) -> None:
        self.previous = np.asarray(measured, float).copy()

    def __call__(self, command: RobotCommand) -> None:
        q = np.asarray(command.position, float)
        bad = []
        if not np.isfinite(q).all():
            bad.append(f"not finite at {[self.names[i] for i in np.flatnonzero(~np.isfinite(q))]}")
        else:
            out = (q < self.lower - self.tol) | (q > self.upper + self.tol)
            bad += [f"{self.names[i]} = {q[i]:.6f} outside its limits" for i in np.flatnonzero(out)]
            if self.previous is not None:
                fast = np.abs(q - self.previous) > self.max_step + self.tol
                bad += [
                    f"{self.names[i]} moves {q[i] - self.previous[i]:+.6f} in one tick"
                    for i in np.flatnonzero(fast)
                ]
            self.previous = q.copy()
        if bad and len(self.violations) < 20:
            self.violations.append(f"command {self.checked}: " + "; ".join(bad))
        self.checked += 1
        self.sent.append(q.copy())
        self._write(command)


class Pacer:
    """The attack's clock: ``wait(n)`` returns once the loop has run ``n`` ticks of the attack.

    Past the attack's planned length the loop ticks only on demand (:meth:`wants_tick`): while an
    attacker is held up elsewhere (a connect the kernel delays), the run waits for it instead of
    recording on and on.
    """

    def __init__(self, attackers: int = 0):
        self.ticks = 0
        self.attackers = attackers
        self._open = False
        self._waiting = 0  # attacker threads waiting for a later tick
        self._done = 0  # attackers finished
        self._cond = threading.Condition()

    def advance(self) -> None:
        with self._cond:
            self.ticks += 1
            self._cond.notify_all()

    def release(self) -> None:
        """Let every waiting attacker run to its end (the test is finishing)."""
        with self._cond:
            self._open = True
            self._cond.notify_all()

    def finished(self) -> None:
        """One attacker is done."""
        with self._cond:
            self._done += 1
            self._cond.notify_all()

    def wants_tick(self, timeout: float = WAIT_S) -> bool:
        """Wait until an attacker waits for a tick (True) or every attacker is done (False)."""
        with self._cond:
            if not self._cond.wait_for(lambda: self._waiting or self._done >= self.attackers, timeout):
                raise TimeoutError(f"no attacker asked for a tick within {timeout:g} s")
            return bool(self._waiting)

    def wait(self, tick: int) -> None:
        with self._cond:
            if self._open or self.ticks >= tick:
                return
            self._waiting += 1
            self._cond.notify_all()
            try:
                self._cond.wait_for(lambda: self._open or self.ticks >= tick, WAIT_S)
            finally:
                self._waiting -= 1

    def per_item(self, per_tick: int, kinds: dict[str, list[str]]):
        """A ``sent`` callback for :func:`xr_hostile.flood`: each thread sends ``per_tick`` items a
        tick; the kind of each item it sent is appended to ``kinds[thread name]``."""
        local = threading.local()

        def sent(kind: str) -> None:
            kinds.setdefault(threading.current_thread().name, []).append(kind)
            local.n = getattr(local, "n", 0) + 1
            self.wait(local.n // per_tick)

        return sent


def masher_frame(op: SyntheticOperator, i: int) -> XRFrame:
    """A well-formed frame of a second operator 0.3 m off to the side, pressing the e-stop (left
    menu), re-arm (X), recording (B) and discard (right stick click) buttons every other frame pair."""
    f = op.frame_at(i / 900)
    press = (i // 2) % 2 == 0
    for c in (f.left, f.right):
        if c is not None:
            c.pose = Pose(c.pose.position + (0.3, 0.0, 0.0), c.pose.quaternion)
            c.grip, c.menu, c.primary, c.secondary, c.axis_click = 1.0, press, press, press, press
    return f


def masher(port: int) -> HeadsetEmulator:
    """The second, well-formed headset (serial HOSTILE-VALID), connected before the attack starts
    (so the connection churn cannot keep it out)."""
    return HeadsetEmulator("127.0.0.1", port, serial="HOSTILE-VALID").connect()


def button_masher(
    hs: HeadsetEmulator, pacer: Pacer, frames: int, per_tick: int, stop: threading.Event
) -> int:
    """Stream ``frames`` well-formed frames from ``hs``, ``per_tick`` a tick (heartbeats too, so it
    stays connected however slow the run); returns how many went out. The frames cycle through 60
    payloads encoded up front (66 ms of the operator's motion), so the masher keeps its pace."""
    op = SyntheticOperator(SyntheticSettings(engage_at_s=0.0))
    payloads = [tracking_payload(masher_frame(op, i), exact=False) for i in range(60)]
    sent = 0
    try:
        for i in range(frames):
            if stop.is_set():
                break
            hs.send_tracking(payloads[i % len(payloads)])
            if i % 90 == 0:
                hs.heartbeat()
            sent += 1
            pacer.wait((i + 1) // per_tick)
    except OSError:
        pass
    finally:
        hs.close()
    return sent


def junk_flood(port: int, seed: int, chunks: int, pacer: Pacer, stop: threading.Event) -> int:
    """``chunks`` writes of 64 KiB random bytes (one a tick) from an unidentified socket, which
    reconnects every 8 chunks (and whenever the server closed it); returns the chunks written."""
    rng = np.random.default_rng([seed, 99])
    sock, written = None, 0
    for i in range(chunks):
        if stop.is_set():
            break
        try:
            if sock is None or i % 8 == 0:
                if sock is not None:
                    sock.close()
                sock = socket.create_connection(("127.0.0.1", port), timeout=5.0)
            sock.sendall(rng.integers(0, 256, 65536, dtype=np.uint8).tobytes())
            written += 1
        except OSError:
            if sock is not None:
                sock.close()
            sock = None
        pacer.wait(i + 1)
    if sock is not None:
        sock.close()
    return written


def connection_churn(
    port: int, seed: int, rounds: int, width: int, pacer: Pacer, stop: threading.Event
) -> int:
    """``rounds`` times (one every 4 ticks): open ``width`` sockets at once (more than the server's
    cap), identify half of them, close them all. Returns the sockets opened."""
    rng = np.random.default_rng([seed, 98])
    opened = 0
    for r in range(rounds):
        if stop.is_set():
            break
        socks = []
        for k in range(width):
            try:
                s = socket.create_connection(("127.0.0.1", port), timeout=5.0)
            except OSError:
                continue
            socks.append(s)
            opened += 1
            if k % 2:
                try:
                    s.sendall(identification(rng))
                except OSError:
                    pass
        for s in socks:
            s.close()
        pacer.wait(4 * (r + 1))
    return opened


SYNC = b"xrtk-test-sync"
BUTTON_KEYS = ("axisClick", "primaryButton", "secondaryButton", "menuButton")


def presses_a_button(obj: dict) -> bool:
    """Whether a tracking object has any controller button set (the good operator never presses one)."""
    ctrl = obj.get("Controller")
    if not isinstance(ctrl, dict):
        return False
    return any(
        isinstance(c, dict) and any(c.get(b) not in (None, False, 0) for b in BUTTON_KEYS)
        for c in ctrl.values()
    )


def glitch_with_sync(frame: XRFrame, rng: np.random.Generator) -> tuple[str, bytes]:
    """The good headset's own ``frame`` with one value broken (:func:`xr_hostile._mutate_value`:
    an absurd number, a non-ASCII digit, a wrong type, a missing or extra field, a huge string; half
    of them inside the controllers), framed, then a SYNC frame (0x72) whose arrival says the glitch was handled.

    A mutation that would press a button is drawn again: a corrupt frame saying "e-stop" or
    "discard" cannot be told from the operator pressing it, and it would do just that.
    """
    for _ in range(50):
        obj = tracking_object(frame, exact=False)
        controllers = rng.random() < 0.5  # half of them in the controllers, which the arms follow
        kind = _mutate_value(obj["Controller"] if controllers else obj, rng)
        if not presses_a_button(obj):
            break
    text = json.dumps(obj, separators=(",", ":"), allow_nan=True)
    payload = envelope("Tracking", text).encode()
    return kind, headset_frame(CMD_STATE_JSON, payload) + headset_frame(CMD_CUSTOM_TO_PC, SYNC)


FRAMING = {"bad head", "unknown command", "wrong length", "bad tail", "truncated frame"}


def family(kind: str) -> str:
    """The family of one :func:`xr_hostile.hostile_traffic` item kind (as :func:`xr_hostile.flood` counts them)."""
    if kind in FRAMING:
        return "framing: head, command, length, tail, truncated"
    if kind.endswith(("+ flipped bytes", "+ truncated")):
        return "payload: flipped bytes, truncated"
    for key, fam in (
        ("random bytes", "random blobs"),
        ("identification", "identification: odd serials, status"),
        ("deep", "nesting 33-3,000 deep"),
        ("non-ascii", "non-ASCII digits"),
        ("foreign digits", "non-ASCII digits"),
        ("absurd number", "absurd numbers"),
        ("wrong type", "wrong types"),
        ("missing field", "missing fields"),
        ("extra fields", "extra fields"),
        ("huge string", "huge strings"),
        ("raw text", "raw JSON: duplicate keys, NaN/Infinity"),
        ("value not a string", "envelope: value not a string, other functions"),
        ("other function", "envelope: value not a string, other functions"),
        ("valid", "valid frames (unmutated)"),
    ):
        if key in kind:
            return fam
    return kind
