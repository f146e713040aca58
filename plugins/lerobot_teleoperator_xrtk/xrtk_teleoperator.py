"""``XrtkTeleoperator``: LeRobot's ``Teleoperator`` over :class:`~lerobot_teleoperator_xrtk.driver.TeleopDriver`."""

from __future__ import annotations

from typing import Any

from lerobot.teleoperators.teleoperator import Teleoperator
from lerobot.utils.errors import DeviceAlreadyConnectedError, DeviceNotConnectedError

from .config_xrtk import XrtkTeleoperatorConfig
from .driver import TeleopDriver, pipeline_overrides


class XrtkTeleoperator(Teleoperator):
    """A headset through an xrtk pipeline: ``get_action()`` is one tick of it, returning the robot's
    joint targets as its action features (``shoulder_pan.pos`` in degrees, ``gripper.pos`` 0..100
    for an SO-101 follower). ``send_feedback(observation)`` tells it where the robot really is.

    The pipeline is loaded and built when the teleoperator is made (a bad file fails before the
    robot connects); ``connect()`` starts the XR source and waits for it (``loop.start_timeout_s``).
    Nothing to calibrate: ``is_calibrated`` is always true.
    """

    config_class = XrtkTeleoperatorConfig
    name = "xrtk"

    def __init__(self, config: XrtkTeleoperatorConfig):
        super().__init__(config)
        self.config = config
        overrides = pipeline_overrides(
            config.pipeline, config.xr, config.urdf, config.joints, config.overrides
        )
        self.driver = TeleopDriver(config.pipeline, overrides)

    @property
    def action_features(self) -> dict[str, type]:
        return self.driver.action_features

    @property
    def feedback_features(self) -> dict[str, type]:
        return self.driver.feedback_features

    @property
    def is_connected(self) -> bool:
        return self.driver.connected

    def connect(self, calibrate: bool = True) -> None:
        if self.is_connected:
            raise DeviceAlreadyConnectedError(f"{self} is already connected")
        self.driver.connect()

    @property
    def is_calibrated(self) -> bool:
        return True

    def calibrate(self) -> None:
        """Nothing to calibrate (the headset tracks in metres; the clutch anchors every engagement)."""

    def configure(self) -> None:
        """Nothing to configure beyond the pipeline."""

    def get_action(self) -> dict[str, float]:
        self._require_connected()
        return self.driver.action()

    def send_feedback(self, feedback: dict[str, Any]) -> None:
        self._require_connected()
        self.driver.feedback(feedback)

    def disconnect(self) -> None:
        self._require_connected()
        self.driver.close()

    def _require_connected(self) -> None:
        if not self.is_connected:
            raise DeviceNotConnectedError(f"{self} is not connected; call connect() first")
