"""Arm inverse kinematics: control mode ``arm-ik`` (backends ``placo`` and ``qp``)."""

from __future__ import annotations

from xrtk.hookspecs import Plugin, hookimpl


@hookimpl
def xrtk_control_modes() -> list[Plugin]:
    from xrtk.plugins.ik.mode import ArmIKMode, ArmIKSettings

    return [
        Plugin(
            "arm-ik",
            ArmIKMode,
            ArmIKSettings,
            "clutched end-effector IK per arm (placo or pinocchio+QP), elbow tasks, grippers from trigger",
        )
    ]
