"""WebXR: the headset's own browser as the XR client (Quest 3, PICO 4 Ultra, Vision Pro), no app to install.

Modules: :mod:`.server` (the page server: HTTPS/HTTP, the page files, WebSockets, token and origin
checks, the driving page), :mod:`.tls` (the self-signed certificate), :mod:`.wire` (the page's
binary tracking message -> XRFrame), :mod:`.profiles` (what each headset's browser exposes),
:mod:`.source` (the ``webxr`` XR source), :mod:`.emulate` (the page with an emulated Quest 3 in a
real browser, for tests and the benchmark); ``page/`` holds the page (index.html, xr.js).
docs/webxr.md tells how to open it on a headset.
"""

from __future__ import annotations

from xrtk.hookspecs import Plugin, hookimpl


@hookimpl
def xrtk_xr_sources() -> list[Plugin]:
    from xrtk.devices.webxr.source import WebXRSettings, WebXRSource

    return [
        Plugin(
            "webxr",
            WebXRSource,
            WebXRSettings,
            "a page in the headset's own browser (WebXR: Quest 3, PICO 4 Ultra, Vision Pro), no app to install",
        )
    ]
