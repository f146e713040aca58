"""Dexterous hand retargeting: control mode ``hand`` (backends ``fast`` and ``dex-retargeting``)."""

from __future__ import annotations

from xrtk.hookspecs import Plugin, hookimpl


@hookimpl
def xrtk_control_modes() -> list[Plugin]:
    from xrtk.plugins.hand.mode import HandMode, HandSettings

    return [
        Plugin(
            "hand",
            HandMode,
            HandSettings,
            "OpenXR hand -> dexterous hand joints (vector/position/DexPilot; fast or dex-retargeting)",
        )
    ]
