"""The XRoboToolkit sample's MuJoCo dual-UR5e teleop loop, run headless for ``xrtk bench loop``.

:class:`SampleLoop` loads a checkout of XRoboToolkit-Teleop-Sample-Python (never part of this
repository), runs its ``scripts/simulation/teleop_dual_ur5e_mujoco.py`` ``main()`` unmodified with a
scripted ``xrobotoolkit_sdk`` (:class:`ScriptedSDK`, fed by recorded XR frames) and a headless
stand-in for MuJoCo's passive viewer, and times its loop iterations and tracking error.
"""

from __future__ import annotations

import contextlib
import importlib.util
import io
import math
import os
import re
import sys
import tempfile
import time
import types
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np

from xrtk.types import XRFrame

SIDES = ("left", "right")


class ScriptedSDK(types.ModuleType):
    """A stand-in for the ``xrobotoolkit_sdk`` pybind module, scripted by recorded XR frames: its
    getters return the current frame's values, :meth:`advance` moves to the next frame."""

    BUTTONS = ("A", "B", "X", "Y")

    def __init__(self) -> None:
        super().__init__("xrobotoolkit_sdk")
        self.frames: list[XRFrame] = []
        self.k = 0
        self._values: dict[str, Any] = {}
        for name in ("init", "close"):
            setattr(self, name, lambda: None)
        for key in ("left_controller_pose", "right_controller_pose", "headset_pose"):
            setattr(self, f"get_{key}", self._getter(key))
        for side in SIDES:
            for what in ("trigger", "grip", "menu_button", "axis_click"):
                setattr(self, f"get_{side}_{what}", self._getter(f"{side}_{what}"))
        for b in self.BUTTONS:
            setattr(self, f"get_{b}_button", self._getter(b))
        self.get_time_stamp_ns = self._getter("stamp")

    def _getter(self, key: str) -> Callable[[], Any]:
        values = self._values
        return lambda: values[key]

    def play(self, frames: list[XRFrame]) -> None:
        self.frames, self.k = frames, 0
        self._load(frames[0])

    def advance(self) -> bool:
        """The next frame; False when there is none."""
        self.k += 1
        if self.k >= len(self.frames):
            return False
        self._load(self.frames[self.k])
        return True

    def _load(self, f: XRFrame) -> None:
        v = self._values
        head = f.head.pose.to_array().tolist() if f.head is not None else [0.0] * 6 + [1.0]
        v["headset_pose"], v["stamp"] = head, f.device_stamp_ns
        for side in SIDES:
            c = f.controller(side)
            v[f"{side}_controller_pose"] = c.pose.to_array().tolist() if c else [0.0] * 6 + [1.0]
            v[f"{side}_trigger"], v[f"{side}_grip"] = (c.trigger, c.grip) if c else (0.0, 0.0)
            v[f"{side}_menu_button"], v[f"{side}_axis_click"] = (
                (c.menu, c.axis_click) if c else (False, False)
            )
        left, right = f.controller("left"), f.controller("right")
        v["X"], v["Y"] = (left.primary, left.secondary) if left else (False, False)
        v["A"], v["B"] = (right.primary, right.secondary) if right else (False, False)


class _RoundDone(Exception):
    """Raised from the headless viewer's sync() to leave the sample's endless loop after a round."""


class _HeadlessViewer:
    """What the sample's ``run()`` uses of ``mujoco.viewer.launch_passive``: ``cam``, ``sync()``.

    Each ``sync()`` ends one loop iteration: it records the iteration's time (from the previous
    sync's return, so what happens in here is never counted), the tracking error of the engaged
    arms, and advances the scripted SDK."""

    def __init__(self, sample: SampleLoop):
        self.cam = types.SimpleNamespace()
        self.s = sample
        self._last = 0

    def __enter__(self) -> _HeadlessViewer:  # noqa: PYI034 - used only by the sample's loop
        self._last = time.perf_counter_ns()
        return self

    def __exit__(self, *exc: object) -> None:
        return None

    def sync(self) -> None:
        t = time.perf_counter_ns()
        s = self.s
        s.times.append(t - self._last)
        s.sample_error()
        if not s.sdk.advance():
            raise _RoundDone
        self._last = time.perf_counter_ns()


class SampleUnavailable(Exception):
    """The sample could not be loaded here (a missing file or dependency); the message says which."""


class SampleLoop:
    """XRoboToolkit-Teleop-Sample-Python's MuJoCo dual-UR5e teleop loop, run headless.

    Its script ``scripts/simulation/teleop_dual_ur5e_mujoco.py`` is loaded from ``path`` and its
    ``main()`` run unmodified, with three substitutions around it: the ``xrobotoolkit_sdk`` module
    (:class:`ScriptedSDK`), MuJoCo's passive viewer (:class:`_HeadlessViewer`), and the controller
    class, which keeps the instance ``main()`` builds (with ``visualize_placo=False``, no meshcat,
    and the motion scale xrtk uses) instead of running it; the benchmark then runs its ``run()``
    round by round. Headless, the one ``update_kinematics()`` its visualisation set-up makes is made
    here (without it placo's first solve fails). Visual meshes missing from ``path`` (a fetched
    snapshot may lack large files) are replaced by a placeholder in a temporary copy of the scene:
    every body of the scene has explicit inertia and the visual geoms collide with nothing, so the
    physics is the same.
    """

    SCRIPT = "scripts/simulation/teleop_dual_ur5e_mujoco.py"

    def __init__(self, path: str | Path, motion_scale: float = 1.0):
        self.path = Path(path).expanduser().resolve()
        self.notes: list[str] = []
        self.sdk = ScriptedSDK()
        self.times: list[int] = []
        self.errors_p: list[float] = []
        self.errors_o: list[float] = []
        self._tmp = tempfile.TemporaryDirectory(prefix="xrtk-sample-")
        try:
            with _installed_sdk(self.sdk), _quiet():
                self.controller = self._build(motion_scale)
        except BaseException:
            self.close()
            raise

    def _build(self, motion_scale: float) -> Any:
        script = self.path / self.SCRIPT
        if not script.is_file():
            raise SampleUnavailable(f"--sample {self.path}: no {self.SCRIPT} (a checkout of the sample?)")
        sys.path.insert(0, str(self.path))
        try:
            from xrobotoolkit_teleop.simulation import mujoco_teleop_controller as mtc
        except ImportError as exc:
            raise SampleUnavailable(f"the sample needs {exc.name or exc} ({exc})") from None
        spec = importlib.util.spec_from_file_location("xrtk_bench_sample_script", script)
        assert spec is not None and spec.loader is not None
        main = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(main)
        built: list[Any] = []
        fix_scene = self._scene_copy

        class Kept(mtc.MujocoTeleopController):  # type: ignore[name-defined,misc]
            def __init__(self, xml_path: str, *args: Any, **kwargs: Any):
                kwargs.update(visualize_placo=False, scale_factor=motion_scale)
                super().__init__(fix_scene(xml_path), *args, **kwargs)
                self.placo_robot.update_kinematics()

            def run(self) -> None:
                built.append(self)

        mtc.mj_viewer = types.SimpleNamespace(launch_passive=lambda model, data: _HeadlessViewer(self))
        main.MujocoTeleopController = Kept
        main.main()
        self._run = lambda: mtc.MujocoTeleopController.run(built[0])  # its own loop, not Kept's
        return built[0]

    def _scene_copy(self, xml_path: str) -> str:
        """``xml_path``, or the same scene in a temporary folder with placeholders for the visual
        meshes it names that are missing."""
        folder = Path(xml_path).parent
        text = (folder / "dual_ur5e.xml").read_text() if (folder / "dual_ur5e.xml").exists() else ""
        meshdir = re.search(r'meshdir="([^"]*)"', text)
        mesh_folder = folder / (meshdir.group(1) if meshdir else "")
        missing = [m for m in re.findall(r'<mesh file="([^"]+)"', text) if not (mesh_folder / m).exists()]
        if not missing:
            return xml_path
        copy = Path(self._tmp.name) / folder.name
        for src in folder.rglob("*"):
            dst = copy / src.relative_to(folder)
            if src.is_dir():
                dst.mkdir(parents=True, exist_ok=True)
            else:
                dst.parent.mkdir(parents=True, exist_ok=True)
                os.symlink(src, dst)
        for m in missing:
            (copy / mesh_folder.relative_to(folder) / m).write_text(_PLACEHOLDER_OBJ)
        self.notes.append(
            f"sample: visual mesh(es) {', '.join(missing)} missing from {self.path}: a placeholder is drawn "
            "instead (visual geoms collide with nothing and every body has explicit inertia: same physics)"
        )
        return str(copy / Path(xml_path).name)

    def sample_error(self) -> None:
        """The tracking error of each engaged arm now: its target vs the MuJoCo end-effector body."""
        c = self.controller
        for name, cfg in c.end_effector_config.items():
            if c.init_ee_xyz[name] is None:
                continue
            target = c.effector_task[name].T_world_frame
            body = c.mj_data.body(cfg["link_name"])
            self.errors_p.append(float(np.linalg.norm(target[:3, 3] - body.xpos)))
            r = target[:3, :3] @ body.xmat.reshape(3, 3).T
            self.errors_o.append(math.acos(min(1.0, max(-1.0, (np.trace(r) - 1.0) / 2.0))))

    def clear(self) -> None:
        """Forget the tracking errors so far (after the warm-up)."""
        self.errors_p, self.errors_o = [], []

    def run(self, frames: list[XRFrame]) -> list[int]:
        """One loop iteration per frame; ns per iteration."""
        self.times = []
        self.sdk.play(frames)
        with _installed_sdk(self.sdk), _quiet():
            try:
                self._run()
            except _RoundDone:
                pass
        return self.times

    def close(self) -> None:
        """Forget the sample's modules and path (a later run may load another checkout)."""
        self._tmp.cleanup()
        for name in [m for m in sys.modules if m.split(".")[0] == "xrobotoolkit_teleop"]:
            del sys.modules[name]
        with contextlib.suppress(ValueError):
            sys.path.remove(str(self.path))


_PLACEHOLDER_OBJ = "v 0 0 0\nv 0.001 0 0\nv 0 0.001 0\nv 0 0 0.001\nf 1 2 3\nf 1 2 4\nf 1 3 4\nf 2 3 4\n"


@contextlib.contextmanager
def _installed_sdk(sdk: types.ModuleType) -> Iterator[None]:
    before = sys.modules.get("xrobotoolkit_sdk")
    sys.modules["xrobotoolkit_sdk"] = sdk
    try:
        yield
    finally:
        if before is None:
            sys.modules.pop("xrobotoolkit_sdk", None)
        else:
            sys.modules["xrobotoolkit_sdk"] = before


@contextlib.contextmanager
def _quiet() -> Iterator[None]:
    """The sample prints joint names and (de)activations, its placo warns from C++ (file descriptors 1, 2)."""
    sys.stdout.flush()
    sys.stderr.flush()
    saved = [os.dup(1), os.dup(2)]
    devnull = os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, 1)
    os.dup2(devnull, 2)
    try:
        with contextlib.redirect_stdout(io.StringIO()):
            yield
    finally:
        sys.stdout.flush()
        sys.stderr.flush()
        for fd, old in zip((1, 2), saved):
            os.dup2(old, fd)
            os.close(old)
        os.close(devnull)
