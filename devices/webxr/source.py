"""The ``webxr`` XR source: a page in the headset's own browser, no app to install.

``connect()`` acquires the page server (:class:`~xrtk.devices.webxr.server.WebXRServer`, shared
with the ``webxr`` video sink), which prints the page URL with its token (and a QR code). The page
streams one binary tracking message per XR frame (:mod:`.wire`); each page's messages are decoded
into XRFrames in the ``pico`` source's frame and conventions. ``latest()`` is the newest frame of
the page that drives (sticky, the app path's rule: :meth:`release_headset` lets go), None while it
is disconnected; a page that stops sending (closed, exited VR, lost) ages out in the operator gate
exactly like a vanished headset. ``health()`` and ``headsets()`` have the app path's shape (one row
per page, ``serial`` = the page id), so ``xrtk xr monitor`` shows both alike.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from xrtk.devices.webxr import profiles
from xrtk.devices.webxr.server import Page, WebXRServer, WebXRServerSettings, log
from xrtk.devices.webxr.wire import TrackingDecoder
from xrtk.devices.xrobotoolkit.server import Rates, _buttons
from xrtk.errors import DeviceError
from xrtk.interfaces import BuildContext, FrameSignal, XRSource
from xrtk.plausibility import KINDS as IMPLAUSIBLE_KINDS
from xrtk.plausibility import KindCounter, PlausibilityLimits
from xrtk.settings import setting
from xrtk.types import XRFrame

#: what a page can never send (no PICO body trackers in WebXR)
UNSUPPORTED = ("body", "trackers")


@dataclass
class WebXRSettings(WebXRServerSettings):
    """The ``webxr`` XR source: the page server's settings plus the decoder's."""

    quat_tolerance: float = setting(
        0.02, "allowed deviation of a quaternion's norm from 1; beyond it the section is dropped", min=0.0
    )
    limits: PlausibilityLimits = setting(
        factory=PlausibilityLimits,
        doc="plausibility limits on decoded values (as for pico; docs/xr-protocol.md)",
    )


class _Stream:
    """One page's tracking: its decoder, newest frame, rates."""

    def __init__(self, page: Page, decoder: TrackingDecoder, now: float):
        self.page = page
        self.decoder = decoder
        self.latest: XRFrame | None = None
        self.rates = Rates(now, UNSUPPORTED)
        self.frames = 0
        self.tracking = 0
        self.open = True


class WebXRSource(XRSource):
    """The ``webxr`` XR source (see the module docstring)."""

    signals_frames = True

    def __init__(
        self,
        settings: WebXRSettings,
        ctx: BuildContext | None = None,
        on_frame: Callable[[str, XRFrame], None] | None = None,
    ):
        self.settings = settings
        self.ctx = ctx
        self.on_frame = on_frame
        self.server: WebXRServer | None = None
        self.implausible = KindCounter(IMPLAUSIBLE_KINDS, log, "webxr source: implausible values")
        self._streams: dict[str, _Stream] = {}
        self._frames = FrameSignal()
        self._final: dict[str, Any] = {
            "profile": "webxr", "listen": "", "selected": None, "headsets": [], "ever_connected": False,
            "bad_input": {}, "implausible": {},
        }  # fmt: skip

    # -- Device ----------------------------------------------------------------------------------
    def connect(self) -> None:
        if self.server is not None:
            return
        srv = WebXRServer.acquire(self.settings)
        if srv.tracking is not None and srv.tracking is not self:
            srv.release()
            raise DeviceError(
                f"webxr: another webxr XR source already uses the page server on port {srv.port}"
            )
        srv.tracking = self
        ctx = self.ctx
        if ctx is not None:
            srv.describe(
                robot=ctx.description.name if ctx.description is not None else "",
                pipeline=ctx.spec.name if ctx.spec is not None else "",
            )
        self.server = srv

    def close(self) -> None:
        if self.server is not None:
            self._final = {**self.health(), "headsets": []}  # what the run summary reports after close
        srv, self.server = self.server, None
        if srv is not None:
            if srv.tracking is self:
                srv.tracking = None
            srv.release()

    # -- TrackingSink (called on the server's loop) -----------------------------------------------
    def open(self, page: Page) -> Callable[[bytes], None]:
        srv = self.server
        assert srv is not None
        dec = TrackingDecoder(
            srv.bad,
            self.implausible,
            self.settings.limits,
            self.settings.quat_tolerance,
            self.settings.max_message_bytes,
        )
        stream = _Stream(page, dec, time.monotonic())
        self._streams[page.id] = stream

        def consume(data: bytes) -> None:
            self._message(stream, data)

        return consume

    def closed(self, page: Page) -> None:
        s = self._streams.get(page.id)
        if s is not None and s.page is page:
            s.open = False
            s.latest = None
            srv = self.server
            if srv is None or srv.driver != page.id:  # pages come and go: keep only the driver's
                del self._streams[page.id]
            self._frames.publish()  # a loop waiting for frames sees at once that none come

    def _message(self, s: _Stream, data: bytes) -> None:
        srv = self.server
        if srv is None:  # closing: the server's loop may still hand over a message
            return
        s.frames += 1
        dec = s.decoder
        dec.menu_button = s.page.profile.menu_button
        frame = dec.decode(data)
        s.rates.tick(time.monotonic())
        if frame is None:
            return
        s.tracking += 1
        s.latest = frame
        s.rates.add(frame)
        if srv.driver is None:
            srv.claim(s.page)
        if srv.driver == s.page.id:
            self._frames.publish()
        if self.on_frame is not None:
            self.on_frame(s.page.id, frame)

    # -- XRSource --------------------------------------------------------------------------------
    def latest(self) -> XRFrame | None:
        srv = self.server
        pid = srv.driver if srv is not None else None
        s = self._streams.get(pid) if pid is not None else None
        return s.latest if s is not None and s.open else None

    def wait_frame(self, after: XRFrame | None, timeout_s: float) -> XRFrame | None:
        return self._frames.wait(self.latest, after, timeout_s)

    def release_headset(self) -> str | None:
        return self.server.release_driver() if self.server is not None else None

    def headsets(self) -> list[dict[str, Any]]:
        """One row per page with an open tracking socket (the app path's headset rows)."""
        srv = self.server
        if srv is None:
            return []
        now = time.monotonic()
        rows = []
        for s in list(self._streams.values()):
            if not s.open:
                continue
            s.rates.tick(now)
            f, page = s.latest, s.page
            rows.append(
                {
                    "serial": page.id,
                    "driving": page.driving,
                    "address": page.address,
                    "app_version": page.profile.browser
                    if page.profile is not profiles.GENERIC
                    else page.user_agent[:40],
                    "profile": page.profile.name,
                    "session": page.session,
                    "connected_s": round(now - page.connected_at, 1),
                    "frames": s.frames,
                    "tracking_frames": s.tracking,
                    "rates_hz": dict(s.rates.rates),
                    "frame_age_s": None if f is None else round((time.monotonic_ns() - f.recv_ns) / 1e9, 4),
                    "rtt_ms": page.rtt_ms,
                    "input_mode": None if f is None else f.input_mode,
                    "buttons": {} if f is None else _buttons(f),
                    "input_profiles": list(page.input_profiles),
                }
            )
        return rows

    def health(self) -> dict[str, Any]:
        srv = self.server
        if srv is None:
            return dict(self._final)
        driver = srv.pages.get(srv.driver) if srv.driver else None
        device = (driver.profile if driver is not None else profiles.GENERIC).describe()
        device.update(
            predict_time="the XR frame's time (ms of the page's clock) x 1000", unsupported=list(UNSUPPORTED)
        )
        h = srv.health()
        return {
            "profile": "webxr",
            "device": device,
            "listen": h["listen"],
            "url": h["url"],
            "tls": h["tls"],
            "selected": srv.driver,
            "pinned": False,
            "ever_connected": srv.ever_connected,
            "headsets": self.headsets(),
            "pages": h["pages"],
            "accepted": h["accepted"],
            "refused": h["refused"],
            "replaced": 0,
            "disconnects": h["disconnects"],
            "bad_input": h["bad_input"],
            "implausible": self.implausible.snapshot(),
            "discovery": None,
        }

    @property
    def port(self) -> int:
        return self.server.port if self.server is not None else 0

    @property
    def url(self) -> str:
        return self.server.url if self.server is not None else ""
