"""The shipped robot scenes. ``get_scene(name)`` builds one (cheap: no MuJoCo import).

Authored scenes are generated from Python (:mod:`xrtk.robots.models.urdf`): the URDF the IK loads
and the MuJoCo model come from the same text. Scenes built on example-robot-data (G1, Allegro)
rewrite its ``package://`` mesh paths to absolute STL paths.
"""

from __future__ import annotations

import functools
import importlib
from collections.abc import Callable

from xrtk.robots.models.scene import CameraSpec, Scene, WorldBox

#: scene name -> "module:function" building it
SCENES: dict[str, str] = {
    "dual_ur5e": "xrtk.robots.models.dual_ur5e:build",
    "mobile_dual_arm": "xrtk.robots.models.mobile:build",
    "g1_upper_body": "xrtk.robots.models.g1:build",
    "allegro_hand": "xrtk.robots.models.allegro:build",
    "shadow_hand": "xrtk.robots.models.shadow:build",
}

__all__ = ["SCENES", "CameraSpec", "Scene", "WorldBox", "get_scene", "scene_names"]


def scene_names() -> list[str]:
    return list(SCENES)


@functools.cache
def _builder(name: str) -> Callable[[], Scene]:
    mod, fn = SCENES[name].split(":")
    return getattr(importlib.import_module(mod), fn)


def get_scene(name: str) -> Scene:
    """A fresh :class:`Scene` by name; raises KeyError naming the choices."""
    if name not in SCENES:
        raise KeyError(f"unknown scene {name!r}; choose one of: {', '.join(SCENES)}")
    return _builder(name)()
