"""The xrtk side of the LeRobot teleoperator: an xrtk pipeline stepped once per ``get_action()``.

No lerobot import here (tested in xrtk's own environment); ``xrtk_teleoperator.py`` wraps it in
LeRobot's ``Teleoperator``. The pipeline is an ordinary xrtk pipeline whose robot is
``lerobot-teleop`` (:mod:`lerobot_teleoperator_xrtk.robot`: the LeRobot robot's URDF and action
features): its XR source (``xr:`` chooses the headset: pico, quest, synthetic, ...), the operator
gate (watchdog, e-stop), its control modes (``arm-ik`` with the clutch, ``hand``) and the safety
layer run as in ``xrtk run``, one tick per call, and the tick's targets come back as the LeRobot
robot's action in its units. LeRobot's loop sets the pace: each tick's control step is the time
since the previous call (within :data:`xrtk.loop.DT_RANGE` of ``1 / rate_hz``; set the pipeline's
``rate_hz`` to LeRobot's ``fps``).
"""

from __future__ import annotations

import json
import logging
import re
import time
from collections.abc import Callable, Iterable, Mapping
from pathlib import Path
from typing import Any

import yaml

from xrtk.errors import ConfigError, DeviceError
from xrtk.loop import DT_RANGE, ControlLoop, format_summary
from xrtk.pipeline import build_pipeline, load_pipeline, resolve_pipeline_path
from xrtk.registry import Registry

from .robot import LeRobotTeleopRobot

log = logging.getLogger("xrtk.lerobot_teleoperator")

#: the robot type a teleoperator pipeline must name
TELEOP_ROBOT = "lerobot-teleop"
#: the shipped pipeline the teleoperator runs by default (LeRobot's SO-101 follower)
DEFAULT_PIPELINE = "so101_lerobot"

_XR_TYPE = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]*")


def pipeline_overrides(
    pipeline: str | Path = DEFAULT_PIPELINE,
    xr: str | None = None,
    urdf: str | None = None,
    joints: Mapping[str, str] | None = None,
    overrides: Iterable[str] = (),
) -> list[str]:
    """The ``--set`` overrides of the teleoperator's settings, applied to ``pipeline`` in this order:

    ``xr`` replaces the XR source by that type with its defaults (``pico``, ``quest``, ...);
    ``urdf`` the robot's URDF; ``joints`` (action feature -> URDF joint) renames a feature's joint
    or adds a feature (in degrees); ``overrides`` are ``path=value`` as for ``xrtk run --set``.
    """
    out = []
    if xr:
        if not _XR_TYPE.fullmatch(xr):
            raise ConfigError(f"xr {xr!r}: expected the name of an XR source (pico, quest, synthetic, ...)")
        out.append(f"xr={{type: {xr}}}")
    if urdf:
        out.append(f"robot.urdf={json.dumps(urdf)}")
    if joints:
        features = dict(_pipeline_features(pipeline))
        for feature, joint in joints.items():
            entry = features.get(feature)
            features[feature] = {**(entry if isinstance(entry, dict) else {}), "joint": joint}
        out.append(f"robot.features={json.dumps(features)}")
    return out + list(overrides)


def _pipeline_features(pipeline: str | Path) -> dict[str, Any]:
    """``robot.features`` as written in the pipeline file (empty when it has none)."""
    path = resolve_pipeline_path(str(pipeline))
    try:
        data = yaml.safe_load(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, yaml.YAMLError) as exc:
        raise ConfigError(f"{path}: cannot read: {exc}") from None
    robot = data.get("robot") if isinstance(data, dict) else None
    features = robot.get("features") if isinstance(robot, dict) else None
    return features if isinstance(features, dict) else {}


def step_dt(elapsed_ns: int, rate_hz: float) -> float:
    """A tick's control step (s): the time since the previous call, kept within
    :data:`xrtk.loop.DT_RANGE` of the nominal period (as the loop does for ``sync: xr``)."""
    lo, hi = DT_RANGE
    period = 1.0 / rate_hz
    return min(max(elapsed_ns / 1e9, lo * period), hi * period)


class TeleopDriver:
    """One xrtk pipeline behind a LeRobot teleoperator: :meth:`connect`, then :meth:`action` per
    LeRobot step (one tick) and :meth:`feedback` with the robot's observation when there is one,
    then :meth:`close` (the model holds, every device closes; returns the run summary)."""

    def __init__(
        self,
        pipeline: str | Path = DEFAULT_PIPELINE,
        overrides: Iterable[str] = (),
        registry: Registry | None = None,
        clock: Callable[[], int] = time.monotonic_ns,
    ):
        spec = load_pipeline(pipeline, list(overrides), registry)
        if spec.robot.type != TELEOP_ROBOT:
            raise ConfigError(
                f"{spec.robot.location} robot.type: the xrtk teleoperator drives the LeRobot robot as "
                f"robot type {TELEOP_ROBOT!r} (its URDF and action features), not {spec.robot.type!r}"
            )
        self.pipe = build_pipeline(spec)
        robot = self.pipe.robot
        assert isinstance(robot, LeRobotTeleopRobot)
        self.robot = robot
        self.loop = ControlLoop(self.pipe, clock=clock)
        self._clock = clock
        self._last_ns: int | None = None
        self._started_ns = 0
        self.connected = False

    @property
    def action_features(self) -> dict[str, type]:
        """The LeRobot robot's action features this teleoperator returns (name -> float)."""
        return dict.fromkeys(self.robot.features.names, float)

    @property
    def feedback_features(self) -> dict[str, type]:
        """What :meth:`feedback` reads of an observation: the same joint features."""
        return self.action_features

    def connect(self) -> None:
        """Connect the pipeline's devices and wait for its sources (``loop.start_timeout_s``): a
        headset that is not there yet only delays the operator (the robot holds), a synthetic or
        replay source that delivers nothing is a :class:`DeviceError`."""
        try:
            self.loop.connect()
            self.loop.await_sources()
        except BaseException:
            self.loop.close()
            raise
        self.connected = True
        self._started_ns = self._clock()
        self._last_ns = None
        spec = self.pipe.spec
        log.info(
            "xrtk teleoperator: pipeline %s (%s), XR source %s, %d action features",
            spec.name,
            spec.file,
            spec.xr.type,
            len(self.robot.features.names),
        )

    def action(self) -> dict[str, float]:
        """One tick of the pipeline; the targets as the LeRobot robot's action."""
        if not self.connected:
            raise DeviceError("xrtk teleoperator: not connected")
        now = self._clock()
        if self._last_ns is not None:
            self.loop.tick_dt_s = step_dt(now - self._last_ns, self.loop.rate_hz)
        self._last_ns = now
        self.loop.tick()
        return self.robot.action()

    def feedback(self, values: Mapping[str, Any]) -> None:
        """The LeRobot robot's observation (or any subset of its joint features) as the measured state."""
        if not self.connected:
            raise DeviceError("xrtk teleoperator: not connected")
        self.robot.observe(values)

    def close(self) -> dict[str, Any] | None:
        """Hold, close every device, log the run summary and return it (None when not connected)."""
        if not self.connected:
            return None
        self.connected = False
        loop = self.loop
        loop.elapsed_s = (self._clock() - self._started_ns) / 1e9
        loop.stop_reason = loop.stop_reason or "disconnected"
        loop.close()
        summary = loop.summary()
        log.info("%s", format_summary(summary))
        return summary
