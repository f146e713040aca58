"""What each headset's browser exposes to the page, and how a page's device is recognised.

A profile is chosen from what the page reports in its ``hello`` (and again whenever its input
sources change): the WebXR input profile ids of its input sources (``XRInputSource.profiles``),
their target-ray modes, and the browser's user agent. The profile is reported in ``health()``
(``pages[i]["profile"]`` and ``device``) and names the gamepad index of a menu button where the
browser exposes one. docs/webxr.md has the table.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import asdict, dataclass
from typing import Any


@dataclass(frozen=True)
class PageProfile:
    """One headset's browser: what its WebXR session exposes.

    ``input_profiles`` / ``user_agent`` are substrings that recognise it (any one matches);
    ``controllers`` / ``hands`` / ``ar`` what it offers; ``menu_button`` the gamepad button index of
    the menu button (None: not exposed to pages, the system keeps it); ``transient_pointer``: the
    input is gaze-and-pinch (``targetRayMode`` "transient-pointer"), not a tracked controller.
    """

    name: str
    model: str
    browser: str
    controllers: bool
    hands: bool
    ar: bool
    menu_button: int | None = None
    transient_pointer: bool = False
    input_profiles: tuple[str, ...] = ()
    user_agent: tuple[str, ...] = ()
    notes: str = ""

    def describe(self) -> dict[str, Any]:
        """What ``health()["device"]`` says (the recognising patterns left out)."""
        return {k: v for k, v in asdict(self).items() if k not in ("input_profiles", "user_agent")}


QUEST3 = PageProfile(
    "quest3",
    "Meta Quest 3",
    "Meta Quest Browser",
    controllers=True,
    hands=True,
    ar=True,
    input_profiles=("meta-quest-touch-plus", "oculus-touch"),
    user_agent=("OculusBrowser", "Quest"),
    notes="Touch Plus controllers: trigger, squeeze, thumbstick + click, A/B/X/Y, thumbrest; the menu "
    "button is the system's (not exposed). Hands: 25 joints with radii (hand-tracking feature).",
)
PICO4U = PageProfile(
    "pico4u",
    "PICO 4 Ultra",
    "PICO Browser",
    controllers=True,
    hands=True,
    ar=True,
    input_profiles=("pico",),
    user_agent=("PicoBrowser", "PICO"),
    notes="PICO 4 Ultra controllers through the xr-standard mapping (trigger, grip, thumbstick + click, "
    "A/B/X/Y); the menu button is the system's. Hands: 25 joints with radii.",
)
VISION_PRO = PageProfile(
    "visionpro",
    "Apple Vision Pro",
    "Safari (visionOS)",
    controllers=False,
    hands=True,
    ar=False,
    transient_pointer=True,
    input_profiles=("transient-pointer",),
    user_agent=("visionOS", "Vision"),
    notes="hands only: 25 joints (hand-tracking feature), no controllers; a pinch is a transient-pointer "
    "input (gaze + pinch), listed in the page's input profiles but not turned into a controller. "
    "immersive-vr only (no immersive-ar).",
)
GENERIC = PageProfile(
    "generic",
    "a WebXR browser",
    "unknown",
    controllers=True,
    hands=True,
    ar=False,
    notes="not recognised: decoded through the xr-standard mapping, whatever it sends",
)
#: the recognised profiles, in the order they are tried
PROFILES: tuple[PageProfile, ...] = (QUEST3, PICO4U, VISION_PRO)


def detect(
    user_agent: str, input_profiles: Iterable[str], target_ray_modes: Iterable[str] = ()
) -> PageProfile:
    """The profile of a page: by its input sources' profile ids (and target-ray modes), then by its
    user agent; :data:`GENERIC` when nothing matches."""
    ids = [p.lower() for p in input_profiles] + [m.lower() for m in target_ray_modes]
    for prof in PROFILES:
        if any(key in i for key in prof.input_profiles for i in ids):
            return prof
    for prof in PROFILES:
        if any(key in user_agent for key in prof.user_agent):
            return prof
    return GENERIC
