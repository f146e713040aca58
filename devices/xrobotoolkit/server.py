"""The TCP server the headset app connects to (what the official "PC Service" does), in one thread.

One background thread owns every socket (a ``selectors`` loop): it accepts headsets, reassembles
frames, identifies each socket by its first 0x19, tracks 0x23 heartbeats, decodes tracking into
XRFrames and publishes the newest one per headset (latest-value: readers never block and never
see a queue). Several headsets may be connected; one *drives* the session, and the choice is
sticky: ``serial`` in the settings pins it, else the first headset to send a tracking frame drives
(trust on first use) until :meth:`HeadsetServer.release` (or a restart). While the driving headset
is away, ``latest()`` is None; the other headsets are listed but never drive. The same serial
connecting again replaces its old socket. The thread also sends the periodic ``timeTest`` probe
(link RTT), 0x5F control JSON queued by other threads, the UDP discovery announcements, and logs
"waiting for a headset" every ``waiting_log_interval_s`` until one has identified.

One bad frame never costs a headset its connection: an exception while handling a frame drops
that frame (counted as ``internal_error``, logged once with its traceback).

Security: the stock app cannot authenticate. Limit exposure with ``bind`` (e.g. a USB/adb or a
dedicated Wi-Fi interface), ``allow_addresses`` (IPs or CIDR networks), ``allow_serials`` and
``max_connections``; see docs/xr-protocol.md.
"""

from __future__ import annotations

import ipaddress
import logging
import re
import selectors
import socket
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from xrtk.devices.xrobotoolkit.badinput import BadInput
from xrtk.devices.xrobotoolkit.decode import DEFAULT_MAX_DEPTH, TrackingDecoder, bounded_name
from xrtk.devices.xrobotoolkit.discovery import DISCOVERY_PORT, TCP_PORT, Announcer
from xrtk.devices.xrobotoolkit.encode import envelope
from xrtk.devices.xrobotoolkit.framing import (
    CMD_CONTROL_JSON,
    CMD_CUSTOM_TO_PC,
    CMD_HEARTBEAT,
    CMD_STATE_JSON,
    CMD_VERSION,
    DEFAULT_MAX_PAYLOAD,
    HEADSET_MAX_PAYLOAD,
    IDENTIFYING_COMMANDS,
    Frame,
    FrameParser,
    encode_frame,
)
from xrtk.errors import DeviceError
from xrtk.interfaces import FrameSignal
from xrtk.plausibility import KINDS as IMPLAUSIBLE_KINDS
from xrtk.plausibility import KindCounter, PlausibilityLimits
from xrtk.settings import setting
from xrtk.types import XRFrame

log = logging.getLogger("xrtk.xrobotoolkit")

STOP_SEND_S = 2.0  # stop() writes what is still queued for this long at most

_TRACKING_PREFIX = b'{"functionName":"Tracking"'
_TIME_TEST_JSON = envelope("timeTest", "")
SECTIONS = ("frames", "head", "controllers", "hands", "hands_fresh", "body", "trackers")


@dataclass
class ServerSettings:
    """Settings of the headset link (shared by the ``pico`` and ``quest`` XR sources). Times in seconds."""

    bind: str = setting(
        "0.0.0.0",
        "address to listen on (0.0.0.0 = every interface; 127.0.0.1 with adb reverse for a USB link)",
    )
    port: int = setting(
        TCP_PORT,
        "TCP port the headset app connects to (fixed 63901 in the app; 0 = ephemeral, for tests)",
        min=0,
        max=65535,
    )
    serial: str = setting(
        "",
        "the only headset serial that drives this session (empty: the first to send tracking, until released)",
    )
    allow_serials: list[str] = setting([], "only these headset serials are accepted (empty: any)")
    allow_addresses: list[str] = setting(
        [], "only connections from these IPs or CIDR networks are accepted (empty: any)"
    )
    max_connections: int = setting(4, "open sockets at most; more are refused", min=1)
    max_frame_bytes: int = setting(
        DEFAULT_MAX_PAYLOAD, "largest accepted payload; a longer length field is treated as junk", min=64
    )
    identify_timeout_s: float = setting(
        10.0, "close a socket that has not sent its 0x19 identification by then", min=0.01
    )
    heartbeat_timeout_s: float = setting(
        25.0, "drop a headset without a 0x23 heartbeat for this long (the app sends one every 10 s)", min=0.01
    )
    rtt_interval_s: float = setting(
        1.0, "send the timeTest probe this often to measure the link round trip (0 = never)", min=0.0
    )
    discovery: bool = setting(
        True,
        "announce this PC's address to headsets (UDP broadcast 0x7E to port 29888 every discovery_interval_s)",
    )
    discovery_interval_s: float = setting(5.0, "seconds between announcements", min=0.1)
    discovery_port: int = setting(DISCOVERY_PORT, "UDP port headsets listen on", min=1, max=65535)
    discovery_interfaces: list[str] = setting(
        [], "announce only on these interfaces (names or addresses; empty: every non-loopback IPv4 interface)"
    )
    discovery_targets: list[str] = setting(
        [], "send announcements to these addresses instead of the interfaces' broadcast addresses"
    )
    advertise_address: str = setting("", "address to announce (empty: each interface's own address)")
    quat_tolerance: float = setting(
        0.02, "allowed deviation of a quaternion's norm from 1; beyond it the pose is dropped", min=0.0
    )
    max_json_depth: int = setting(
        DEFAULT_MAX_DEPTH,
        "payloads whose JSON brackets nest deeper are dropped before decoding (the app nests 6)",
        min=8,
        max=256,
    )
    waiting_log_interval_s: float = setting(
        5.0, "repeat 'waiting for a headset' this often until one identifies", min=0.1
    )
    limits: PlausibilityLimits = setting(
        factory=PlausibilityLimits, doc="plausibility limits on decoded values (docs/xr-protocol.md)"
    )
    sdk_service: bool = setting(
        False,
        "also be the PC service for the official SDK (gRPC PXREAService, what `xrtk pc-service` runs), so "
        "SDK scripts share this headset; needs xrtk[pc-service]",
    )
    sdk_service_bind: str = setting(
        "127.0.0.1:60061", "where SDK clients connect (the SDK's PXREASetting.ini default)"
    )
    sdk_service_forward: str = setting(
        "driving", "whose state SDK clients get: driving (the headset that drives this session) or all"
    )

    def __post_init__(self) -> None:
        for a in self.allow_addresses:
            try:
                ipaddress.ip_network(a, strict=False)
            except ValueError:
                raise ValueError(f"allow_addresses: {a!r} is not an IP address or CIDR network") from None


@dataclass(frozen=True)
class DeviceProfile:
    """What differs between headsets running the XRoboToolkit app (the network code is the same).

    ``body_tracking`` False: the headset never sends the Body and Motion sections (they need PICO
    Motion Trackers), so its ``rates_hz`` report them as unsupported (None) rather than as missing
    (0); ``hand_radii`` False: hand joint radii are always 0.0 and flags only 15.0 or 0.0 (not
    measured); ``predict_time`` says what ``predictTime`` counts. All of it is in ``health()["device"]``.
    """

    name: str
    model: str
    predict_time: str  # what predictTime counts
    body_tracking: bool  # PICO Motion Trackers (Body/Motion sections) possible
    hand_radii: bool  # hand joint radii (and the OpenXR flags) are measured
    notes: str = ""

    @property
    def unsupported(self) -> tuple[str, ...]:
        """The sections (of :data:`SECTIONS`) this headset never sends."""
        return () if self.body_tracking else ("body", "trackers")

    def describe(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "model": self.model,
            "predict_time": self.predict_time,
            "body_tracking": self.body_tracking,
            "hand_radii": self.hand_radii,
            "unsupported": list(self.unsupported),
            "notes": self.notes,
        }


PICO = DeviceProfile(
    "pico",
    "PICO 4 Ultra (XRoboToolkit app)",
    "display time (us)",
    True,
    True,
    "Body and Motion sections need PICO Motion Trackers",
)
QUEST = DeviceProfile(
    "quest",
    "Meta Quest 3 (XRoboToolkit Quest app)",
    "Unity time since app start (us)",
    False,
    False,
    "hand flags are 15.0 or 0.0, radii 0.0; no Body/Motion sections; poses converted to "
    "PICO's right-handed frame by the app",
)


class Rates:
    """Per-section message rates (Hz) over the last ~1 s window (sections: :data:`SECTIONS`).

    A section in ``unsupported`` (one the headset cannot send) reads None rather than 0.0 until a
    frame carrying it arrives."""

    __slots__ = ("counts", "last", "rates", "t_last")

    def __init__(self, now: float, unsupported: tuple[str, ...] = ()) -> None:
        self.counts = dict.fromkeys(SECTIONS, 0)
        self.last = dict(self.counts)
        self.rates: dict[str, float | None] = {k: None if k in unsupported else 0.0 for k in SECTIONS}
        self.t_last = now

    def add(self, frame: XRFrame) -> None:
        c = self.counts
        c["frames"] += 1
        if frame.head is not None:
            c["head"] += 1
        if frame.left is not None or frame.right is not None:
            c["controllers"] += 1
        lh, rh = frame.left_hand, frame.right_hand
        if lh is not None or rh is not None:
            c["hands"] += 1
            if (lh is not None and lh.fresh) or (rh is not None and rh.fresh):
                c["hands_fresh"] += 1
        if frame.body is not None:
            c["body"] += 1
        if frame.trackers:
            c["trackers"] += 1

    def tick(self, now: float) -> None:
        dt = now - self.t_last
        if dt < 0.5:
            return
        for k, v in self.counts.items():
            if v or self.rates[k] is not None:
                self.rates[k] = round((v - self.last[k]) / dt, 1)
        self.last = dict(self.counts)
        self.t_last = now


class Connection:
    """One headset socket and what is known about it. ``now`` is the server clock at accept;
    ``unsupported`` the sections its device profile cannot send (reported as such by ``rates``)."""

    def __init__(
        self,
        sock: socket.socket,
        addr: tuple[str, int],
        settings: ServerSettings,
        bad: BadInput,
        implausible: KindCounter,
        source: str,
        now: float,
        unsupported: tuple[str, ...] = (),
    ):
        self.sock = sock
        self.addr = addr
        self.parser = FrameParser(settings.max_frame_bytes)
        self.decoder = TrackingDecoder(
            bad, source, settings.quat_tolerance, settings.limits, implausible, settings.max_json_depth
        )
        self.serial: str | None = None
        self.status = -1
        self.app_version = ""
        self.accepted = now
        self.identified_at = 0.0
        self.last_heartbeat = 0.0
        self.last_rx = now
        self.frames_in = 0
        self.tracking = 0
        self.latest: XRFrame | None = None
        self.last_custom: bytes = b""
        self.outbuf = bytearray()
        self.rates = Rates(now, unsupported)
        self.rtt_sent = 0.0
        self.rtt_ms: float | None = None
        self.rtt_min_ms: float | None = None
        self.rtt_max_ms: float | None = None
        self.rtt_count = 0
        self.rtt_last = 0.0
        self.seen: dict[str, int] = {}
        self.seen_junk = 0
        self.seen_bad = 0
        self.rtt_lost = 0
        self.closed = False

    def who(self) -> str:
        return f"{self.serial or 'unidentified socket'} ({self.addr[0]}:{self.addr[1]})"

    def info(self, now: float, driving: bool) -> dict[str, Any]:
        f = self.latest
        age = None if f is None else round((time.monotonic_ns() - f.recv_ns) / 1e9, 4)
        return {
            "serial": self.serial,
            "driving": driving,
            "address": f"{self.addr[0]}:{self.addr[1]}",
            "app_version": self.app_version,
            "connected_s": round(now - self.accepted, 1),
            "frames": self.frames_in,
            "tracking_frames": self.tracking,
            "rates_hz": dict(self.rates.rates),
            "frame_age_s": age,
            "heartbeat_age_s": round(now - self.last_heartbeat, 1) if self.last_heartbeat else None,
            "rtt_ms": self.rtt_ms,
            "rtt_min_ms": self.rtt_min_ms,
            "rtt_max_ms": self.rtt_max_ms,
            "input_mode": f.input_mode if f is not None else None,
            "buttons": {} if f is None else _buttons(f),
            "functions": dict(self.decoder.functions),
        }


def _buttons(f: XRFrame) -> dict[str, Any]:
    out = {}
    for side in ("left", "right"):
        c = f.controller(side)
        if c is not None:
            out[side] = {
                "grip": round(c.grip, 2),
                "trigger": round(c.trigger, 2),
                "primary": c.primary,
                "secondary": c.secondary,
                "menu": c.menu,
                "axis_click": c.axis_click,
                "axis": [round(float(c.axis[0]), 2), round(float(c.axis[1]), 2)],
            }
    return out


_STATUS = re.compile(r"-?[0-9]{1,18}")  # the identification's status field, ASCII digits only


class HeadsetServer:
    """Listens for XRoboToolkit headsets. ``start()`` binds and starts the thread; ``stop()`` ends both.

    ``on_frame(serial, frame)``, ``on_raw(serial, frame: Frame, recv_ns)`` and ``on_link(event,
    serial, status)`` are optional callbacks run in the server thread (keep them short): the first
    after each published XRFrame of any headset (driving or not), the second for every frame
    received from an identified headset (``xrtk xr record`` uses it), the third when a headset
    identifies (``"found"``), identifies again with the same serial (``"status"``, the int after
    ``|``) or goes away (``"lost"``; a serial change on one socket is ``"lost"`` then ``"found"``);
    the SDK service (:mod:`.pcservice`) uses the second and the third. ``clock`` (seconds,
    monotonic) times identification, heartbeats,
    RTT, rates and the waiting message; tests replace it. ``timer_rounds`` counts the timer passes.
    """

    def __init__(
        self,
        settings: ServerSettings,
        profile: DeviceProfile = PICO,
        bad: BadInput | None = None,
        on_frame: Callable[[str, XRFrame], None] | None = None,
        on_raw: Callable[[str, Frame, int], None] | None = None,
        clock: Callable[[], float] = time.monotonic,
        on_link: Callable[[str, str, int], None] | None = None,
    ):
        self.settings = settings
        self.profile = profile
        self.bad = bad or BadInput(prefix=f"{profile.name} source")
        self.implausible = KindCounter(IMPLAUSIBLE_KINDS, log, f"{profile.name} source: implausible values")
        self.on_frame = on_frame
        self.on_raw = on_raw
        self.on_link = on_link
        self.clock = clock
        self._nets = [ipaddress.ip_network(a, strict=False) for a in settings.allow_addresses]
        self._conns: dict[int, Connection] = {}  # by fileno
        self._by_serial: dict[str, Connection] = {}
        self._driver: str | None = settings.serial or None  # sticky: changed only by release()
        self._driver_lock = threading.RLock()  # RLock: release() may run in a signal handler
        self._released: Connection | None = None  # the released socket: never takes the drive back
        self._sel: selectors.BaseSelector | None = None
        self._lsock: socket.socket | None = None
        self._wake_r: socket.socket | None = None
        self._wake_w: socket.socket | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._outq: list[tuple[str | None, bytes]] = []
        self._outq_lock = threading.Lock()
        self._frames = FrameSignal()  # wakes wait_frame() on every published tracking frame
        self._announcer: Announcer | None = None
        self._next_announce = 0.0
        self._next_waiting = 0.0
        self.port = 0
        self.accepted = 0
        self.refused = 0
        self.replaced = 0
        self.disconnects = 0
        self.started = 0.0
        self.ever_connected = False
        self.timer_rounds = 0

    # -- lifecycle -----------------------------------------------------------------------------
    def start(self) -> None:
        s = self.settings
        lsock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        lsock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            lsock.bind((s.bind, s.port))
        except OSError as exc:
            lsock.close()
            raise DeviceError(
                f"{self.profile.name}: cannot listen on {s.bind}:{s.port}: {exc.strerror or exc} "
                f"(is another XRoboToolkit service or xrtk running? `xrtk doctor` checks the ports)"
            ) from None
        lsock.listen(16)
        lsock.setblocking(False)
        self._lsock = lsock
        self.port = lsock.getsockname()[1]
        self._sel = selectors.DefaultSelector()
        self._sel.register(lsock, selectors.EVENT_READ, "listen")
        self._wake_r, self._wake_w = socket.socketpair()
        self._wake_r.setblocking(False)
        self._wake_w.setblocking(False)
        self._sel.register(self._wake_r, selectors.EVENT_READ, "wake")
        if s.discovery:
            try:
                self._announcer = Announcer(
                    s.discovery_port, s.discovery_interfaces, s.discovery_targets, s.advertise_address
                )
            except OSError as exc:
                log.warning("%s: discovery disabled: %s", self.profile.name, exc)
        self._stop.clear()
        self.started = self.clock()
        log.info(
            "%s: listening on %s:%d%s",
            self.profile.name,
            s.bind,
            self.port,
            " (discovery on)" if self._announcer else "",
        )
        self._log_waiting(self.started)
        self._thread = threading.Thread(
            target=self._run, name=f"xrtk-{self.profile.name}-server", daemon=True
        )
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        self._wake()
        thread, self._thread = self._thread, None
        if thread is not None:
            thread.join(timeout=5.0)
        if thread is None or not thread.is_alive():  # else the thread still owns the sockets
            self._send_pending(STOP_SEND_S)
        for conn in list(self._conns.values()):
            self._close(conn, None)
        for sock in (self._lsock, self._wake_r, self._wake_w):
            if sock is not None:
                try:
                    sock.close()
                except OSError:
                    pass
        self._lsock = self._wake_r = self._wake_w = None
        if self._sel is not None:
            self._sel.close()
            self._sel = None
        if self._announcer is not None:
            self._announcer.close()
            self._announcer = None

    def _send_pending(self, timeout_s: float) -> None:
        """Write what was queued before :meth:`stop` (a send followed at once by stop() is not
        lost), waiting for slow sockets ``timeout_s`` at most in all. Runs after the thread ended."""
        self._drain_outq()
        end = time.monotonic() + timeout_s
        for conn in list(self._conns.values()):
            while conn.outbuf and not conn.closed:
                left = end - time.monotonic()
                if left <= 0:
                    return
                try:
                    conn.sock.settimeout(left)
                    del conn.outbuf[: conn.sock.send(conn.outbuf)]
                except OSError:
                    break

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    # -- what readers use (any thread; none of these wait for the server thread) ----------------
    def selected_serial(self) -> str | None:
        """The serial of the headset that drives this session (connected or not), or None."""
        return self._driver

    def latest(self, serial: str | None = None) -> XRFrame | None:
        """The newest frame of the driving headset (or of ``serial``) while it is connected, else None."""
        sn = serial or self._driver
        conn = self._by_serial.get(sn) if sn else None
        return None if conn is None else conn.latest

    def wait_frame(self, after: XRFrame | None, timeout_s: float) -> XRFrame | None:
        """:meth:`latest` once it is not ``after``, waiting at most ``timeout_s`` (woken by the server
        thread the moment it publishes a tracking frame); after the timeout :meth:`latest` as it is."""
        return self._frames.wait(self.latest, after, timeout_s)

    def release(self) -> str | None:
        """Let go of the driving headset: the next headset to send a tracking frame drives, except
        the released one (still connected, it would take the drive back at once): it may drive
        again only after it reconnects.

        Returns the released serial; None when nothing drove, or when ``serial`` pins the headset
        in the settings (a pinned headset cannot be released).
        """
        if self.settings.serial:
            log.info(
                "%s: release ignored: serial %s is pinned in the settings", self.profile.name, self._driver
            )
            return None
        with self._driver_lock:
            sn, self._driver = self._driver, None
            if sn is not None:
                self._released = self._by_serial.get(sn)
        if sn is not None:
            log.info(
                "%s: released headset %s; the next other headset to send tracking drives (%s itself "
                "only after reconnecting)",
                self.profile.name,
                sn,
                sn,
            )
        return sn

    def headsets(self) -> list[dict[str, Any]]:
        now = self.clock()
        driver = self._driver
        return [c.info(now, c.serial is not None and c.serial == driver) for c in list(self._conns.values())]

    def send_control(self, function_name: str, value: str = "", serial: str | None = None) -> bool:
        """Queue a 0x5F control JSON ``{"functionName":..,"value":..}`` for a headset (default: the driving one).

        ``value`` must be a string (the app re-parses it as JSON). Raises ValueError if the frame
        would exceed what the headset can receive (64497 bytes). False: that headset is not connected.
        """
        sent = self.send_frame(CMD_CONTROL_JSON, envelope(function_name, value).encode("utf-8"), serial)
        if not sent:
            self.bad.add("send_failed", f"no connected headset {serial or self._driver!r}")
        return sent

    def send_frame(self, cmd: int, payload: bytes, serial: str | None = None) -> bool:
        """Queue one frame (head 0xCF, command ``cmd``, ``payload`` byte-exact) for the headset
        ``serial`` (default: the driving one). Returns False (nothing queued) when that headset is
        not connected; raises ValueError beyond what the headset can receive (64497 bytes)."""
        if len(payload) > HEADSET_MAX_PAYLOAD:
            raise ValueError(
                f"{len(payload)} bytes exceed the headset's {HEADSET_MAX_PAYLOAD}-byte limit of one frame"
            )
        sn = serial or self._driver
        if sn is None or sn not in self._by_serial:
            return False
        with self._outq_lock:
            self._outq.append((sn, encode_frame(cmd, payload)))
        self._wake()
        return True

    def serials(self) -> list[str]:
        """The serials of the identified headsets connected now (driving or not)."""
        return list(self._by_serial)

    def health(self) -> dict[str, Any]:
        return {
            "profile": self.profile.name,
            "device": self.profile.describe(),
            "listen": f"{self.settings.bind}:{self.port}",
            "selected": self._driver,
            "pinned": bool(self.settings.serial),
            "ever_connected": self.ever_connected,
            "headsets": self.headsets(),
            "accepted": self.accepted,
            "refused": self.refused,
            "replaced": self.replaced,
            "disconnects": self.disconnects,
            "bad_input": self.bad.snapshot(),
            "implausible": self.implausible.snapshot(),
            "discovery": None
            if self._announcer is None
            else {
                "sent": self._announcer.sent,
                "errors": self._announcer.errors,
                "last": [f"{a} -> {d}:{self._announcer.port}" for a, d in self._announcer.last_round],
            },
        }

    # -- the thread ----------------------------------------------------------------------------
    def _wake(self) -> None:
        w = self._wake_w
        if w is not None:
            try:
                w.send(b"x")
            except OSError:
                pass

    def _run(self) -> None:
        sel = self._sel
        assert sel is not None
        next_timer = 0.0
        while not self._stop.is_set():
            try:
                events = sel.select(timeout=0.05)
            except (OSError, ValueError):
                break
            for key, mask in events:
                if key.data == "listen":
                    self._accept()
                elif key.data == "wake":
                    self._drain_wake()
                else:
                    self._serve(key.data, mask)
            try:
                self._drain_outq()
                tick = time.monotonic()  # the cadence is real time; what the timers measure is self.clock
                if tick >= next_timer:
                    self._timers(self.clock())
                    next_timer = tick + 0.05
            except Exception as exc:  # noqa: BLE001 - the timers must keep running
                self.bad.add("internal_error", f"timers: {type(exc).__name__}: {exc}", exc_info=exc)

    def _drain_wake(self) -> None:
        try:
            while self._wake_r is not None and self._wake_r.recv(4096):
                pass
        except OSError:
            pass

    def _serve(self, conn: Connection, mask: int) -> None:
        try:
            if mask & selectors.EVENT_READ:
                self._read(conn)
            if mask & selectors.EVENT_WRITE and not conn.closed:
                self._flush(conn)
        except Exception as exc:  # noqa: BLE001 - not a frame's fault (those are guarded one by one)
            self.bad.add(
                "internal_error", f"socket of {conn.who()}: {type(exc).__name__}: {exc}", exc_info=exc
            )
            self._close(conn, f"internal error in the link code: {type(exc).__name__}: {exc}")

    def _accept(self) -> None:
        assert self._lsock is not None
        while True:
            try:
                sock, addr = self._lsock.accept()
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                return
            if self._nets and not any(ipaddress.ip_address(addr[0]) in n for n in self._nets):
                self.bad.add("not_allowed", f"address {addr[0]}")
                self.refused += 1
                sock.close()
                continue
            if len(self._conns) >= self.settings.max_connections:
                self.bad.add("connection_cap", f"{len(self._conns)} open, {addr[0]}:{addr[1]} refused")
                self.refused += 1
                sock.close()
                continue
            sock.setblocking(False)
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            p = self.profile
            conn = Connection(
                sock, addr, self.settings, self.bad, self.implausible, p.name, self.clock(), p.unsupported
            )
            self._conns[sock.fileno()] = conn
            assert self._sel is not None
            self._sel.register(sock, selectors.EVENT_READ, conn)
            self.accepted += 1
            log.info("%s: connection from %s:%d", self.profile.name, addr[0], addr[1])

    def _read(self, conn: Connection) -> None:
        frames: list[Frame] = []
        closed = False
        for _ in range(16):  # at most 1 MiB per wake-up per socket: a flood cannot starve the others
            try:
                data = conn.sock.recv(65536)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:
                closed = True
                break
            if not data:
                closed = True
                break
            frames.extend(conn.parser.feed(data))
            if len(data) < 65536:
                break
        recv_ns = time.monotonic_ns()
        pc = conn.parser
        if pc.junk_bytes != conn.seen_junk or pc.bad_tail + pc.oversize + pc.unknown_cmd != conn.seen_bad:
            self._parser_counts(conn)
        if frames:
            conn.last_rx = self.clock()
            self._handle(conn, frames, recv_ns)
        if closed and not conn.closed:
            self._close(conn, "closed by peer")

    def _handle(self, conn: Connection, frames: list[Frame], recv_ns: int) -> None:
        # latest-value: of several tracking frames in one batch only the newest is decoded
        last_tracking = -1
        for i, fr in enumerate(frames):
            if fr.cmd == CMD_STATE_JSON and fr.payload.startswith(_TRACKING_PREFIX):
                last_tracking = i
        for i, fr in enumerate(frames):
            if conn.closed:
                return
            conn.frames_in += 1
            try:
                self._frame(conn, fr, i < last_tracking, recv_ns)
            except Exception as exc:  # noqa: BLE001 - one bad frame is dropped; the headset stays
                self.bad.add(
                    "internal_error",
                    f"cmd 0x{fr.cmd:02X} from {conn.who()}: {type(exc).__name__}: {exc}",
                    exc_info=exc,
                )

    def _frame(self, conn: Connection, fr: Frame, superseded: bool, recv_ns: int) -> None:
        cmd = fr.cmd
        if cmd in IDENTIFYING_COMMANDS:
            self._identify(conn, fr)
            return
        if conn.serial is None:
            self.bad.add("before_identification", f"cmd 0x{cmd:02X} from {conn.addr[0]}")
            return
        if self.on_raw is not None:
            self.on_raw(conn.serial, fr, recv_ns)
        if cmd == CMD_HEARTBEAT:
            conn.last_heartbeat = self.clock()
        elif cmd == CMD_VERSION:
            self._version(conn, fr)
        elif cmd == CMD_STATE_JSON:
            if superseded and fr.payload.startswith(_TRACKING_PREFIX):
                self.bad.add("superseded", f"{conn.serial}")
                return
            self._state_json(conn, fr, recv_ns)
        elif cmd == CMD_CUSTOM_TO_PC:
            conn.last_custom = fr.payload

    def _version(self, conn: Connection, fr: Frame) -> None:
        parts = fr.payload.decode("utf-8", "replace").split("|")
        version = parts[2] if len(parts) > 2 else (parts[-1] if parts else "")
        if bounded_name(version):
            conn.app_version = version
        else:
            self.bad.add("bad_string", f"app version {version[:40]!r} from {conn.who()}")

    def _parser_counts(self, conn: Connection) -> None:
        pc = conn.parser
        who = conn.serial or conn.addr[0]
        for kind in ("bad_tail", "oversize", "unknown_cmd"):
            n = getattr(pc, kind) - conn.seen.get(kind, 0)
            if n:
                self.bad.add(kind, who, n)
                conn.seen[kind] = getattr(pc, kind)
        # junk counted after the frame-level kinds (each rescan also skips a byte)
        self.bad.add("junk_bytes", who, pc.junk_bytes - conn.seen_junk)
        conn.seen_junk = pc.junk_bytes
        conn.seen_bad = pc.bad_tail + pc.oversize + pc.unknown_cmd

    def _identify(self, conn: Connection, fr: Frame) -> None:
        text = fr.payload.decode("utf-8", "replace")
        sn, _, status = text.partition("|")
        sn = sn.strip()
        if not bounded_name(sn):
            self.bad.add("json", f"identification without a usable serial: {text[:40]!r}")
            self._close(conn, "bad identification")
            return
        if self.settings.allow_serials and sn not in self.settings.allow_serials:
            self.bad.add("not_allowed", f"serial {sn!r} from {conn.addr[0]}")
            self.refused += 1
            self._close(conn, f"serial {sn!r} not in allow_serials")
            return
        conn.status = int(status) if _STATUS.fullmatch(status) else -1
        if conn.serial == sn:
            self._link("status", sn, conn.status)
            return
        old = self._by_serial.get(sn)
        if old is not None and old is not conn:
            self.replaced += 1
            log.info(
                "%s: %s reconnected from %s:%d; closing its old socket", self.profile.name, sn, *conn.addr
            )
            self._close(old, "replaced by a new connection of the same serial")
        if conn.serial is not None:  # the app re-identifies when the enterprise serial arrives
            self._rekey(conn.serial, sn)
        conn.serial = sn
        conn.identified_at = self.clock()
        self._by_serial[sn] = conn
        self.ever_connected = True
        log.info("%s: headset %s identified (%s:%d)", self.profile.name, sn, *conn.addr)
        self._link("found", sn, conn.status)

    def _rekey(self, old: str, new: str) -> None:
        log.info("%s: %s now identifies as %s", self.profile.name, old, new)
        self._by_serial.pop(old, None)
        self._link("lost", old, -1)
        with self._driver_lock:
            if self._driver == old and not self.settings.serial:
                self._driver = new  # the same headset (same socket) keeps driving

    def _link(self, event: str, serial: str, status: int) -> None:
        if self.on_link is None:
            return
        try:
            self.on_link(event, serial, status)
        except Exception as exc:  # noqa: BLE001 - a listener's bug must not cost the headset its link
            self.bad.add(
                "internal_error", f"on_link({event}, {serial}): {type(exc).__name__}: {exc}", exc_info=exc
            )

    def _take_the_drive(self, conn: Connection) -> None:
        """Trust on first use: with nobody driving, the headset whose tracking frame this is drives."""
        with self._driver_lock:
            if self._driver is not None or conn is self._released:
                return
            self._driver, self._released = conn.serial, None
        log.info(
            "%s: headset %s (%s:%d) drives this session (until released or restarted; other headsets "
            "are listed but never drive)",
            self.profile.name,
            conn.serial,
            *conn.addr,
        )

    def _state_json(self, conn: Connection, fr: Frame, recv_ns: int) -> None:
        msg = conn.decoder.decode_payload(fr.payload, recv_ns)
        if msg.kind == "tracking":
            frame = msg.frame
            assert frame is not None and conn.serial is not None
            if self._driver is None:
                self._take_the_drive(conn)
            conn.tracking += 1
            conn.latest = frame
            self._frames.publish()
            conn.rates.add(frame)
            if self.on_frame is not None:
                self.on_frame(conn.serial, frame)
        elif msg.kind == "timeTest" and conn.rtt_sent:
            self._rtt(conn)

    def _rtt(self, conn: Connection) -> None:
        conn.rtt_ms = round((self.clock() - conn.rtt_sent) * 1e3, 3)
        conn.rtt_sent = 0.0
        conn.rtt_min_ms = conn.rtt_ms if conn.rtt_min_ms is None else min(conn.rtt_min_ms, conn.rtt_ms)
        conn.rtt_max_ms = conn.rtt_ms if conn.rtt_max_ms is None else max(conn.rtt_max_ms, conn.rtt_ms)
        conn.rtt_count += 1

    def _log_waiting(self, now: float) -> None:
        self._next_waiting = now + self.settings.waiting_log_interval_s
        log.info(
            "%s: waiting for a headset on %s:%d (see xrtk doctor)",
            self.profile.name,
            self.settings.bind,
            self.port,
        )

    def _timers(self, now: float) -> None:
        s = self.settings
        self.timer_rounds += 1
        if not self.ever_connected and now >= self._next_waiting:
            self._log_waiting(now)
        for conn in list(self._conns.values()):
            if not conn.closed:
                self._conn_timers(conn, now)
        if self._announcer is not None and now >= self._next_announce:
            self._next_announce = now + s.discovery_interval_s
            self._announcer.announce()

    def _conn_timers(self, conn: Connection, now: float) -> None:
        s = self.settings
        if conn.serial is None:
            if now - conn.accepted > s.identify_timeout_s:
                self.bad.add("ident_timeout", f"{conn.addr[0]}:{conn.addr[1]}")
                self._close(conn, f"no identification within {s.identify_timeout_s} s")
            return
        since = max(conn.last_heartbeat, conn.identified_at)
        if now - since > s.heartbeat_timeout_s:
            self.bad.add("heartbeat_timeout", f"{conn.serial}")
            self._close(conn, f"no heartbeat for {s.heartbeat_timeout_s} s")
            return
        conn.rates.tick(now)
        if s.rtt_interval_s > 0:
            if conn.rtt_sent == 0.0:
                if now - conn.rtt_last >= s.rtt_interval_s:
                    conn.rtt_last = conn.rtt_sent = now
                    self._send(conn, encode_frame(CMD_CONTROL_JSON, _TIME_TEST_JSON))
            elif now - conn.rtt_sent > 10.0:
                conn.rtt_sent = 0.0  # lost probe: the next one goes out on the following tick
                conn.rtt_lost += 1

    def _drain_outq(self) -> None:
        if not self._outq:
            return
        with self._outq_lock:
            items, self._outq = self._outq, []
        for serial, data in items:
            sn = serial or self._driver
            conn = self._by_serial.get(sn) if sn else None
            if conn is None:
                self.bad.add("send_failed", f"no connected headset {sn!r}")
                continue
            self._send(conn, data)

    def _send(self, conn: Connection, data: bytes) -> None:
        if conn.closed:
            return
        conn.outbuf += data
        if len(conn.outbuf) > 1 << 20:
            self.bad.add("send_failed", f"{conn.serial}: 1 MiB unsent; closing")
            self._close(conn, "not reading")
            return
        self._flush(conn)

    def _flush(self, conn: Connection) -> None:
        try:
            n = conn.sock.send(conn.outbuf)
            del conn.outbuf[:n]
        except (BlockingIOError, InterruptedError):
            pass
        except OSError as exc:
            self.bad.add("send_failed", f"{conn.serial}: {exc}")
            self._close(conn, "send failed")
            return
        if self._sel is not None:
            events = selectors.EVENT_READ | (selectors.EVENT_WRITE if conn.outbuf else 0)
            try:
                self._sel.modify(conn.sock, events, conn)
            except (KeyError, ValueError, OSError):
                pass

    def _close(self, conn: Connection, reason: str | None) -> None:
        if conn.closed:
            return
        conn.closed = True
        pending = conn.parser.reset()
        if pending and reason is not None:
            self.bad.add(
                "truncated", f"{pending} bytes of an unfinished frame from {conn.serial or conn.addr[0]}"
            )
        try:
            if self._sel is not None:
                self._sel.unregister(conn.sock)
        except (KeyError, ValueError, OSError):
            pass
        fd = next((k for k, v in self._conns.items() if v is conn), None)
        if fd is not None:
            del self._conns[fd]
        if conn.serial is not None and self._by_serial.get(conn.serial) is conn:
            del self._by_serial[conn.serial]
            self._link("lost", conn.serial, conn.status)
        try:
            conn.sock.close()
        except OSError:
            pass
        self.disconnects += 1
        if reason:
            log.info("%s: %s disconnected: %s", self.profile.name, conn.who(), reason)
            if conn.serial is not None and conn.serial == self._driver and conn.serial not in self._by_serial:
                log.info(
                    "%s: the driving headset %s is gone: no frames (the robot holds) until it reconnects "
                    "or the session releases it",
                    self.profile.name,
                    conn.serial,
                )
