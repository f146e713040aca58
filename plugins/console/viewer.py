"""``xrtk dataset view DATASET``: a recorded episode in the browser, on viser.

One page: an episode picker, Play/Pause, a time slider, speed and loop; the robot replayed in 3-D
from ``observation.state`` with ``action`` as a translucent ghost (:class:`~xrtk.plugins.console.robot3d.Robot3D`),
the operator's head and controllers from the recorded XR stream (mapped into the robot world with the
dataset's frame mapping), the episode's camera videos at the slider's time, and plots of state, action
and the XR stream. What is read and computed lives in :mod:`xrtk.plugins.console.viewer_data`.

GUI callbacks (viser's threads) only change the :class:`~viewer_data.Playback` state (or switch the
episode) and set ``_wake``; one drawing thread turns the playback time into a frame index and draws
that frame (pose, video pictures, labels). One lock covers all three, so decoding, an episode switch
and scene updates never run concurrently.
"""

from __future__ import annotations

import contextlib
import io
import logging
import math
import secrets
import signal
import threading
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from xrtk.errors import XrtkError
from xrtk.frames import FrameMapping
from xrtk.plugins.console.viewer_data import (
    PRESENT,
    Episode,
    JointMatch,
    Playback,
    VideoReader,
    load_episode,
    plot_points,
    recorded_robot,
    xrtk_meta,
)
from xrtk.types import RobotDescription, quat_to_matrix

log = logging.getLogger("xrtk.viewer")

DEFAULT_PORT = 8091
DRAW_HZ = 30.0  # the drawing thread's rate while playing (at most the dataset's fps)
#: where the 3-D view starts (m, robot world): in front of the robot, to its right, a little above
CAMERA_POSITION, CAMERA_LOOK_AT = (1.75, -1.25, 1.4), (0.25, 0.0, 0.8)
SPEEDS = ("0.25", "0.5", "1", "2", "4")
#: the operator's tracked devices drawn in 3-D (xr.<name>.pose): name -> axes length (m)
OPERATOR = {"head": 0.12, "left": 0.08, "right": 0.08}


def robot_model(
    ds: Any, robot: str | None = None, pipeline: str | None = None, registry: Any = None
) -> RobotDescription:
    """The robot model (a description with a URDF) to replay ``ds`` on: the shipped scene ``robot``, the
    robot of ``pipeline``, or the scene the dataset was recorded with. XrtkError (one line) otherwise."""
    from xrtk.robots.models import get_scene, scene_names

    if pipeline:
        from xrtk.pipeline import build_pipeline, load_pipeline

        spec = load_pipeline(pipeline, registry=registry)
        spec.recorder = None
        desc = build_pipeline(spec).robot.description
        where = f"pipeline {pipeline}'s robot {desc.name!r}"
    else:
        name = robot or recorded_robot(ds)
        if name not in scene_names():
            said = f"--robot {name!r} is" if robot else f"its robot {name or '(not recorded)'!r} is"
            raise XrtkError(
                f"{ds.root}: {said} not a shipped robot model ({', '.join(scene_names())}); "
                "name one with --robot SCENE or --pipeline PIPELINE"
            )
        desc = get_scene(name).description
        where = f"robot {name!r}"
    if not desc.urdf:
        raise XrtkError(f"{where} has no URDF model to draw; name another with --robot or --pipeline")
    return desc


def frame_mapping(ds: Any) -> FrameMapping:
    """The headset-to-robot frame mapping the dataset was recorded with (``meta/xrtk.json``), else xrtk's default."""
    try:
        m = xrtk_meta(ds)["frame_mapping"]
        return FrameMapping(np.array(m["rotation"]), np.array(m["translation"]))
    except (ValueError, KeyError, TypeError):
        return FrameMapping()


@dataclass
class ViewerOptions:
    """Where to serve: ``host``/``port`` (0: any free port); ``token`` "" = generated when ``host`` is not
    loopback (given: required on any address)."""

    episode: int = 0
    host: str = "127.0.0.1"
    port: int = DEFAULT_PORT
    token: str = ""


class DatasetViewer:
    """Serves one dataset ``ds`` (a check.Dataset) on ``server`` (a viser.ViserServer) over the robot model ``desc``."""

    def __init__(self, ds: Any, desc: RobotDescription, server: Any, episode: int = 0):
        from xrtk.plugins.console.robot3d import Robot3D

        self.ds, self.desc, self.server = ds, desc, server
        self.episode: Episode = load_episode(ds, episode)  # bad index: XrtkError before anything is drawn
        self.mapping = frame_mapping(ds)
        # the playback, the episode switch and drawing, between viser's threads and ours
        self._lock = threading.RLock()
        self._wake = threading.Event()
        self._stop = threading.Event()
        self.playback = Playback(self.episode.duration_s)
        self.shown_frame = -1  # the frame index on the page (the tests read it)
        self.url = ""
        self.gate: Any = None  # the TokenGate in front of a viewer bound beyond loopback
        self.draws = 0
        server.scene.set_up_direction("+z")
        server.scene.add_grid("/grid", width=4.0, height=4.0, cell_size=0.25, position=(0.0, 0.0, 0.0))
        server.initial_camera.position = CAMERA_POSITION
        server.initial_camera.look_at = CAMERA_LOOK_AT
        self.robot = Robot3D(server, desc, "/robot")
        self.ghost = Robot3D.ghost(server, desc, "/action")
        self.operator = {
            name: server.scene.add_frame(f"/operator/{name}", axes_length=size, axes_radius=size / 12)
            for name, size in OPERATOR.items()
        }
        for name in OPERATOR:
            server.scene.add_label(f"/operator/{name}/label", f"XR {name}", font_screen_scale=0.8)
        self._gui()
        self._load(self.episode)
        self._thread = threading.Thread(target=self._draw_loop, name="dataset-viewer", daemon=True)

    # -- GUI ---------------------------------------------------------------------------------------
    def _gui(self) -> None:
        gui, ds = self.server.gui, self.ds
        gui.configure_theme(control_width="large", dark_mode=False, show_share_button=False)
        gui.add_markdown(
            f"**{ds.root.name}**: LeRobotDataset {ds.version}, {len(ds.episodes)} episodes, "
            f"{ds.fps} fps, robot `{self.desc.name}`"
        )
        self.pick = gui.add_dropdown(
            "Episode",
            [self._label(e) for e in ds.episodes],
            initial_value=self._label(ds.episodes[self.episode.index]),
        )
        self.play = gui.add_button("Play", icon=None)
        self.slider = gui.add_slider("Time (s)", 0.0, max(self.episode.duration_s, 1e-3), 1.0 / ds.fps, 0.0)
        self.speed = gui.add_dropdown("Speed", SPEEDS, initial_value="1")
        self.loop = gui.add_checkbox("Loop", False)
        self.show_ghost = gui.add_checkbox("Action (ghost)", True)
        self.status = gui.add_markdown("")
        self.cameras = gui.add_folder("Cameras")
        self.plots = gui.add_folder("Plots", expand_by_default=True)
        self.images: dict[str, Any] = {}
        self.plot_handles: list[Any] = []
        self.pick.on_update(self._on_pick)
        self.play.on_click(self._on_play)
        self.slider.on_update(self._on_slider)
        self.speed.on_update(lambda e: self._with_lock(self.playback.set_speed, float(self.speed.value)))
        self.loop.on_update(lambda e: setattr(self.playback, "loop", bool(self.loop.value)))
        self.show_ghost.on_update(lambda e: self._set_ghost())

    def _label(self, e: Any) -> str:
        return f"{e.index}: {e.length} frames, {e.length / self.ds.fps:.1f} s" + (
            f", {e.tasks[0]}" if e.tasks else ""
        )

    def _with_lock(self, fn: Any, *args: Any) -> None:
        with self._lock:
            fn(*args, time.monotonic())
        self._wake.set()

    def _on_pick(self, event: Any) -> None:
        k = [self._label(e) for e in self.ds.episodes].index(self.pick.value)
        if k != self.episode.index:
            self.select(k)

    def _on_play(self, event: Any) -> None:
        with self._lock:
            pb, now = self.playback, time.monotonic()
            pb.pause(now) if pb.playing else pb.play(now)
        self._wake.set()

    def _on_slider(self, event: Any) -> None:
        if event.client is None:  # our own update while playing
            return
        self._with_lock(self.playback.seek, float(self.slider.value))

    def _set_ghost(self) -> None:
        self.ghost.visible = bool(self.show_ghost.value) and self.episode.action is not None

    # -- episodes ------------------------------------------------------------------------------------
    def select(self, k: int) -> None:
        """Show episode ``k`` from its start, paused (XrtkError if the dataset has no such episode)."""
        ep = load_episode(self.ds, k)
        with self._lock:
            self._load(ep)
        self._wake.set()

    def _load(self, ep: Episode) -> None:
        """Swap in ``ep``: the playback, joint matching, video readers, camera images and plots."""
        for r in getattr(self, "readers", {}).values():
            r.close()
        self.episode = ep
        self.playback = Playback(ep.duration_s, float(self.speed.value), bool(self.loop.value))
        self.match = JointMatch(ep.names, self.desc.joint_names, self.desc.home_position())
        self.base = ep.base_path()  # a mobile base's pose per frame (None: a fixed base)
        if not self.match.matched:
            raise XrtkError(
                f"{self.ds.root}: the dataset's joints ({', '.join(ep.names[:4])}, ...) name none of the joints "
                f"of robot {self.desc.name!r}; name its model with --robot or --pipeline"
            )
        self.readers: dict[str, VideoReader] = {}
        self.slider.max = max(ep.duration_s - 1.0 / ep.fps, 1.0 / ep.fps)
        self.slider.value = 0.0
        if self.pick.value != self._label(self.ds.episodes[ep.index]):
            self.pick.value = self._label(self.ds.episodes[ep.index])
        self._camera_images(ep)
        self._plot(ep)
        self._set_ghost()
        self.shown_frame = -1

    def _camera_images(self, ep: Episode) -> None:
        for h in self.images.values():
            h.remove()
        self.images = {}
        with self.cameras:
            for v in ep.videos:
                self.images[v.name] = self.server.gui.add_image(
                    np.zeros((2, 2, 3), np.uint8), label=v.name, format="jpeg", jpeg_quality=85
                )

    def _plot(self, ep: Episode) -> None:
        from viser import uplot

        for h in self.plot_handles:
            h.remove()
        self.plot_handles = []
        with self.plots:
            for p in ep.plots():
                series = (
                    uplot.Series(label="t (s)"),
                    *(uplot.Series(label=n, stroke=_colour(i), width=1.5) for i, n in enumerate(p.names)),
                )
                t, values = plot_points(p, ep.fps)
                data = (t, *values.T)
                self.plot_handles.append(
                    self.server.gui.add_uplot(
                        data,
                        series,
                        title=p.title,
                        aspect=2.0,
                        scales={"x": uplot.Scale(time=False, auto=True)},  # seconds, not dates
                        legend=uplot.Legend(show=len(p.names) <= 8),
                    )
                )

    # -- drawing ---------------------------------------------------------------------------------------
    def start(self) -> None:
        self._thread.start()

    def close(self) -> None:
        """Stop drawing and serving."""
        self.stop()
        if self.gate is not None:
            self.gate.stop()
        _stop_viser(self.server)

    def stop(self) -> None:
        self._stop.set()
        self._wake.set()
        if self._thread.is_alive():
            self._thread.join(timeout=10.0)
        with self._lock:
            for r in self.readers.values():
                r.close()
            self.readers = {}

    def _draw_loop(self) -> None:
        period = 1.0 / min(DRAW_HZ, float(self.ds.fps))
        while not self._stop.is_set():
            try:
                self.draw_once()
            except Exception:  # one bad frame (an unreadable video) must not end the viewer
                log.exception("viewer: drawing failed")
            self._wake.wait(period if self.playback.playing else 1.0)
            self._wake.clear()

    def draw_once(self) -> int:
        """Draw the frame at the playback's current time (if it is not on the page yet); its index."""
        with self._lock:
            ep = self.episode
            k = ep.frame_at(self.playback.time(time.monotonic()))
            label = "Pause" if self.playback.playing else "Play"
            if self.play.label != label:
                self.play.label = label
            if k == self.shown_frame:
                return k
            self.slider.value = round(k / ep.fps, 6)  # the frame's time (a no-op when the user put it there)
            self._draw(ep, k)
            self.shown_frame = k
            self.draws += 1
            self.status.content = (
                f"episode **{ep.index}**, frame **{k}** / {ep.length - 1}, t **{k / ep.fps:.2f}** s"
                + (f", task: {ep.task}" if ep.task else "")
            )
            return k

    def _draw(self, ep: Episode, k: int) -> None:
        with self.server.atomic():
            if self.base is not None:
                x, y, yaw = self.base[k]
                for r in (self.robot, self.ghost):
                    r.root.position = (x, y, 0.0)
                    r.root.wxyz = (math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2))
            self.robot.show(self.match.vector(ep.state[k]))
            if ep.action is not None:
                self.ghost.show(self.match.vector(ep.action[k]))
            self._operator(ep, k)
        for v in ep.videos:
            reader = self.readers.get(v.name)
            if reader is None:
                reader = self.readers[v.name] = VideoReader(v, ep.fps)
            img = reader.frame(k)
            if img is not None and v.name in self.images:
                self.images[v.name].image = img

    def _operator(self, ep: Episode, k: int) -> None:
        """The operator's head and controllers at frame ``k``, mapped into the robot world (hidden when absent)."""
        from xrtk.plugins.console.robot3d import wxyz

        status = ep.xr.get("xr.status")
        for name, handle in self.operator.items():
            pose = ep.xr.get(f"xr.{name}.pose")
            present = pose is not None and (status is None or bool(status[k, PRESENT[name]]))
            handle.visible = present
            if present:
                p = np.asarray(pose[k], dtype=np.float64)
                handle.position = self.mapping.point(p[:3])
                handle.wxyz = wxyz(self.mapping.orientation(quat_to_matrix(p[3:7])))


def _no_share_url(verbose: bool = True) -> None:
    return None


def _colour(i: int) -> str:
    palette = (
        "#1f77b4",
        "#ff7f0e",
        "#2ca02c",
        "#d62728",
        "#9467bd",
        "#8c564b",
        "#e377c2",
        "#7f7f7f",
        "#bcbd22",
        "#17becf",
    )
    return palette[i % len(palette)]


def serve(ds: Any, desc: RobotDescription, opts: ViewerOptions) -> DatasetViewer:
    """Start a viewer of ``ds`` (its ``url`` to print; ``close()`` it). Bound to a non-loopback address (or
    given ``opts.token``) viser listens on loopback behind the console's token gate."""
    from xrtk.plugins.console.gate import TokenGate

    token = token_for(opts.host, opts.token)
    server = _viser("127.0.0.1", 0) if token else _viser(opts.host, opts.port)
    gate = None
    try:
        if token:
            gate = TokenGate(opts.host, opts.port, server.get_port(), token)
            try:
                gate.start()
            except OSError as exc:
                raise XrtkError(
                    f"cannot serve the viewer on {opts.host}:{opts.port}: {exc.strerror or exc}"
                ) from None
        viewer = DatasetViewer(ds, desc, server, opts.episode)
    except BaseException:
        if gate is not None:
            gate.stop()
        _stop_viser(server)
        raise
    viewer.gate = gate
    shown = "127.0.0.1" if opts.host in ("0.0.0.0", "::") else opts.host
    host = f"[{shown}]" if ":" in shown else shown
    viewer.url = (
        f"http://{host}:{gate.port}/?token={token}" if gate else f"http://{host}:{server.get_port()}/"
    )
    viewer.start()
    return viewer


def token_for(host: str, given: str = "") -> str:
    """The token a viewer on ``host`` requires: ``given``, else a fresh one beyond loopback, else none ("")."""
    from xrtk.plugins.console.server import is_loopback

    return given or ("" if is_loopback(host) else secrets.token_urlsafe(18))


def _viser(host: str, port: int) -> Any:
    import viser

    with contextlib.redirect_stdout(io.StringIO()):  # viser's banner (the caller prints the URL)
        server = viser.ViserServer(host=host, port=port, label="xrtk dataset viewer", verbose=False)
    server.request_share_url = (
        _no_share_url  # never tunnel the page to a public relay (a page can ask for it)
    )
    return server


def _stop_viser(server: Any) -> None:
    with contextlib.redirect_stdout(io.StringIO()):
        server.stop()


def add_view_arguments(p: Any) -> None:
    """The options of ``xrtk dataset view``."""
    p.add_argument("path", help="a LeRobot dataset folder (v3.0 as xrtk records it, or a v2.1 export)")
    p.add_argument("--episode", type=int, default=0, help="episode shown first (default 0)")
    p.add_argument(
        "--port", type=int, default=DEFAULT_PORT, help=f"port (default {DEFAULT_PORT}; 0: any free port)"
    )
    p.add_argument(
        "--bind",
        default="127.0.0.1",
        help="address to serve on (default 127.0.0.1: this machine only; any other needs the token printed in the URL)",
    )
    p.add_argument("--robot", help="the shipped robot model to replay on (default: the dataset's robot)")
    p.add_argument("--pipeline", help="replay on this pipeline's robot model instead")


def run_view(ds: Any, args: Any) -> int:
    """``xrtk dataset view``: serve ``ds`` until Ctrl-C or SIGTERM (prints ``viewer: URL``)."""
    if args.port < 0 or args.port > 65535:
        raise XrtkError(f"--port {args.port}: not a port (0..65535; 0 = any free port)")
    desc = robot_model(ds, args.robot, args.pipeline, getattr(args, "registry", None))
    viewer = serve(ds, desc, ViewerOptions(args.episode, args.bind, args.port))
    print(f"viewer: {viewer.url}", flush=True)
    done = threading.Event()
    old = {sig: signal.signal(sig, lambda s, f: done.set()) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        done.wait()
    finally:
        for sig, handler in old.items():
            signal.signal(sig, handler)
        viewer.close()
    return 0
