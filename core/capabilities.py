"""Named capabilities: what some plugins can do beyond their interface, declared instead of guessed.

A capability is a :class:`typing.Protocol`. A plugin that has one says so by subclassing it (so a
reader sees it in the class line and a type checker checks the signatures); a plugin that needs
one checks ``isinstance(obj, Capability)`` once, when it is built, and refuses with a one-line
``ConfigError`` otherwise, instead of probing attributes at run time.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np


@runtime_checkable
class Renderable(Protocol):
    """A robot backend that draws what its cameras see (a simulator): the ``mujoco`` video source needs it.

    Implemented by the ``mujoco`` robot backend (:class:`xrtk.robots.mujoco.backend.MujocoBackend`).
    """

    @property
    def cameras(self) -> tuple[str, ...]:
        """Names of the cameras ``render`` accepts (e.g. ``head_left``, ``head_right``)."""
        ...

    def render(self, camera: str, width: int, height: int) -> np.ndarray:
        """The current view of ``camera``: a (height, width, 3) uint8 RGB image.

        Callable from any thread (it may block until the image is ready); valid after ``connect()``.
        Raises :class:`xrtk.errors.DeviceError` for an unknown camera, a size the renderer cannot
        draw, or a renderer that is not available on this machine.
        """
        ...

    def render_side_by_side(self, cameras: tuple[str, ...], width: int, height: int) -> np.ndarray:
        """The views of ``cameras`` at one instant, left to right: a (height, width * len(cameras), 3) uint8 image.

        A stereo pair drawn from one simulation state (two ``render`` calls may straddle a physics
        step). Callable from any thread, as ``render``, with the same errors.
        """
        ...

    def set_camera_ipd(self, cameras: tuple[str, str], ipd_m: float) -> None:
        """Move the stereo pair ``cameras`` (left, right) symmetrically so their centres are ``ipd_m`` metres apart.

        Valid after ``connect()``; raises :class:`xrtk.errors.DeviceError` for cameras that are not a pair.
        """
        ...


@runtime_checkable
class AdjustableRate(Protocol):
    """A video source that can run at the rate its viewers ask for (a render): the headset sink asks for
    the fps of each headset's request through :meth:`xrtk.video.VideoHub.request_fps`.

    Implemented by the ``mujoco`` video source (:class:`xrtk.devices.video.sources.MujocoVideoSource`).
    """

    def request_fps(self, fps: float | None) -> float:
        """Run at ``fps`` (the highest rate asked; None: nobody asks), within the source's own bounds;
        returns the rate it runs at from now on. Callable from any thread."""
        ...


@runtime_checkable
class ShowsTargets(Protocol):
    """A control mode that can say what it is steering toward, for a display (the operator console).

    Implemented by the ``arm-ik`` mode (:class:`xrtk.plugins.ik.mode.ArmIKMode`). Gripper openings,
    head directions and base velocities need no capability: they are in the command.
    """

    def targets(self) -> dict[str, np.ndarray]:
        """Goal poses being tracked now, by name (an arm's side): 4x4 transforms in the robot frame,
        copies the caller may keep; empty while nothing is engaged. Called on the control thread,
        between two ticks, at the display's rate."""
        ...


@runtime_checkable
class Interruptible(Protocol):
    """A robot backend that can hold by itself and then ask for a fresh clutch (a robot served over a
    link: :class:`xrtk.plugins.remote.robot.RemoteRobot`). The control loop asks once per tick, after
    reading the robot; on True it resets every control mode and re-seeds the safety layer from the
    measured state, so the robot moves again only when the operator engages afresh."""

    def take_interruption(self) -> bool:
        """True once after the robot held by itself (since the last call); cheap, never blocks."""
        ...
