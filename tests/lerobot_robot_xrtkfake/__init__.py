"""A fake LeRobot robot for the teleoperator's tests: ``--robot.type=xrtkfake`` (load it with
``--robot.discover_packages_path=lerobot_robot_xrtkfake``, this folder on ``PYTHONPATH``).

It has an SO-101 follower's features (``shoulder_pan.pos`` ... ``gripper.pos``, no cameras),
follows every action at once (its observation is the last action) and appends each action it
receives to ``actions_file`` as one JSON line ``{"t_ns": monotonic ns, "action": {...}}``, flushed
per line, so a killed run leaves only whole lines. With ``max_actions`` it ends the run after that
many actions the way an operator does, with Ctrl-C (``KeyboardInterrupt`` from ``send_action``):
LeRobot's scripts bound a run by time only, which a loaded machine fills with fewer steps.
"""

import json
import time
from dataclasses import dataclass, field
from typing import Any

from lerobot.robots.config import RobotConfig
from lerobot.robots.robot import Robot
from lerobot.utils.errors import DeviceAlreadyConnectedError, DeviceNotConnectedError

#: LeRobot's SO-101 follower's motors, in its order
MOTORS = ("shoulder_pan", "shoulder_lift", "elbow_flex", "wrist_flex", "wrist_roll", "gripper")


@RobotConfig.register_subclass("xrtkfake")
@dataclass
class XrtkFakeConfig(RobotConfig):
    actions_file: str = "actions.jsonl"
    #: feature -> where the robot is before the first action (default 0)
    initial: dict[str, float] = field(default_factory=dict)
    #: raise KeyboardInterrupt after this many actions (0: never)
    max_actions: int = 0


class XrtkFake(Robot):
    config_class = XrtkFakeConfig
    name = "xrtkfake"

    def __init__(self, config: XrtkFakeConfig):
        super().__init__(config)
        self.config = config
        self.cameras: dict[str, Any] = {}
        self.position = {f"{m}.pos": float(config.initial.get(f"{m}.pos", 0.0)) for m in MOTORS}
        self._file = None
        self.actions = 0

    @property
    def observation_features(self) -> dict:
        return dict.fromkeys(self.position, float)

    @property
    def action_features(self) -> dict:
        return dict.fromkeys(self.position, float)

    @property
    def is_connected(self) -> bool:
        return self._file is not None

    def connect(self, calibrate: bool = True) -> None:
        if self.is_connected:
            raise DeviceAlreadyConnectedError(f"{self} is already connected")
        self._file = open(self.config.actions_file, "a", encoding="utf-8")

    @property
    def is_calibrated(self) -> bool:
        return True

    def calibrate(self) -> None:
        pass

    def configure(self) -> None:
        pass

    def get_observation(self) -> dict[str, Any]:
        if not self.is_connected:
            raise DeviceNotConnectedError(f"{self} is not connected")
        return dict(self.position)

    def send_action(self, action: dict[str, Any]) -> dict[str, Any]:
        if not self.is_connected:
            raise DeviceNotConnectedError(f"{self} is not connected")
        values = {k: float(v) for k, v in action.items()}
        self._file.write(json.dumps({"t_ns": time.monotonic_ns(), "action": values}) + "\n")
        self._file.flush()
        self.position.update((k, v) for k, v in values.items() if k in self.position)
        self.actions += 1
        if self.actions == self.config.max_actions:
            raise KeyboardInterrupt(f"xrtkfake: {self.actions} actions (max_actions)")
        return action

    def disconnect(self) -> None:
        if not self.is_connected:
            raise DeviceNotConnectedError(f"{self} is not connected")
        self._file.close()
        self._file = None
