"""XR source ``replay``: plays back recorded headset sessions through the same decoder as a live headset.

Two kinds of file (told apart by their first line):

* **xrtk raw XR session logs** (``xrtk xr record``), JSON lines, UTF-8::

      {"format": "xrtk-xr-log", "version": 1, "profile": "pico", "created_unix_ns": 1733287634681000000, ...}
      {"t": 0, "unix_ns": 1733287634681000000, "serial": "PA94...", "cmd": 25, "stamp": 1733287634681, "payload": "PA94...|-1"}
      {"t": 11104093, "unix_ns": ..., "serial": "PA94...", "cmd": 109, "stamp": ..., "payload": "{\\"functionName\\":\\"Tracking\\",..."}

  line 1 is a header; every following line is one frame received from an identified headset:
  ``t`` ns since the log started (receive time, monotonic clock), ``unix_ns`` wall clock at
  receipt, ``serial`` the headset, ``cmd`` the command byte, ``stamp`` the headset's own
  (unvalidated, Unix ms) frame stamp, and the payload exactly as received: ``payload`` (text)
  when it is valid UTF-8, else ``payload_b64`` (base64). Replaying decodes the 0x6D frames.

* **headset Data Collection files** ``trackingData_<yyyyMMdd_HHmmss>.txt`` (spec section 6): line 1
  the camera parameters (``notice``, ``cameraExtrinsics``, ``cameraIntrinsics``), then one tracking
  object per line (no envelope); timing comes from each line's ``timeStampNs``.

``path: ""`` plays a built-in 12 s session: the synthetic operator written in the headset's wire
format and decoded back (so a pipeline works with ``type: replay`` and no file). ``speed`` 1.0 is
real time, 2.0 twice as fast, 0 as fast as the consumer asks (each ``latest()`` call is the next
frame); ``loop`` restarts at the end (otherwise the last frame stays, and its age grows).
"""

from __future__ import annotations

import base64
import json
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any, Literal

import msgspec

from xrtk.devices.xrobotoolkit.badinput import BadInput
from xrtk.devices.xrobotoolkit.decode import TrackingDecoder
from xrtk.devices.xrobotoolkit.framing import CMD_STATE_JSON
from xrtk.errors import DeviceError
from xrtk.hookspecs import Plugin, hookimpl
from xrtk.interfaces import BuildContext, XRSource
from xrtk.settings import setting
from xrtk.types import XRFrame

LOG_FORMAT = "xrtk-xr-log"
LOG_VERSION = 1
BUILTIN_SECONDS = 12.0
BUILTIN_RATE_HZ = 90.0


class _LogLine(msgspec.Struct):
    t: int = 0
    serial: str = ""
    cmd: int = 0
    payload: str | None = None
    payload_b64: str | None = None
    unix_ns: int = 0
    stamp: int = 0


_LINE = msgspec.json.Decoder(_LogLine)
_DC_STAMP = msgspec.json.Decoder(dict)


class SessionLogWriter:
    """Writes an xrtk raw XR session log (format above). ``write(serial, cmd, payload, stamp, recv_ns)``."""

    def __init__(self, path: str | Path, profile: str = "pico", note: str = ""):
        from xrtk import __version__

        self._clock = time.monotonic_ns
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._fh: IO[str] = open(self.path, "w", encoding="utf-8")
        self.t0_ns = self._clock()
        self.lines = 0
        header = {
            "format": LOG_FORMAT,
            "version": LOG_VERSION,
            "profile": profile,
            "created_unix_ns": time.time_ns(),
            "xrtk": __version__,
            "note": note,
        }
        self._fh.write(json.dumps(header) + "\n")

    def write(
        self, serial: str, cmd: int, payload: bytes, stamp: int = 0, recv_ns: int | None = None
    ) -> None:
        recv_ns = self._clock() if recv_ns is None else recv_ns
        rec: dict[str, Any] = {
            "t": max(0, recv_ns - self.t0_ns),
            "unix_ns": time.time_ns(),
            "serial": serial,
            "cmd": cmd,
            "stamp": stamp,
        }
        try:
            rec["payload"] = payload.decode("utf-8")
        except UnicodeDecodeError:
            rec["payload_b64"] = base64.b64encode(payload).decode("ascii")
        self._fh.write(json.dumps(rec, ensure_ascii=False) + "\n")
        self.lines += 1

    def flush(self) -> None:
        self._fh.flush()

    def close(self) -> None:
        if not self._fh.closed:
            self._fh.close()


@dataclass
class ReplaySettings:
    """Playback of a recorded session. Times in seconds."""

    path: str = setting(
        "", "xrtk raw XR log (xrtk xr record) or headset trackingData_*.txt; empty: the built-in 12 s session"
    )
    speed: float = setting(1.0, "1 = real time, 2 = twice as fast, 0 = one frame per latest() call", min=0.0)
    loop: bool = setting(True, "start again at the end (else the last frame stays)")
    serial: str = setting("", "headset to play from a multi-headset log (empty: the first)")
    format: Literal["auto", "xrtk", "datacollection"] = setting(
        "auto", "file kind (auto: from the first line)"
    )
    quat_tolerance: float = setting(0.02, "as for the pico source", min=0.0)


class _Entry:
    __slots__ = ("kind", "t_ns", "text")

    def __init__(self, t_ns: int, kind: str, text: str):
        self.t_ns = t_ns
        self.kind = kind  # "payload" (0x6D payload) | "object" (inner tracking object)
        self.text = text


class ReplaySource(XRSource):
    """Plays a session file (or the built-in session) as if a headset were sending it now."""

    live = False  # a file streams at once: no frame before the loop starts is an error
    signals_frames = True  # wait_frame sleeps exactly until the next frame is due

    def __init__(self, settings: ReplaySettings, ctx: BuildContext | None = None):
        self.settings = settings
        self._clock = time.monotonic_ns  # replaceable in tests
        self.path = (
            ctx.resolve(settings.path)
            if (ctx is not None and settings.path)
            else (Path(settings.path).expanduser() if settings.path else None)
        )
        self.bad = BadInput(prefix="replay")
        self.decoder = TrackingDecoder(self.bad, "replay", settings.quat_tolerance)
        self.kind = ""
        self.header: dict[str, Any] = {}
        self._fh: IO[str] | None = None
        self._body_offset = 0
        self._pending: _Entry | None = None
        self._t0_file: int | None = None
        self._start_ns = 0
        self._frame: XRFrame | None = None
        self._stepped = False  # speed 0: wait_frame took the next frame; the next latest() returns it
        self._eof = False
        self.frames = 0
        self.loops = 0
        self.skipped = 0
        self.connected = False
        self._builtin_n = 0
        self._builtin_op: Any = None

    # -- lifecycle -----------------------------------------------------------------------------
    def connect(self) -> None:
        if self.path is None:
            from xrtk.devices.synthetic import SyntheticOperator, SyntheticSettings

            self.kind = "builtin"
            self._builtin_op = SyntheticOperator(SyntheticSettings())
        else:
            if not self.path.is_file():
                raise DeviceError(f"replay: no such file {str(self.path)!r}")
            self._fh = open(self.path, encoding="utf-8", errors="replace")
            first = self._fh.readline()
            try:
                head = json.loads(first)
            except json.JSONDecodeError:
                head = None
            fmt = self.settings.format
            if fmt == "auto":
                if isinstance(head, dict) and head.get("format") == LOG_FORMAT:
                    fmt = "xrtk"
                elif isinstance(head, dict):
                    fmt = "datacollection"
                else:
                    self._fh.close()
                    raise DeviceError(
                        f"replay: {self.path} is neither an xrtk XR log nor a headset trackingData file "
                        f"(first line is not a JSON object)"
                    )
            self.kind = fmt
            self.header = head if isinstance(head, dict) else {}
            if fmt == "datacollection" and isinstance(head, dict) and "notice" not in head:
                self._fh.seek(0)  # no camera line: the first line is already tracking
            self._body_offset = self._fh.tell()
        self._start_ns = self._clock()
        self._t0_file = None
        self._eof = False
        self.connected = True

    def close(self) -> None:
        self.connected = False
        if self._fh is not None:
            self._fh.close()
            self._fh = None

    # -- reading entries -----------------------------------------------------------------------
    def _next_entry(self) -> _Entry | None:
        if self.kind == "builtin":
            n = self._builtin_n
            if n >= int(BUILTIN_SECONDS * BUILTIN_RATE_HZ):
                return None
            self._builtin_n += 1
            return _Entry(int(n * 1e9 / BUILTIN_RATE_HZ), "builtin", str(n))
        fh = self._fh
        assert fh is not None
        while True:
            line = fh.readline()
            if not line:
                return None
            line = line.strip()
            if not line:
                continue
            if self.kind == "xrtk":
                try:
                    rec = _LINE.decode(line)
                except (msgspec.DecodeError, msgspec.ValidationError):
                    self.bad.add("json", "unreadable log line")
                    continue
                if rec.cmd != CMD_STATE_JSON:
                    continue
                want = self.settings.serial or self.header.setdefault("_first_serial", rec.serial)
                if rec.serial != want:
                    continue
                text = rec.payload
                if text is None:
                    try:
                        text = base64.b64decode(rec.payload_b64 or "").decode("utf-8")
                    except (ValueError, UnicodeDecodeError):
                        self.bad.add("utf8", "log line payload")
                        continue
                return _Entry(rec.t, "payload", text)
            # data collection: the stamp is inside the object
            i = line.find('"timeStampNs":')
            t_ns = 0
            if i >= 0:
                j = i + 14
                k = j
                while k < len(line) and (line[k].isdigit() or line[k] == "-"):
                    k += 1
                try:
                    t_ns = int(line[j:k])
                except ValueError:
                    t_ns = 0
            return _Entry(t_ns, "object", line)

    def _rewind(self) -> None:
        if self.kind == "builtin":
            self._builtin_n = 0
        else:
            assert self._fh is not None
            self._fh.seek(self._body_offset)
        self._t0_file = None
        self._start_ns = self._clock()
        self.loops += 1

    def _decode(self, e: _Entry, now_ns: int) -> XRFrame | None:
        if e.kind == "builtin":
            from xrtk.devices.xrobotoolkit.encode import tracking_payload

            f = self._builtin_op.frame_at(e.t_ns / 1e9)
            f.device_stamp_ns = time.time_ns()
            msg = self.decoder.decode_payload(tracking_payload(f, exact=False), now_ns)
            frame = msg.frame
        elif e.kind == "payload":
            msg = self.decoder.decode_payload(e.text.encode("utf-8"), now_ns)
            frame = msg.frame
        else:
            frame = self.decoder.decode_tracking(e.text, now_ns)
        if frame is not None:
            frame.source = "replay"
            self.frames += 1
        return frame

    # -- XRSource ------------------------------------------------------------------------------
    def latest(self) -> XRFrame | None:
        if not self.connected:
            return None
        now = self._clock()
        if self.settings.speed <= 0:
            if self._stepped:
                self._stepped = False
                return self._frame
            return self._step(now)
        elapsed = (now - self._start_ns) * self.settings.speed
        due: _Entry | None = None
        rewound = False
        while True:
            e = self._pending if self._pending is not None else self._next_entry()
            self._pending = None
            if e is None:  # end of the file
                if due is not None:
                    break  # deliver the last frame first; the next call starts again
                if self.settings.loop and not rewound and self.frames > 0:
                    self._rewind()
                    rewound = True
                    elapsed = (now - self._start_ns) * self.settings.speed
                    continue
                self._eof = True
                break
            if self._t0_file is None:
                self._t0_file = e.t_ns
            if e.t_ns - self._t0_file <= elapsed:
                if due is not None:
                    self.skipped += 1
                due = e
                continue
            self._pending = e
            break
        if due is not None:
            f = self._decode(due, now)
            if f is not None:
                self._frame = f
        return self._frame

    def wait_frame(self, after: XRFrame | None, timeout_s: float) -> XRFrame | None:
        """The next frame once it is due (sleeping until then, at most ``timeout_s``); at speed 0 the
        next frame at once (the following :meth:`latest` returns that one, it does not step again)."""
        if self.connected and self.settings.speed <= 0:
            frame = self._step(self._clock())
            self._stepped = True
            return frame
        frame = self.latest()
        if frame is not None and frame is not after:
            return frame
        due = self._due_ns()
        wait = timeout_s if due is None else min(timeout_s, max(0.0, (due - self._clock()) / 1e9))
        time.sleep(wait)
        return self.latest()

    def _due_ns(self) -> int | None:
        """When the next entry is due on the monotonic clock (None: not known, or no more entries)."""
        e = self._pending
        if e is None or self._t0_file is None or not self.connected:
            return None
        return self._start_ns + round((e.t_ns - self._t0_file) / self.settings.speed)

    def _step(self, now: int) -> XRFrame | None:
        for _ in range(1000):  # skip undecodable entries, but never spin forever
            e = self._next_entry()
            if e is None:
                if not self.settings.loop:
                    self._eof = True
                    return self._frame
                self._rewind()
                e = self._next_entry()
                if e is None:
                    return self._frame
            f = self._decode(e, now)
            if f is not None:
                self._frame = f
                return f
        return self._frame

    def _entries(self) -> Iterator[tuple[int, _Entry]]:
        """(ns since the first entry, entry) of every entry once (ignores ``speed`` and ``loop``)."""
        if not self.connected:
            self.connect()
        self._rewind()
        self.loops -= 1
        t0 = None
        while (e := self._next_entry()) is not None:
            t0 = e.t_ns if t0 is None else t0
            yield e.t_ns - t0, e

    def frames_iter(self) -> Iterator[XRFrame]:
        """Every frame of the file once, as fast as possible (ignores ``speed`` and ``loop``)."""
        for _, f in self.timed_frames():
            yield f

    def timed_frames(self) -> Iterator[tuple[float, XRFrame]]:
        """(seconds since the first entry, frame) of every frame once, as fast as possible."""
        for t_ns, e in self._entries():
            f = self._decode(e, self._clock())
            if f is not None:
                yield t_ns / 1e9, f

    def payloads(self) -> Iterator[tuple[int, bytes]]:
        """(ns since the first entry, 0x6D tracking payload as a headset sends it) of every entry once."""
        from xrtk.devices.xrobotoolkit.encode import envelope, tracking_payload

        for t_ns, e in self._entries():
            if e.kind == "builtin":
                yield t_ns, tracking_payload(self._builtin_op.frame_at(e.t_ns / 1e9), exact=False)
            elif e.kind == "payload":
                yield t_ns, e.text.encode("utf-8")
            else:
                yield t_ns, envelope("Tracking", e.text).encode("utf-8")

    @property
    def serial(self) -> str:
        """The headset played (the chosen or first serial of an xrtk log; "" for other files)."""
        return self.settings.serial or str(self.header.get("_first_serial", ""))

    @property
    def finished(self) -> bool:
        return self._eof

    def health(self) -> dict[str, Any]:
        return {
            "kind": self.kind,
            "path": str(self.path) if self.path else "(built-in session)",
            "frames": self.frames,
            "loops": self.loops,
            "skipped": self.skipped,
            "finished": self._eof,
            "bad_input": self.bad.snapshot(),
            "implausible": self.decoder.implausible.snapshot(),
        }


@hookimpl
def xrtk_xr_sources() -> list[Plugin]:
    return [
        Plugin(
            "replay",
            ReplaySource,
            ReplaySettings,
            "plays xrtk XR logs (xrtk xr record) or headset trackingData_*.txt files, real time or faster",
        )
    ]
