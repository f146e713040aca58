"""Robot backend ``kinematic``: no physics, the joints simply are where they were commanded.

Any shipped scene's robot (same description, same URDF as the ``mujoco`` backend, so a pipeline
switches with one line). ``write()`` sets the joint positions to the targets (velocity = the
difference per control period) and integrates ``base_velocity`` (vx, vy, wz in the base frame) into
the base pose (x, y, yaw). Headless by default; ``viewer: meshcat`` (the paper's choice for the
G1) or ``viewer: viser`` shows the robot in a browser 3-D view through Pinocchio's visualizers,
refreshed at ``viewer_fps`` from a background thread, never from the control loop.
``pip install "xrtk[viz]"`` installs meshcat.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from xrtk.errors import DeviceError
from xrtk.hookspecs import Plugin, hookimpl
from xrtk.interfaces import BuildContext, RobotBackend
from xrtk.kinematics import JointMap, import_pinocchio
from xrtk.robots.hardware import require
from xrtk.robots.models import get_scene, scene_names
from xrtk.robots.targets import finite_twist, keep_previous_where_not_finite
from xrtk.settings import setting
from xrtk.types import RobotCommand, RobotDescription, RobotState

log = logging.getLogger("xrtk.robots.kinematic")


@dataclass
class KinematicSettings:
    """A kinematic robot (no dynamics) with an optional browser view."""

    scene: str = setting("dual_ur5e", "robot of a shipped scene: " + ", ".join(scene_names()))
    viewer: Literal["none", "meshcat", "viser"] = setting("none", "browser 3-D view")
    viewer_port: int = setting(0, "viser port (0: 8080); meshcat picks its own", min=0)
    viewer_fps: float = setting(30.0, "view refresh rate (Hz)", min=1.0, max=120.0)
    initial: dict[str, float] = setting(doc="joint -> start position", factory=dict)

    def __post_init__(self) -> None:
        if self.scene not in scene_names():
            raise ValueError(f"unknown scene {self.scene!r}; choose one of: {', '.join(scene_names())}")


class KinematicBackend(RobotBackend):
    """Commanded positions become measured positions at once; see the module docstring."""

    def __init__(self, settings: KinematicSettings, ctx: BuildContext | None = None):
        self.settings = settings
        self.rate_hz = ctx.rate_hz if ctx is not None else 90.0
        self.scene = get_scene(settings.scene)
        self.scene.home.update(settings.initial)
        self._desc = self.scene.description
        self.q = self.scene.home_vector()
        self.v = np.zeros_like(self.q)
        self.base_pose = np.zeros(3)
        self.base_velocity = np.zeros(3)
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.viz: Any = None
        self.viewer_url = ""
        self.writes = 0
        self.non_finite_commands = 0  # commands with a +-inf target or a non-finite twist
        self.frames_shown = 0
        self.connected = False

    @property
    def description(self) -> RobotDescription:
        return self._desc

    def connect(self) -> None:
        self.connected = True
        if self.settings.viewer != "none":
            self._open_viewer()

    def _open_viewer(self) -> None:
        kind = self.settings.viewer
        require(kind, "viz" if kind == "meshcat" else None, f"the kinematic backend's {kind} viewer")
        pin = import_pinocchio()
        model, collision, visual = pin.buildModelsFromUrdf(self._desc.urdf)  # the view needs the geometry
        if kind == "meshcat":
            from pinocchio.visualize import MeshcatVisualizer

            viz = MeshcatVisualizer(model, collision, visual)
            viz.initViewer(open=False)
            self.viewer_url = viz.viewer.url()
        else:
            from pinocchio.visualize import ViserVisualizer

            viz = ViserVisualizer(model, collision, visual)
            viz.initViewer(open=False, port=str(self.settings.viewer_port or 8080))
            self.viewer_url = f"http://localhost:{self.settings.viewer_port or 8080}"
        viz.loadViewerModel()
        self._view_q = pin.neutral(model)
        self._view_joints = JointMap.build(model, self._desc.joint_names, self._desc.mimic)
        self.viz = viz
        log.info("kinematic: %s view at %s", kind, self.viewer_url)
        self._stop.clear()
        self._thread = threading.Thread(target=self._show_loop, name="kinematic-viewer", daemon=True)
        self._thread.start()

    def _show_loop(self) -> None:
        period = 1.0 / self.settings.viewer_fps
        while not self._stop.wait(period):
            with self._lock:
                joints = self.q.copy()
            try:
                self.viz.display(self._view_joints.write(joints, self._view_q))
                self.frames_shown += 1
            except Exception as exc:  # noqa: BLE001 - a view is never a reason to stop the robot
                log.warning("kinematic viewer: %s", exc)
                return

    def read(self) -> RobotState:
        if not self.connected:
            raise DeviceError("kinematic: call connect() first")
        with self._lock:
            st = RobotState(
                self._desc.joint_names, self.q.copy(), self.v.copy(), stamp_ns=time.monotonic_ns()
            )
            if self._desc.base:
                st.base_pose = self.base_pose.copy()
                st.base_velocity = self.base_velocity.copy()
        return st

    def write(self, command: RobotCommand) -> None:
        dt = 1.0 / self.rate_hz
        with self._lock:
            if command.hold:
                self.v[:] = 0.0
                self.base_velocity[:] = 0.0
                return
            target, rejected = keep_previous_where_not_finite(command.position, self.q)
            target = np.clip(target, self._desc.lower, self._desc.upper)
            self.v = (target - self.q) / dt
            self.q = target
            if self._desc.base:
                bv, bad_twist = finite_twist(command.base_velocity)
                rejected = rejected or bad_twist
                yaw = self.base_pose[2] + 0.5 * bv[2] * dt  # midpoint heading: exact for constant twist arcs
                c, s = math.cos(yaw), math.sin(yaw)
                self.base_pose += np.array([c * bv[0] - s * bv[1], s * bv[0] + c * bv[1], bv[2]]) * dt
                self.base_velocity = bv.copy()
            self.non_finite_commands += rejected
            self.writes += 1

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        if self.viz is not None and self.settings.viewer == "meshcat":
            window = getattr(self.viz.viewer, "window", None)
            proc = getattr(window, "server_proc", None)  # the meshcat-server this backend started
            sock = getattr(window, "zmq_socket", None)
            if sock is not None:
                sock.close(linger=0)
            if proc is not None:
                _stop_process(proc)
        self.viz = None
        self.connected = False

    def health(self) -> dict[str, Any]:
        h: dict[str, Any] = {
            "scene": self.scene.name,
            "writes": self.writes,
            "non_finite_commands": self.non_finite_commands,
        }
        if self.viewer_url:
            h["viewer"] = self.viewer_url
            h["frames_shown"] = self.frames_shown
        return h


def _stop_process(proc: Any) -> None:
    """End a server process this backend started and close its pipes (no file left to the interpreter's exit)."""
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(timeout=2.0)
        except Exception:  # noqa: BLE001 - it would not stop in time
            proc.kill()
            proc.wait(timeout=2.0)
    for pipe in (proc.stdin, proc.stdout, proc.stderr):
        if pipe is not None:
            pipe.close()


@hookimpl
def xrtk_robot_backends() -> list[Plugin]:
    return [
        Plugin(
            "kinematic",
            KinematicBackend,
            KinematicSettings,
            "kinematic robot of a shipped scene (commands become state), optional meshcat/viser browser view",
        )
    ]
