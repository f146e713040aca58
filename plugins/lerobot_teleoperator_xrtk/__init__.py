"""LeRobot teleoperator ``xrtk``: a headset drives LeRobot's robots through an xrtk pipeline.

LeRobot's convention for third-party devices: this top-level package registers the config class
``XrtkTeleoperatorConfig`` under ``--teleop.type=xrtk`` when imported, and LeRobot finds the device
class ``XrtkTeleoperator`` next to it. It ships inside the ``xrtk`` distribution (``pip install
"xrtk[lerobot]"``), so LeRobot's scripts load it with ``--teleop.discover_packages_path=
lerobot_teleoperator_xrtk`` (their automatic scan imports distributions *named*
``lerobot_teleoperator_*``). docs/ecosystem.md has the commands.

Modules: ``robot`` (xrtk robot ``lerobot-teleop``: the robot's kinematic model and units) and
``driver`` (the pipeline stepped per action) need no lerobot; ``config_xrtk`` and
``xrtk_teleoperator`` are the LeRobot classes. xrtk's own plugin discovery imports this package
for ``robot``; the LeRobot classes are then imported only when lerobot already is (a LeRobot
process) or on first use of their names, so ``xrtk run`` never pays for importing lerobot.
"""

from __future__ import annotations

import importlib
import sys
from typing import Any

__all__ = ["XrtkTeleoperator", "XrtkTeleoperatorConfig"]

_LEROBOT_CLASSES = {
    "XrtkTeleoperatorConfig": ".config_xrtk",
    "XrtkTeleoperator": ".xrtk_teleoperator",
}


def __getattr__(name: str) -> Any:
    module = _LEROBOT_CLASSES.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(module, __name__), name)
    globals()[name] = value
    return value


if "lerobot" in sys.modules:  # imported by LeRobot: register --teleop.type=xrtk now
    from .config_xrtk import XrtkTeleoperatorConfig
    from .xrtk_teleoperator import XrtkTeleoperator
