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
    ``send_control()`` queues 0x5F control JSON for the headset. With ``sdk_service`` the same
    headset link also serves SDK clients over gRPC (:mod:`.pcservice`), started and stopped with it.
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
        self.sdk_service: Any = None
        if settings.sdk_service:
            from xrtk.devices.xrobotoolkit.pcservice import load_service

            svc = load_service().PCService(settings.sdk_service_bind, settings.sdk_service_forward)
            self.sdk_service = svc
            self.server = HeadsetServer(settings, self.profile, on_raw=svc.on_raw, on_link=svc.on_link)
        else:
            self.server = HeadsetServer(settings, self.profile)

    def connect(self) -> None:
        if not self.server.running:
            self.server.start()
        svc = self.sdk_service
        if svc is not None and not svc.running:
            try:
                svc.start(self.server)
            except BaseException:
                self.server.stop()
                raise

    def close(self) -> None:
        if self.sdk_service is not None:
            self.sdk_service.stop()
        self.server.stop()

    def latest(self) -> XRFrame | None:
        return self.server.latest()

    def wait_frame(self, after: XRFrame | None, timeout_s: float) -> XRFrame | None:
        return self.server.wait_frame(after, timeout_s)

    def health(self) -> dict[str, Any]:
        out = self.server.health()
        if self.sdk_service is not None:
            out["sdk_service"] = self.sdk_service.health()
        return out

    def headsets(self) -> list[dict[str, Any]]:
        """Every connected headset (serial, address, ``driving``, rates, ...), driving or not."""
        return self.server.headsets()

    def release_headset(self) -> str | None:
        return self.server.release()

    def send_control(self, function_name: str, value: str = "", serial: str | None = None) -> bool:
        return self.server.send_control(function_name, value, serial)

    @property
    def port(self) -> int:
        return self.server.port


class PicoSource(XRoboToolkitSource):
    """PICO 4 Ultra (or any PICO) running the XRoboToolkit app."""

    profile = PICO


class QuestSource(XRoboToolkitSource):
    """Meta Quest 3 running the XRoboToolkit Quest app (same protocol, no body trackers)."""

    profile = QUEST
