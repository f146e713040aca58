"""The ``mujoco`` robot backend (see :mod:`xrtk.robots.mujoco.backend`). Importing this is cheap."""

from __future__ import annotations

from xrtk.hookspecs import Plugin, hookimpl
from xrtk.robots.mujoco.backend import MujocoBackend, MujocoSettings

__all__ = ["MujocoBackend", "MujocoSettings"]


@hookimpl
def xrtk_robot_backends() -> list[Plugin]:
    return [
        Plugin(
            "mujoco",
            MujocoBackend,
            MujocoSettings,
            "simulated robot in MuJoCo: shipped scenes, position servos, offscreen camera renders",
        )
    ]
