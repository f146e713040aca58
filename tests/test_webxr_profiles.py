"""Which headset a page is, from its input profiles and user agent."""

from __future__ import annotations

from xrtk.devices.webxr import profiles

QUEST_UA = (
    "Mozilla/5.0 (X11; Linux x86_64; Quest 3) AppleWebKit/537.36 (KHTML, like Gecko) OculusBrowser/33.0 "
    "Chrome/126.0 VR Safari/537.36"
)


def test_profiles_are_told_apart():
    assert profiles.detect("", ["meta-quest-touch-plus", "oculus-touch-v3"]) is profiles.QUEST3
    assert profiles.detect(QUEST_UA, []) is profiles.QUEST3  # before any input source is seen
    assert profiles.detect("Mozilla/5.0 ... PicoBrowser/3.4", []) is profiles.PICO4U
    assert profiles.detect("", ["pico-4u", "generic-trigger"]) is profiles.PICO4U
    # Vision Pro's Safari says "Macintosh": its gaze-and-pinch input tells it
    mac = "Mozilla/5.0 (Macintosh; Intel Mac OS X 10_15_7) AppleWebKit/605.1.15 Version/18.0 Safari/605.1.15"
    assert profiles.detect(mac, ["generic-hand"], ["transient-pointer"]) is profiles.VISION_PRO
    assert profiles.detect(mac, []) is profiles.GENERIC


def test_what_each_exposes():
    assert not profiles.VISION_PRO.controllers and profiles.VISION_PRO.hands and not profiles.VISION_PRO.ar
    assert all(p.menu_button is None for p in profiles.PROFILES)  # the system keeps the menu button
    d = profiles.QUEST3.describe()
    assert d["model"] == "Meta Quest 3" and d["controllers"] and d["ar"]
