"""Robot backend ``mujoco``: a shipped scene simulated in MuJoCo, headless by default.

Each ``write()`` sets the position servos' targets and advances physics by one control period
(``1 / rate_hz`` of the pipeline) in substeps of the scene's timestep, keeping the fractional
remainder so simulated time never drifts from the number of writes. ``read()`` returns the joint
positions and velocities MuJoCo computed. A mobile scene's omnidirectional base integrates
``command.base_velocity`` (vx, vy in m/s, wz in rad/s, in the base frame) through velocity servos on
a planar x / y / yaw joint chain. The backend is :class:`xrtk.capabilities.Renderable`:
``render(camera, width, height)`` and ``render_side_by_side(cameras, width, height)`` are
thread-safe and return (H, W, 3) uint8 RGB (shadows off) for the ``mujoco`` video source, drawn by
a render process of their own (:mod:`xrtk.robots.mujoco.render`) from the state copied under the
physics lock, so rendering never holds the control loop's interpreter.
"""

from __future__ import annotations

import logging
import math
import os
import threading
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from xrtk.capabilities import Renderable
from xrtk.errors import DeviceError
from xrtk.interfaces import BuildContext, RobotBackend
from xrtk.robots.models import get_scene, scene_names
from xrtk.robots.mujoco.render import RenderProcess
from xrtk.robots.targets import finite_twist, keep_previous_where_not_finite
from xrtk.settings import setting
from xrtk.types import RobotCommand, RobotDescription, RobotState

log = logging.getLogger("xrtk.robots.mujoco")


def _import_mujoco():
    """Import mujoco; on a machine without a display pick an offscreen GL (``MUJOCO_GL=egl``) first.

    MuJoCo reads ``MUJOCO_GL`` once, on its first import; an explicit setting is always respected.
    """
    if (
        "MUJOCO_GL" not in os.environ
        and not os.environ.get("DISPLAY")
        and not os.environ.get("WAYLAND_DISPLAY")
    ):
        os.environ["MUJOCO_GL"] = "egl"
    import mujoco

    return mujoco


@dataclass
class MujocoSettings:
    """The ``mujoco`` robot: a shipped scene (see docs/robots.md)."""

    scene: str = setting("dual_ur5e", "shipped scene: " + ", ".join(scene_names()))
    viewer: bool = setting(False, "open MuJoCo's viewer window (needs a display)")
    timestep: float = setting(0.0, "physics timestep (s); 0 = the scene's (2 ms)", min=0.0)
    initial: dict[str, float] = setting(
        doc="joint -> start position (rad / m), overrides the home pose", factory=dict
    )
    feedforward: bool = setting(
        True, "servo with velocity feed-forward from successive targets (less lag behind a moving target)"
    )
    realtime: bool = setting(
        False, "advance physics by wall-clock time between writes instead of one control period per write"
    )

    def __post_init__(self) -> None:
        if self.scene not in scene_names():
            raise ValueError(f"unknown scene {self.scene!r}; choose one of: {', '.join(scene_names())}")
        if self.initial:
            joints = get_scene(self.scene).joints
            unknown = [j for j in self.initial if j not in joints]
            if unknown:
                raise ValueError(
                    f"initial: unknown joint(s) {', '.join(unknown)}; choose from: {', '.join(joints)}"
                )


class MujocoBackend(RobotBackend, Renderable):
    """A simulated robot. ``description`` is ready at construction; ``connect()`` compiles the model."""

    def __init__(self, settings: MujocoSettings, ctx: BuildContext | None = None):
        self.settings = settings
        self.ctx = ctx
        self.rate_hz = ctx.rate_hz if ctx is not None else 90.0
        self.scene = get_scene(settings.scene)
        if settings.timestep > 0:
            self.scene.timestep = settings.timestep
        self.scene.home.update(settings.initial)
        self._desc = self.scene.description
        self._lock = threading.RLock()
        self._render_lock = threading.Lock()
        self._renderer: RenderProcess | None = None
        self.model = None
        self.data = None
        self.viewer = None
        self.writes = 0
        self.steps = 0
        self.renders = 0
        self.render_errors = 0
        self.render_process_starts = 0
        self.non_finite_commands = 0  # commands with a +-inf target or a non-finite twist (never simulated)
        self._sim_deadline = 0.0
        self._last_write_wall = 0.0
        self._base_cmd = np.zeros(3)
        self._mj = None
        self._prev_target: np.ndarray | None = None
        gains = [self.scene.gains.get(j, (100.0, 5.0)) for j in self.scene.joints]
        self._ff_gain = (
            np.array([kv / kp for kp, kv in gains]) if settings.feedforward else np.zeros(len(gains))
        )
        self._ff_rate = self._ff_gain * self.rate_hz  # (kv / kp) per unit of target change per write
        self._lower = np.asarray(self._desc.lower, float)
        self._upper = np.asarray(self._desc.upper, float)

    # -- lifecycle -----------------------------------------------------------------------------
    @property
    def description(self) -> RobotDescription:
        return self._desc

    def connect(self) -> None:
        mujoco = self._mj = _import_mujoco()
        from xrtk.robots.mujoco.build import compile_scene

        try:
            model, data = compile_scene(self.scene)
        except Exception as exc:
            raise DeviceError(f"mujoco scene {self.scene.name!r} does not compile: {exc}") from exc
        self.model, self.data = model, data
        jid = [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, j) for j in self.scene.joints]
        self._qadr = np.array([model.jnt_qposadr[j] for j in jid], dtype=np.intp)
        self._vadr = np.array([model.jnt_dofadr[j] for j in jid], dtype=np.intp)
        self._act = np.array(
            [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_ACTUATOR, j) for j in self.scene.joints],
            dtype=np.intp,
        )
        if self.scene.base:
            bj = [
                mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, j)
                for j in ("base_x", "base_y", "base_yaw")
            ]
            self._base_q = np.array([model.jnt_qposadr[j] for j in bj], dtype=np.intp)
            self._base_v = np.array([model.jnt_dofadr[j] for j in bj], dtype=np.intp)
            self._base_act = np.array(
                [
                    mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_ACTUATOR, f"{j}_vel")
                    for j in ("base_x", "base_y", "base_yaw")
                ],
                dtype=np.intp,
            )
        self._sim_deadline = float(data.time)
        self._last_write_wall = time.monotonic()
        if self.settings.viewer:
            self._open_viewer()

    def _open_viewer(self) -> None:
        if not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
            log.warning("mujoco: viewer requested but there is no display; running headless")
            return
        try:
            import mujoco.viewer

            self.viewer = mujoco.viewer.launch_passive(
                self.model, self.data, show_left_ui=False, show_right_ui=False
            )
        except Exception as exc:  # noqa: BLE001 - a viewer is a convenience, never a reason to stop
            log.warning("mujoco: cannot open the viewer (%s); running headless", exc)
            self.viewer = None

    def close(self) -> None:
        with self._render_lock:
            if self._renderer is not None:
                self._renderer.close()
            self._renderer = None
        if self.viewer is not None:
            try:
                self.viewer.close()
            except Exception as exc:  # noqa: BLE001 - a viewer is a convenience
                log.debug("mujoco: closing the viewer: %s", exc)
            self.viewer = None

    def _require(self) -> None:
        if self.data is None:
            raise DeviceError("mujoco backend: call connect() first")

    # -- state and commands --------------------------------------------------------------------
    def read(self) -> RobotState:
        self._require()
        with self._lock:
            d = self.data
            st = RobotState(  # indexing with index arrays copies: the state never aliases the simulation
                self.scene.joints,
                d.qpos[self._qadr],
                d.qvel[self._vadr],
                stamp_ns=time.monotonic_ns(),
                effort=d.actuator_force[self._act],
            )
            if self.scene.base:
                x, y, yaw = d.qpos[self._base_q]
                vx, vy, wz = d.qvel[self._base_v]
                c, s = math.cos(yaw), math.sin(yaw)
                st.base_pose = np.array([x, y, yaw])
                st.base_velocity = np.array([c * vx + s * vy, -s * vx + c * vy, wz])  # in the base frame
        return st

    def write(self, command: RobotCommand) -> None:
        self._require()
        with self._lock:
            target, rejected = self._target(command)
            # PD with velocity feed-forward: ctrl = q* + (kv / kp) v*, v* = (q* - q*_prev) * rate, so the
            # servo force is kp (q* - q) + kv (v* - qdot) and the damping does not make the joint lag
            prev = self._prev_target
            self.data.ctrl[self._act] = target if prev is None else target + self._ff_rate * (target - prev)
            self._prev_target = target  # a fresh array (never the command's)
            if self.scene.base:
                self._base_cmd, bad_twist = finite_twist(None if command.hold else command.base_velocity)
                rejected = rejected or bad_twist
            self.non_finite_commands += rejected
            self._advance()
            self.writes += 1
        if self.viewer is not None:
            try:
                if self.viewer.is_running():
                    with self._lock:
                        self.viewer.sync()
            except Exception as exc:  # noqa: BLE001 - a viewer is a convenience, never a reason to stop
                log.debug("mujoco: viewer sync: %s", exc)

    def _target(self, command: RobotCommand) -> tuple[np.ndarray, bool]:
        """The servo targets to apply, finite and within the joint limits; and whether any was +-inf."""
        if command.hold:
            self._prev_target = None
            return self.data.qpos[self._qadr], False  # (index arrays: a copy)
        previous = self._prev_target if self._prev_target is not None else self.data.qpos[self._qadr]
        target, rejected = keep_previous_where_not_finite(command.position, previous)
        return np.minimum(np.maximum(target, self._lower), self._upper), rejected

    def _advance(self) -> None:
        """Step physics for one control period (or the wall time since the last write)."""
        mj, m, d = self._mj, self.model, self.data
        if self.settings.realtime:
            now = time.monotonic()
            period = min(now - self._last_write_wall, 0.1)
            self._last_write_wall = now
        else:
            period = 1.0 / self.rate_hz
        self._sim_deadline += period
        n = max(math.floor((self._sim_deadline - d.time) / m.opt.timestep + 1e-9), 0)
        if not self.scene.base:
            for _ in range(n):
                mj.mj_step(m, d)
        else:
            vx, vy, wz = self._base_cmd
            for _ in range(n):  # the base twist is in the base frame: the servos follow its yaw
                yaw = d.qpos[self._base_q[2]]
                c, s = math.cos(yaw), math.sin(yaw)
                d.ctrl[self._base_act] = (c * vx - s * vy, s * vx + c * vy, wz)
                mj.mj_step(m, d)
        self.steps += n

    def hold(self) -> None:
        if self.data is None:
            return
        with self._lock:
            self._prev_target = None
            self.data.ctrl[self._act] = self.data.qpos[self._qadr]
            self._base_cmd = np.zeros(3)
            if self.scene.base:
                self.data.ctrl[self._base_act] = 0.0

    # -- rendering -----------------------------------------------------------------------------
    @property
    def cameras(self) -> tuple[str, ...]:
        """Names of the scene's cameras (e.g. ``head_left``, ``head_right``)."""
        return tuple(c.name for c in self.scene.cameras)

    def set_camera_ipd(self, cameras: tuple[str, str], ipd_m: float) -> None:
        """Move a stereo pair apart (or together) symmetrically so their centres are ``ipd_m`` apart."""
        self._require()
        mj = self._mj
        if len(cameras) != 2:
            raise DeviceError(f"set_camera_ipd needs two cameras (left, right), got {cameras}")
        ids = [mj.mj_name2id(self.model, mj.mjtObj.mjOBJ_CAMERA, c) for c in cameras]
        if min(ids) < 0:
            raise DeviceError(
                f"mujoco scene {self.scene.name!r} has no camera among {cameras}; choose from: "
                f"{', '.join(self.cameras)}"
            )
        with self._lock:
            m, d = self.model, self.data
            mj.mj_kinematics(m, d)
            mj.mj_camlight(m, d)
            left, right = d.cam_xpos[ids[0]].copy(), d.cam_xpos[ids[1]].copy()
            base = float(np.linalg.norm(left - right))
            if base < 1e-9:
                raise DeviceError(f"cameras {cameras} coincide: no baseline direction to widen")
            u = (left - right) / base
            shift = (ipd_m - base) / 2
            for cid, sign in ((ids[0], 1.0), (ids[1], -1.0)):
                body_r = d.xmat[m.cam_bodyid[cid]].reshape(3, 3)
                m.cam_pos[cid] += body_r.T @ (sign * shift * u)
            mj.mj_forward(m, d)
        with self._render_lock:
            if self._renderer is not None:
                self._renderer.move_cameras()

    def render(self, camera: str, width: int, height: int, timeout: float = 5.0) -> np.ndarray:
        """Render ``camera`` offscreen: (height, width, 3) uint8 RGB (see :meth:`render_side_by_side`)."""
        return self.render_side_by_side((camera,), width, height, timeout)

    def render_side_by_side(
        self, cameras: tuple[str, ...], width: int, height: int, timeout: float = 5.0
    ) -> np.ndarray:
        """Render ``cameras`` of one simulation state: (height, width * len(cameras), 3) uint8 RGB, left to right.

        Thread-safe (callers take turns); shadows, reflections and MSAA off. The render process
        starts on first use (and again after it died or hung); physics is locked only while its
        state is copied to it. Raises DeviceError for an unknown camera, a size outside the
        model's offscreen buffer, a render slower than ``timeout`` s, and (with what to install)
        when offscreen OpenGL is not available.
        """
        self._require()
        known = self.cameras
        for camera in cameras:
            if camera not in known:
                raise DeviceError(
                    f"mujoco scene {self.scene.name!r} has no camera {camera!r}; choose one of: "
                    f"{', '.join(known) or '(none)'}"
                )
        gw, gh = self.model.vis.global_.offwidth, self.model.vis.global_.offheight
        if not (0 < width <= gw and 0 < height <= gh):
            raise DeviceError(f"render size {width}x{height} is outside 1x1..{gw}x{gh}")
        mj = self._mj
        ids = tuple(mj.mj_name2id(self.model, mj.mjtObj.mjOBJ_CAMERA, c) for c in cameras)
        with self._render_lock:
            r = self._renderer
            if r is None or not r.alive:
                if r is not None:
                    r.close()
                r = self._renderer = RenderProcess(mj, self.model)
                self.render_process_starts += 1
                try:
                    r.start()
                except DeviceError:
                    self.render_errors += 1
                    raise
            assert r.shared is not None
            with self._lock:
                r.shared.publish(self.data)
            try:
                image = r.draw(ids, int(width), int(height), timeout)
            except DeviceError:
                self.render_errors += 1
                raise
        self.renders += 1
        return image

    # -- helpers for tests and tools -----------------------------------------------------------
    def body_pose(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        """World position (3,) and rotation (3, 3) of a body (a URDF link) right now."""
        self._require()
        mj = self._mj
        with self._lock:
            bid = mj.mj_name2id(self.model, mj.mjtObj.mjOBJ_BODY, name)
            if bid < 0:
                raise KeyError(f"no body {name!r} in scene {self.scene.name!r}")
            return self.data.xpos[bid].copy(), self.data.xmat[bid].reshape(3, 3).copy()

    @property
    def sim_time(self) -> float:
        return float(self.data.time) if self.data is not None else 0.0

    def health(self) -> dict[str, Any]:
        h: dict[str, Any] = {
            "scene": self.scene.name,
            "writes": self.writes,
            "physics_steps": self.steps,
            "sim_time_s": round(self.sim_time, 4),
            "renders": self.renders,
            "render_process_starts": self.render_process_starts,
        }
        if self.model is not None:
            h["timestep_s"] = float(self.model.opt.timestep)
            h["substeps_per_write"] = round(self.steps / self.writes, 2) if self.writes else 0
            h["instabilities"] = int(self.data.warning[self._mj.mjtWarning.mjWARN_BADQACC].number)
        if self.render_errors:
            h["render_errors"] = self.render_errors
        h["non_finite_commands"] = self.non_finite_commands
        return h
