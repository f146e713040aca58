"""XRoboToolkit headsets (PICO, Quest) talking straight to xrtk: the headset app's wire protocol in pure Python.

Modules: :mod:`.framing` (binary frames, reassembly, resync), :mod:`.decode` (tracking JSON ->
XRFrame, validation), :mod:`.server` (TCP server: identification, heartbeats, several headsets,
allowlists, RTT, discovery), :mod:`.discovery` (UDP 0x7E announcer, interfaces), :mod:`.encode`
(the headset side of the format), :mod:`.emulator` (a loopback headset), :mod:`.source` (the
``pico`` and ``quest`` XR sources), :mod:`.schema` (the ``xrtk xr dump`` JSON schema).
The wire format is described in docs/xr-protocol.md.
"""

from __future__ import annotations

from xrtk.hookspecs import Plugin, hookimpl


@hookimpl
def xrtk_xr_sources() -> list[Plugin]:
    from xrtk.devices.xrobotoolkit.server import ServerSettings
    from xrtk.devices.xrobotoolkit.source import PicoSource, QuestSource

    return [
        Plugin(
            "pico",
            PicoSource,
            ServerSettings,
            "PICO headset running the XRoboToolkit app, connected directly over TCP 63901 (no PC service)",
        ),
        Plugin(
            "quest",
            QuestSource,
            ServerSettings,
            "Meta Quest running the XRoboToolkit Quest app, connected directly over TCP 63901 (no PC service)",
        ),
    ]
