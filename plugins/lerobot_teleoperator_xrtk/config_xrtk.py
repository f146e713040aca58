"""``--teleop.type=xrtk``: the teleoperator's settings, as LeRobot's command line and configs give them."""

from dataclasses import dataclass, field

from lerobot.teleoperators.config import TeleoperatorConfig

from .driver import DEFAULT_PIPELINE


@TeleoperatorConfig.register_subclass("xrtk")
@dataclass
class XrtkTeleoperatorConfig(TeleoperatorConfig):
    """An xrtk pipeline (headset, control modes, the robot's URDF and action features) and what to change in it.

    ``pipeline``: a shipped pipeline's name (``so101_lerobot``: LeRobot's SO-101 follower) or a YAML
    file; ``xr``: the headset source instead of the pipeline's (``pico``, ``quest``, ``synthetic``,
    ...; its default settings); ``urdf``: the robot's URDF; ``joints``: action feature -> URDF joint
    (``{shoulder_pan.pos: shoulder_pan}``); ``overrides``: any pipeline field as ``path=value``
    (``["rate_hz=60", "control[0].motion_scale=0.5"]``), as ``xrtk run --set`` takes them.
    """

    pipeline: str = DEFAULT_PIPELINE
    xr: str | None = None
    urdf: str | None = None
    joints: dict[str, str] = field(default_factory=dict)
    overrides: list[str] = field(default_factory=list)
