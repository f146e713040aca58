"""The operator console: a viser page showing the running loop live, with e-stop and episode controls.

:class:`Console` attaches to a :class:`~xrtk.loop.ControlLoop` through its ``on_tick`` callback (a
:class:`~xrtk.plugins.console.feed.Feed`: the loop publishes one copy per tick and never waits) and
serves the page from its own threads:

* the scene thread, at ``console.rate_hz`` (30 Hz) while a page is open: the robot at the measured
  joints, a translucent copy at the commanded ones, the modes' goals as frames, the head gimbal's
  gaze and the base velocity as arrows, the operator (head, controllers, hand skeletons) mapped into
  the robot frame, the safety layer's workspace box; 10 Hz samples for the rolling 30 s plots; the
  status at 4 Hz; camera thumbnails at ``THUMBNAIL_FPS`` (encoded only while a page watches);
* viser's threads run the buttons: the e-stop and re-arm go to the operator gate (a flag applied at
  its next step, the path of the headset's button), the episode actions to the recorder through
  the feed's queue (run on the loop thread), the headset release to ``ControlLoop.request_release``.

Every action is logged and counted (:meth:`Console.report`, the run summary's ``console``).
Security: loopback by default; any other address requires a token, checked by
:class:`~xrtk.plugins.console.gate.TokenGate` in front of viser (docs/console.md).
"""

from __future__ import annotations

import collections
import contextlib
import html
import io
import ipaddress
import itertools
import logging
import math
import secrets
import sys
import threading
import time
from typing import Any

import numpy as np

from xrtk.errors import DeviceError
from xrtk.kinematics import pose_error
from xrtk.pipeline import ConsoleSettings
from xrtk.plugins.console.feed import Feed, Tick
from xrtk.plugins.console.gate import TokenGate
from xrtk.plugins.console.robot3d import Robot3D, wxyz
from xrtk.types import XRFrame

log = logging.getLogger("xrtk.console")

STATUS_HZ = 4.0
PLOT_HZ = 10.0
PLOT_WINDOW_S = 30.0
THUMBNAIL_FPS = 5.0
THUMBNAIL_WIDTH = 320
SWITCH_INTERVAL_S = 0.001
#: hand skeleton bones over the 26 OpenXR joints (wrist to each finger's chain)
HAND_BONES = tuple(
    (a, b)
    for chain in (
        (1, 2, 3, 4, 5),
        (1, 6, 7, 8, 9, 10),
        (1, 11, 12, 13, 14, 15),
        (1, 16, 17, 18, 19, 20),
        (1, 21, 22, 23, 24, 25),
    )
    for a, b in itertools.pairwise(chain)
)
ACTIONS = ("estop", "rearm", "start_episode", "stop_episode", "discard_episode", "release_headset")


def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def _url_host(host: str) -> str:
    return f"[{host}]" if ":" in host else host


class Console:
    """The console of one running loop. :meth:`start` returns the URL; :meth:`stop` ends it."""

    def __init__(self, loop: Any, settings: ConsoleSettings):
        self.loop, self.s = loop, settings
        self.pipe = loop.p
        self.description = self.pipe.robot.description
        self.feed = Feed(self.pipe.modes)
        previous = self._previous_on_tick = loop.on_tick
        if previous is None:
            loop.on_tick = self.feed
        else:

            def both(lp: Any) -> None:
                previous(lp)
                self.feed(lp)

            loop.on_tick = both
        gated = not is_loopback(settings.bind) or bool(settings.token)
        self.token = (settings.token or secrets.token_urlsafe(18)) if gated else ""
        self.actions: collections.Counter[str] = collections.Counter(dict.fromkeys(ACTIONS, 0))
        self.last_action_ns: dict[str, int] = {}  # monotonic ns of each action's latest request
        self.clients_max = 0
        self.url = ""
        self.server: Any = None
        self.gate: TokenGate | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._plots = _Plots(self.pipe)
        self._scene: _Scene | None = None
        self._panel: _Panel | None = None

    # -- lifecycle -----------------------------------------------------------------------------
    def start(self) -> str:
        import viser

        s = self.s
        host, port = ("127.0.0.1", 0) if self.token else (s.bind, s.port)
        with contextlib.redirect_stdout(io.StringIO()):  # viser prints a banner; xrtk prints the URL
            self.server = viser.ViserServer(host=host, port=port, label="xrtk console", verbose=False)
        port = self.server.get_port()
        if self.token:
            self.gate = TokenGate(s.bind, s.port, port, self.token)
            try:
                self.gate.start()
            except OSError as exc:
                self.server.stop()
                raise DeviceError(f"console: cannot listen on {s.bind}:{s.port}: {exc}") from None
            except BaseException:
                self.server.stop()
                raise
            port = self.gate.port
            shown = "127.0.0.1" if s.bind in ("0.0.0.0", "::") else s.bind
            self.url = f"http://{_url_host(shown)}:{port}/?token={self.token}"
        else:
            self.url = f"http://{_url_host(host)}:{port}/"
            if s.port and port != s.port:
                log.warning("console: port %d is taken; serving on %d", s.port, port)
        self._scene = _Scene(self.server, self.pipe)
        self._panel = _Panel(self)
        # the loop thread waits for the GIL at most one switch interval whenever it wakes while a
        # console thread (or viser's) runs Python: 1 ms instead of CPython's 5 ms while serving
        self._switch_interval = sys.getswitchinterval()
        sys.setswitchinterval(min(self._switch_interval, SWITCH_INTERVAL_S))
        self._thread = threading.Thread(target=self._run, name="xrtk-console", daemon=True)
        self._thread.start()
        return self.url

    def stop(self) -> None:
        """Stop serving and detach from the loop (its ``on_tick`` is what it was before)."""
        self.loop.on_tick = self._previous_on_tick
        self._stop.set()
        if self._thread is not None:
            self._thread.join(5.0)
            sys.setswitchinterval(self._switch_interval)
        if self.gate is not None:
            self.gate.stop()
        if self.server is not None:
            with contextlib.redirect_stdout(io.StringIO()):
                self.server.stop()

    @property
    def task(self) -> str:
        """The page's task text (what "Start episode" starts the episode with; empty: the recorder's)."""
        return self._panel.task.value if self._panel is not None else ""

    def report(self) -> dict[str, Any]:
        """The run summary's ``console`` section."""
        out: dict[str, Any] = {
            "url": self.url.split("?")[0],
            "actions": dict(self.actions),
            "clients_max": self.clients_max,
            "failed_requests": self.feed.failed_requests,
        }
        if self.gate is not None:
            out["refused_connections"] = self.gate.refused
        return out

    # -- actions (viser's threads) -------------------------------------------------------------
    def act(self, action: str, who: str = "") -> None:
        """Carry out one of ``ACTIONS`` (from a button), log it and count it."""
        received = time.monotonic_ns()
        rec = self.pipe.recorder
        task = self.task
        if action == "estop":
            self.loop.gate.request_estop()
        elif action == "rearm":
            self.loop.gate.request_rearm()
        elif action == "release_headset":
            self.loop.request_release()
        elif rec is None:
            log.warning("console: %s ignored: the pipeline records nothing (no recorder: section)", action)
            return
        elif action == "start_episode":
            self.feed.request(action, lambda: rec.start_episode(task.strip() or None))
        elif action == "stop_episode":
            self.feed.request(action, rec.end_episode)
        elif action == "discard_episode":
            self.feed.request(action, rec.discard_episode)
        else:
            raise ValueError(f"unknown console action {action!r}; choose one of: {', '.join(ACTIONS)}")
        self.actions[action] += 1
        self.last_action_ns[action] = received
        log.info(
            "console: %s%s",
            action.replace("_", " "),
            f" (task {task!r})" if action == "start_episode" else "",
        )
        if who:
            log.debug("console: %s from client %s", action, who)

    # -- the console's thread ------------------------------------------------------------------
    def _run(self) -> None:
        period = 1.0 / self.s.rate_hz
        next_plot = next_status = next_thumb = 0.0
        last_index = -1
        while not self._stop.wait(period):
            try:
                now = time.monotonic()
                tick = self.feed.latest
                watching = len(self.server.get_clients())
                self.clients_max = max(self.clients_max, watching)
                if tick is not None and now >= next_plot:
                    next_plot = now + 1.0 / PLOT_HZ
                    self._plots.sample(self.loop, tick, self._scene)
                if not watching:
                    continue
                if tick is not None and tick.index != last_index:
                    last_index = tick.index
                    self.feed.want_targets = True
                    self._scene.show(tick)
                if now >= next_status:
                    next_status = now + 1.0 / STATUS_HZ
                    self._panel.update(tick)
                if now >= next_thumb:
                    next_thumb = now + 1.0 / THUMBNAIL_FPS
                    self._panel.thumbnails()
            except Exception:
                log.exception("console: update failed")


class _Scene:
    """The 3-D scene: robot, commanded ghost, goals, gaze, base arrow, operator, workspace."""

    def __init__(self, server: Any, pipe: Any):
        self.server, self.pipe = server, pipe
        d = self.description = pipe.robot.description
        scene = server.scene
        server.initial_camera.position = (1.9, -1.7, 1.75)
        server.initial_camera.look_at = (0.35, 0.1, 0.95)
        scene.set_up_direction("+z")
        scene.add_grid(
            "/floor", width=4.0, height=4.0, cell_size=0.25, section_size=1.0, plane="xy", shadow_opacity=0.0
        )
        self.robot = Robot3D(server, d, "/robot")
        self.ghost = Robot3D.ghost(server, d, "/commanded")
        self.mapping = pipe.spec.mapping
        self.ee = {side: self.robot.model.frame_id(arm.ee_frame) for side, arm in d.arms.items()}
        self.errors_mm: dict[str, float] = {}
        self.goals: dict[str, Any] = {}
        self.operator = {
            part: scene.add_frame(f"/operator/{part}", axes_length=0.08, axes_radius=0.006, visible=False)
            for part in ("head", "left", "right")
        }
        self.hands = scene.add_line_segments(
            "/operator/hands", np.zeros((1, 2, 3), np.float32), (255, 170, 60), thickness=0.006, visible=False
        )
        self.gaze = scene.add_frame("/gaze", show_axes=False, visible=False)
        scene.add_arrows(
            "/gaze/arrow",
            np.array([[[0, 0, 0], [0.35, 0, 0]]], float),
            (230, 60, 200),
            shaft_radius=0.008,
            head_radius=0.02,
            head_length=0.05,
        )
        self.head_fid = self.ghost.model.frame_id(d.head[1]) if d.head else None
        self.base = scene.add_frame("/base_velocity", show_axes=False, visible=False)
        scene.add_arrows(
            "/base_velocity/arrow",
            np.array([[[0, 0, 0.02], [1.0, 0, 0.02]]], float),
            (40, 200, 90),
            shaft_radius=0.015,
            head_radius=0.04,
            head_length=0.08,
        )
        s = pipe.spec.safety
        if s.workspace_min is not None and s.workspace_max is not None:
            lo, hi = np.array(s.workspace_min, float), np.array(s.workspace_max, float)
            scene.add_box(
                "/workspace",
                (255, 200, 0),
                tuple(hi - lo),
                position=tuple((lo + hi) / 2),
                wireframe=True,
                opacity=0.6,
            )
        self.gripper_idx = {
            side: (d.index(a.gripper.joint), a.gripper.open, a.gripper.closed)
            for side, a in d.arms.items()
            if a.gripper is not None and a.gripper.joint in d.joint_names
        }

    def show(self, tick: Tick) -> None:
        with self.server.atomic():
            measured = tick.state.position if tick.state is not None else None
            if measured is not None:
                self.robot.show(measured)
            if measured is not None:
                cmd = np.where(np.isfinite(tick.command), tick.command, measured)
                self.ghost.show(cmd)
                if self.ghost.visible == tick.estopped:  # hidden while e-stopped: nothing moves
                    self.ghost.visible = not tick.estopped
            self._goals(tick)
            self._gaze(tick)
            self._base(tick)
            frame = tick.tick_input.newest if tick.tick_input is not None else None
            self._operator(frame)

    def tracking_errors_mm(self, tick: Tick) -> dict[str, float]:
        """Per arm: measured end effector to its goal (mm); only arms with a goal now."""
        out = {}
        if tick.state is None:
            return out
        model = self.robot.model
        model.set_configuration(tick.state.position)
        for side, goal in tick.targets.items():
            fid = self.ee.get(side)
            if fid is not None:
                dp, _ = pose_error(goal, model.frame(fid))
                if math.isfinite(dp):
                    out[side] = 1e3 * dp
        return out

    def _goals(self, tick: Tick) -> None:
        scene = self.server.scene
        for name, goal in tick.targets.items():
            h = self.goals.get(name)
            if h is None:
                h = self.goals[name] = scene.add_frame(f"/goals/{name}", axes_length=0.1, axes_radius=0.008)
            h.position, h.wxyz, h.visible = goal[:3, 3], wxyz(goal[:3, :3]), True
        for name, h in self.goals.items():
            if name not in tick.targets:
                h.visible = False

    def _gaze(self, tick: Tick) -> None:
        if self.head_fid is None:
            return
        t = self.ghost.model.frame(self.head_fid)
        self.gaze.position, self.gaze.wxyz, self.gaze.visible = t[:3, 3], wxyz(t[:3, :3]), True

    def _base(self, tick: Tick) -> None:
        v = tick.base_velocity
        speed = 0.0 if v is None else math.hypot(v[0], v[1])
        if v is None or speed < 1e-3:
            self.base.visible = False
            return
        yaw = math.atan2(v[1], v[0])
        self.base.wxyz = (math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2))
        self.base.scale = speed
        self.base.visible = True

    def _operator(self, frame: XRFrame | None) -> None:
        m = self.mapping
        parts = {
            "head": None if frame is None or frame.head is None else frame.head.pose,
            "left": None if frame is None or frame.left is None else frame.left.pose,
            "right": None if frame is None or frame.right is None else frame.right.pose,
        }
        for name, pose in parts.items():
            h = self.operator[name]
            if pose is None or not np.all(np.isfinite(pose.position)):
                h.visible = False
                continue
            h.position = m.point(pose.position)
            h.wxyz = wxyz(m.orientation(pose.rotation))
            h.visible = True
        segments = []
        for hand in (None if frame is None else frame.left_hand, None if frame is None else frame.right_hand):
            if hand is not None and hand.active:
                p = m.point(hand.positions)
                segments.append(
                    np.stack([p[[a for a, _ in HAND_BONES]], p[[b for _, b in HAND_BONES]]], axis=1)
                )
        if segments:
            self.hands.points = np.concatenate(segments).astype(np.float32)
            self.hands.visible = True
        else:
            self.hands.visible = False

    def gripper_openings(self, tick: Tick) -> dict[str, tuple[float, float]]:
        """Per arm: (commanded, measured) opening, 1 = open, 0 = closed (NaN: no target)."""
        out = {}
        for side, (i, open_, closed) in self.gripper_idx.items():
            span = open_ - closed or 1.0
            measured = tick.state.position[i] if tick.state is not None else math.nan
            out[side] = ((tick.command[i] - closed) / span, (measured - closed) / span)
        return out


class _Plots:
    """Rolling 30 s series sampled at PLOT_HZ: tick time, XR frame age, tracking error per arm,
    video frame age per source and latency per sink (stream)."""

    def __init__(self, pipe: Any):
        self.pipe = pipe
        n = int(PLOT_WINDOW_S * PLOT_HZ)
        self.t: collections.deque[float] = collections.deque(maxlen=n)
        self.series: dict[str, dict[str, collections.deque[float]]] = {
            "tick_ms": {},
            "xr_age_ms": {},
            "tracking_mm": {},
            "video_ms": {},
        }
        self.n = n
        self.handles: dict[str, Any] = {}
        self._last_total = 0
        self._last_count = 0
        self._stage_sums: dict[tuple[str, str], tuple[float, int]] = {}  # sink stream stage: (sum us, count)

    def _put(self, plot: str, name: str, value: float) -> None:
        d = self.series[plot].get(name)
        if d is None:
            d = self.series[plot][name] = collections.deque([math.nan] * (len(self.t) - 1), maxlen=self.n)
        d.append(value)

    def sample(self, loop: Any, tick: Tick, scene: Any) -> None:
        self.t.append(tick.stamp_ns / 1e9)
        h = loop.tick_hist
        count, total = h.count, h.total_ns
        mean = (total - self._last_total) / max(count - self._last_count, 1) / 1e6
        self._last_total, self._last_count = total, count
        self._put("tick_ms", "mean", mean)
        self._put("tick_ms", "last", tick.tick_ns / 1e6)
        age = tick.tick_input.age_s if tick.tick_input is not None else math.inf
        self._put("xr_age_ms", "age", 1e3 * age if math.isfinite(age) else math.nan)
        errors = scene.tracking_errors_mm(tick) if scene is not None else {}
        for side in scene.ee if scene is not None else ():
            self._put("tracking_mm", side, errors.get(side, math.nan))
        now = time.monotonic_ns()
        for name, frame in self.pipe.video.latest().items():
            self._put("video_ms", f"{name} age", (now - frame.capture_ns) / 1e6)
        for sink in self.pipe.video_sinks:
            for name, ms in self._sink_latency_ms(sink.name, _health(sink)).items():
                self._put("video_ms", name, ms)
        for plot in self.series.values():  # series that got no value this time
            for d in plot.values():
                if len(d) < len(self.t):
                    d.append(math.nan)

    def _sink_latency_ms(self, sink: str, health: dict[str, Any]) -> dict[str, float]:
        """A sink's latency since the last sample, ms: its ``latency_ms``, or per stream (the headset
        sink) the sum over its stages (capture ... send) of each stage's mean since the last sample."""
        lat = health.get("latency_ms")
        if isinstance(lat, (int, float)):
            return {f"{sink} latency": float(lat)}
        out = {}
        for st in health.get("streams") or ():
            if not isinstance(st, dict) or not isinstance(st.get("stages_us"), dict):
                continue
            key = f"{sink} {st.get('target', '')}".strip()
            total = 0.0
            for stage, h in st["stages_us"].items():
                sums = (h.get("mean_us", 0.0) * h.get("count", 0), h.get("count", 0))
                before = self._stage_sums.get((key, stage), (0.0, 0))
                self._stage_sums[key, stage] = sums
                n = sums[1] - before[1]
                total += (sums[0] - before[0]) / n if n > 0 else math.nan
            if math.isfinite(total):
                out[key] = total / 1e3
        return out

    def publish(self, gui: Any) -> None:
        """Send the series to the page (a plot per kind, made when its first series appears)."""
        if not self.t:
            return
        t = np.array(self.t) - self.t[-1]
        for plot, series in self.series.items():
            if not series:
                continue
            data = (t, *(np.array(d, float) for d in series.values()))
            h = self.handles.get(plot)
            if h is None or len(h.series) != len(data):
                if h is not None:
                    h.remove()
                self.handles[plot] = _uplot(gui, plot, list(series), data)
            else:
                h.data = data


PLOT_TITLES = {
    "tick_ms": "tick time (ms)",
    "xr_age_ms": "XR frame age (ms)",
    "tracking_mm": "tracking error per arm (mm)",
    "video_ms": "video (ms)",
}
COLOURS = ("#1f77b4", "#d62728", "#2ca02c", "#9467bd", "#ff7f0e", "#17becf")


def _uplot(gui: Any, plot: str, names: list[str], data: tuple) -> Any:
    from viser import uplot

    series = (uplot.Series(label="s"),) + tuple(
        uplot.Series(label=n, stroke=COLOURS[i % len(COLOURS)], width=1.5) for i, n in enumerate(names)
    )
    return gui.add_uplot(
        data,
        series,
        title=PLOT_TITLES[plot],
        scales={"x": uplot.Scale(time=False, range=(-PLOT_WINDOW_S, 0))},
        aspect=2.2,
    )


def _health(dev: Any) -> dict[str, Any]:
    try:
        return dev.health() or {}
    except Exception as exc:  # noqa: BLE001 - a display query
        return {"error": str(exc)}


class _Panel:
    """The control panel: buttons, task field, status, plots, thumbnails."""

    def __init__(self, console: Console):
        self.c = console
        server, pipe = console.server, console.pipe
        gui = self.gui = server.gui
        gui.configure_theme(control_width="large", show_logo=False, show_share_button=False)
        with gui.add_folder("Safety"):
            estop = gui.add_button("E-stop", color="red", icon=None, hint="latch the e-stop: the robot holds")
            rearm = gui.add_button(
                "Re-arm", color="green", hint="release the e-stop (motion resumes on a fresh clutch)"
            )
            self.safety = gui.add_html("")
        self.plots_folder = gui.add_folder("Plots (30 s)")
        with gui.add_folder("Recorder", visible=pipe.recorder is not None):
            self.task = gui.add_text("Task", pipe.spec.task or "")
            start = gui.add_button("Start episode", color="blue")
            stop = gui.add_button("Stop episode")
            discard = gui.add_button("Discard episode", color="orange")
            self.recorder = gui.add_html("")
        with gui.add_folder("Headset"):
            release = gui.add_button(
                "Release driving headset", hint="the next other headset to send tracking drives"
            )
            self.xr = gui.add_html("")
        with gui.add_folder("Loop"):
            self.status = gui.add_html("")
        self.cameras: dict[str, Any] = {}
        self.thumbnails_sent = 0  # pictures encoded for the page (only while one watches)
        self._thumb_seq: dict[str, int] = {}
        if pipe.video_sources:
            with gui.add_folder("Cameras"):
                for s in pipe.spec.video_sources:
                    self.cameras[s.name] = gui.add_image(
                        np.zeros((90, 160, 3), np.uint8), label=s.name, format="jpeg"
                    )
        for button, action in (
            (estop, "estop"),
            (rearm, "rearm"),
            (start, "start_episode"),
            (stop, "stop_episode"),
            (discard, "discard_episode"),
            (release, "release_headset"),
        ):
            button.on_click(lambda event, action=action: console.act(action, str(event.client_id)))
        self._last_ticks = 0
        self._last_t = time.monotonic()

    def update(self, tick: Tick | None) -> None:
        c, loop = self.c, self.c.loop
        now = time.monotonic()
        rate = (loop.ticks - self._last_ticks) / max(now - self._last_t, 1e-6)
        self._last_ticks, self._last_t = loop.ticks, now
        gate = loop.gate.report()
        estopped = gate["estopped"]
        self.safety.content = _html(
            [
                ("state", "E-STOPPED" if estopped else "armed", "estop"),
                ("e-stops", gate["estops"], "estops"),
                ("watchdog holds", gate["watchdog_holds"], "watchdog"),
                *_safety_rows(loop.safety.report()),
            ],
            alert=estopped,
        )
        rec = c.pipe.recorder
        if rec is not None:
            h = _health(rec)
            main = ("episodes_saved", "frames_saved", "episodes_discarded", "dropped_frames")
            self.recorder.content = _html(
                [("recording", "yes" if h.get("recording") else "no", "recording")]
                + [(k.replace("_", " "), h[k], k) for k in main if k in h]
                + [
                    (k.replace("_", " "), v, k)
                    for k, v in h.items()
                    if k not in main and k not in ("recording", "root") and v and not isinstance(v, dict)
                ]
            )
        xr = _health(c.pipe.xr)
        ti = tick.tick_input if tick is not None else None
        age = f"{1e3 * ti.age_s:.0f} ms" if ti is not None and math.isfinite(ti.age_s) else "-"
        rows = [
            ("input", ti.reason if ti is not None else "-", "xr_reason"),
            ("frame age", age, "xr_age"),
            ("stale ticks", gate["stale_ticks"], "stale"),
        ]
        for key in ("selected", "listen", "device", "accepted", "disconnects", "frames", "rate_hz"):
            if key in xr:
                rows.append(("driving" if key == "selected" else key, xr[key], ""))
        rows += headset_rows(xr)
        self.xr.content = _html(rows)
        rows = [
            ("ticks", loop.ticks, "ticks"),
            ("rate", f"{rate:.1f} Hz of {loop.rate_hz:g}", "rate"),
            ("overruns", loop.overruns, "overruns"),
            ("skipped", loop.skipped, ""),
            ("tick p50 / p99", _p(loop.tick_hist), "tick"),
        ]
        try:
            stages = list(loop.stages.items())
        except RuntimeError:  # the loop added a stage meanwhile: next time
            stages = []
        rows += [(f"  {name}", _p(h), "") for name, h in stages]
        if tick is not None:
            for side, (cmd, meas) in c._scene.gripper_openings(tick).items():
                rows.append((f"{side} gripper", f"{_pct(cmd)} cmd / {_pct(meas)} measured", ""))
            for side, mm in c._scene.tracking_errors_mm(tick).items():
                rows.append((f"{side} tracking error", f"{mm:.1f} mm", f"error_{side}"))
        rows.append(("console actions", sum(c.actions.values()), "actions"))
        self.status.content = _html(rows)
        with self.plots_folder:
            c._plots.publish(self.gui)

    def thumbnails(self) -> None:
        if not self.cameras:
            return
        for name, frame in self.c.pipe.video.latest().items():
            h = self.cameras.get(name)
            if h is None or self._thumb_seq.get(name) == frame.seq:
                continue
            self._thumb_seq[name] = frame.seq
            self.thumbnails_sent += 1
            img = frame.image
            step = max(1, img.shape[1] // THUMBNAIL_WIDTH)
            h.image = np.ascontiguousarray(img[::step, ::step])


def _safety_rows(report: dict[str, Any]) -> list[tuple[str, Any, str]]:
    """The safety layer's counters, the clamps on one line."""
    clamps = {k.removesuffix("_clamps"): v for k, v in report.items() if k.endswith("_clamps")}
    rows: list[tuple[str, Any, str]] = [
        ("clamps", ", ".join(f"{k} {v}" for k, v in clamps.items() if v) or "none", "")
    ]
    rows += [(k.replace("_", " "), v, "") for k, v in report.items() if not k.endswith("_clamps") and v]
    return rows


def headset_rows(xr_health: dict[str, Any]) -> list[tuple[str, Any, str]]:
    """One row per connected headset of an XR source's health (pico / quest): which drives, its
    address, round-trip time, frame age and per-section rates."""
    rows: list[tuple[str, Any, str]] = []
    for h in xr_health.get("headsets") or ():
        if not isinstance(h, dict):
            continue
        rates = ", ".join(
            f"{k} {v:.0f}" for k, v in (h.get("rates_hz") or {}).items() if isinstance(v, (int, float))
        )
        age, rtt = h.get("frame_age_s"), h.get("rtt_ms")
        parts = [
            "DRIVING" if h.get("driving") else "connected",
            str(h.get("address", "")),
            f"rtt {rtt:.1f} ms" if isinstance(rtt, (int, float)) else "",
            f"frame age {1e3 * age:.0f} ms" if isinstance(age, (int, float)) else "",
            f"rates/s {rates}" if rates else "",
        ]
        rows.append(
            (f"headset {h.get('serial') or '(no serial yet)'}", ", ".join(p for p in parts if p), "headset")
        )
    return rows


def _p(h: Any) -> str:
    if not h.count:
        return "-"
    return f"{h.percentile(50) / 1e3:.0f} / {h.percentile(99) / 1e3:.0f} us"


def _pct(x: float) -> str:
    return "-" if not math.isfinite(x) else f"{100 * x:.0f}%"


def _html(rows: list[tuple[str, Any, str]], alert: bool = False) -> str:
    """A small two-column table; a row with a key has ``data-xrtk=KEY`` on its value (for tests)."""
    style = "font-size:0.8em;width:100%;border-collapse:collapse"
    out = [f'<table style="{style}">']
    for label, value, key in rows:
        attr = f' data-xrtk="{key}"' if key else ""
        colour = ' style="color:#c00;font-weight:bold"' if alert and key == "estop" else ""
        out.append(
            f"<tr><td style='opacity:0.7;padding-right:8px'>{html.escape(str(label))}</td>"
            f"<td{attr}{colour}>{html.escape(str(value))}</td></tr>"
        )
    out.append("</table>")
    return "".join(out)
