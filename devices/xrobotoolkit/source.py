"""The ``pico`` and ``quest`` XR sources: one implementation (the headset link), two device profiles."""

from __future__ import annotations

from typing import Any

from xrtk.devices.xrobotoolkit.server import PICO, QUEST, DeviceProfile, HeadsetServer, ServerSettings
from xrtk.interfaces import BuildContext, XRSource
from xrtk.types import XRFrame


class XRoboToolkitSource(XRSource):
    """A headset running the XRoboToolkit app, connected straight to xrtk (no PC service, no SDK).

    ``connect()`` starts listening (and announcing, if ``discovery``); headsets may connect at any
    time after. ``latest()`` is the newest frame of the headset that drives the session (None until
    one arrives, and while it is disconnected); the choice is sticky until :meth:`release_headset`.
    ``wait_frame()`` returns the moment the server thread publishes a newer frame (``sync: xr``).
    ``send_control()`` queues 0x5F control JSON for the headset.
    """

    profile: DeviceProfile = PICO
    signals_frames = True

    def __init__(
        self, settings: ServerSettings, ctx: BuildContext | None = None, profile: DeviceProfile | None = None
    ):
        self.settings = settings
        if profile is not None:
            self.profile = profile
        self.ctx = ctx
        self.server = HeadsetServer(settings, self.profile)

    def connect(self) -> None:
        if not self.server.running:
            self.server.start()

    def close(self) -> None:
        self.server.stop()

    def latest(self) -> XRFrame | None:
        return self.server.latest()

    def wait_frame(self, after: XRFrame | None, timeout_s: float) -> XRFrame | None:
        return self.server.wait_frame(after, timeout_s)

    def health(self) -> dict[str, Any]:
        return self.server.health()

    def headsets(self) -> list[dict[str, Any]]:
        """Every connected headset (serial, address, ``driving``, rates, ...), driving or not."""
        return self.server.headsets()

    def release_headset(self) -> str | None:
        return self.server.release()

    def send_control(self, function_name: str, value: str = "", serial: str | None = None) -> None:
        self.server.send_control(function_name, value, serial)

    @property
    def port(self) -> int:
        return self.server.port


class PicoSource(XRoboToolkitSource):
    """PICO 4 Ultra (or any PICO) running the XRoboToolkit app."""

    profile = PICO


class QuestSource(XRoboToolkitSource):
    """Meta Quest 3 running the XRoboToolkit Quest app (same protocol, no body trackers)."""

    profile = QUEST
