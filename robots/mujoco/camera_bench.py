"""``xrtk bench camera``: the MuJoCo camera's achieved rate and the control loop beside it, render process vs a render thread.

Each round runs the shipped ``default_video`` pipeline (dual UR5e, placo IK, the ``mujoco`` head
stereo source, the headset and browser sinks on loopback) for ``--duration`` s while a loopback
headset asks for ``--fps`` (OPEN_CAMERA through the real headset sink, the H.264 read and
discarded). Two cases, alternated round by round in one run:

- **render process**: the backend as shipped (:mod:`xrtk.robots.mujoco.render`);
- **baseline, render thread**: what xrtk did before, patched onto the same backend: ``mj_copyData``
  under the physics lock and a ``mujoco.Renderer`` on a thread of the loop's process.

Per case (medians over rounds): the source's achieved fps (the run summary's ``video.fps``), the
loop's tick p50 / p99 (``median_us`` / ``p99_us``) and overruns. Targets (printed met/missed): the
render process achieves >= 95 % of the asked fps; its loop tick p99 is no worse than the baseline's.
Run it under load to see what the process buys (e.g. four ``python -c 'while 1: pass'``).

Then, per case, the **interpreter time a render takes from other threads**, which other jobs' load
cannot blur: frames rendered back to back while a pure-Python thread runs; that thread's wall time
minus its CPU time minus its run-queue wait (``/proc/self/task/TID/schedstat``) is the time it
waited for the GIL, reported per frame (Linux; skipped elsewhere).
"""

from __future__ import annotations

import queue
import socket
import threading
import time
from typing import Any

import numpy as np

from xrtk.errors import ConfigError, DeviceError
from xrtk.hookspecs import Benchmark, hookimpl
from xrtk.progress import Progress

FPS_TARGET = 0.95  # of the asked rate
CASES = ("render process", "baseline: render thread")


class ThreadRenderer:
    """The baseline: renders on a thread of the loop's process (the backend's way before the render process)."""

    def __init__(self, robot: Any):
        self.robot = robot
        self.jobs: queue.Queue = queue.Queue()
        self.thread: threading.Thread | None = None

    def render_side_by_side(
        self, cameras: tuple[str, ...], width: int, height: int, timeout: float = 5.0
    ) -> np.ndarray:
        if self.thread is None:
            self.thread = threading.Thread(target=self._run, name="baseline-render", daemon=True)
            self.thread.start()
        box: list[Any] = []
        done = threading.Event()
        self.jobs.put((cameras, width, height, box, done))
        if not done.wait(timeout) or not isinstance(box[0], np.ndarray):
            raise DeviceError(f"baseline render failed: {box[0] if box else 'timeout'}")
        return box[0]

    def _run(self) -> None:
        r, mj = self.robot, self.robot._mj
        data = mj.MjData(r.model)
        renderers: dict[tuple[int, int], Any] = {}
        while True:
            job = self.jobs.get()
            if job is None:
                break
            cameras, w, h, box, done = job
            try:
                with r._lock:
                    mj.mj_copyData(data, r.model, r.data)
                rr = renderers.get((w, h)) or renderers.setdefault((w, h), mj.Renderer(r.model, h, w))
                views = []
                for cam in cameras:
                    rr.update_scene(data, camera=cam)
                    rr.scene.flags[mj.mjtRndFlag.mjRND_SHADOW] = 0
                    rr.scene.flags[mj.mjtRndFlag.mjRND_REFLECTION] = 0
                    views.append(rr.render().copy())
                box.append(np.hstack(views))
            except Exception as exc:  # noqa: BLE001 - handed to the caller
                box.append(exc)
            done.set()
        for rr in renderers.values():
            rr.close()

    def close(self) -> None:
        if self.thread is not None:
            self.jobs.put(None)
            self.thread.join(5.0)


class Headset:
    """A loopback headset: OPEN_CAMERA to the sink, then read and discard its H.264 (counting bytes)."""

    def __init__(self, fps: int, width: int, height: int):
        self.fps, self.width, self.height = fps, width, height
        self.server = socket.create_server(("127.0.0.1", 0))
        self.server.settimeout(10.0)
        self.bytes = 0
        self.stop = threading.Event()
        self.control: socket.socket | None = None
        self.thread = threading.Thread(target=self._run, name="bench-headset", daemon=True)

    def open(self, sink: Any) -> None:
        self.sink = sink
        self.thread.start()

    def _run(self) -> None:
        from xrtk.devices.video import protocol as P

        end = time.monotonic() + 30.0
        while not self.sink.port and time.monotonic() < end and not self.stop.is_set():
            time.sleep(0.02)  # the sink is listening once its port is known
        self.control = socket.create_connection(("127.0.0.1", self.sink.port), timeout=10.0)
        req = P.CameraRequest(
            width=self.width,
            height=self.height,
            fps=self.fps,
            bitrate=4_000_000,
            port=self.server.getsockname()[1],
            camera="ZED",
            ip="127.0.0.1",
        )
        self.control.sendall(P.encode_message(P.OPEN_CAMERA, req.pack()))
        try:
            video, _ = self.server.accept()
        except TimeoutError:
            return
        video.settimeout(0.5)
        buf = bytearray(1 << 16)
        with video:
            while not self.stop.is_set():
                try:
                    n = video.recv_into(buf)
                except TimeoutError:
                    continue
                except OSError:
                    return
                if not n:
                    return
                self.bytes += n

    def close(self) -> None:
        self.stop.set()
        self.thread.join(5.0)
        for s in (self.control, self.server):
            if s is not None:
                s.close()


def run_case(case: str, duration: float, fps: int) -> dict[str, Any]:
    """One run of default_video with a headset asking for ``fps``; the figures of its summary."""
    from xrtk.loop import ControlLoop
    from xrtk.pipeline import build_pipeline, load_pipeline

    overrides = [
        "video.sinks[0].bind=127.0.0.1",
        "video.sinks[0].port=0",
        "video.sinks[1].port=0",
        f"video.sources[0].max_fps={max(fps, 1)}",
    ]
    pipe = build_pipeline(load_pipeline("default_video", overrides))
    baseline = ThreadRenderer(pipe.robot) if case != CASES[0] else None
    if baseline is not None:
        pipe.robot.render_side_by_side = baseline.render_side_by_side  # type: ignore[method-assign]
    headset = Headset(fps, 1280, 480)
    headset.open(pipe.video_sinks[0])
    try:
        s = ControlLoop(pipe).run(duration, install_signals=False)
    finally:
        headset.close()
        if baseline is not None:
            baseline.close()
    return {
        "fps": s["video"]["fps"].get("head") or 0.0,
        "p50": s["tick"]["p50_us"],
        "p99": s["tick"]["p99_us"],
        "overruns": s["overruns"] / max(1, s["ticks"]),
        "bytes": headset.bytes,
    }


def _schedstat() -> tuple[int, int] | None:
    """(ns on a CPU, ns waiting on a run queue) of the calling thread; None where /proc has no schedstat."""
    try:
        with open(f"/proc/self/task/{threading.get_native_id()}/schedstat") as f:
            cpu, runq, _ = map(int, f.read().split())
    except (OSError, ValueError):
        return None
    return cpu, runq


def gil_wait(case: str, seconds: float) -> dict[str, float] | None:
    """Renders back to back for ``seconds`` on a thread while this thread runs pure Python: the time this
    thread waited for the interpreter per frame (us), and frames per second. None without schedstat."""
    from xrtk.interfaces import BuildContext
    from xrtk.robots.mujoco import MujocoBackend, MujocoSettings

    if _schedstat() is None:
        return None
    robot = MujocoBackend(MujocoSettings(scene="dual_ur5e"), BuildContext())
    robot.connect()
    renderer: Any = ThreadRenderer(robot) if case != CASES[0] else robot
    cams = ("head_left", "head_right")
    stop, frames = threading.Event(), [0]

    def render() -> None:
        while not stop.is_set():
            renderer.render_side_by_side(cams, 640, 480)
            frames[0] += 1

    try:
        renderer.render_side_by_side(cams, 640, 480)  # started before the measurement
        worker = threading.Thread(target=render, name="bench-render", daemon=True)
        worker.start()
        before, t0 = _schedstat(), time.perf_counter_ns()
        end = t0 + int(seconds * 1e9)
        while time.perf_counter_ns() < end:
            x = 0
            for i in range(1000):
                x += i
        after, t1 = _schedstat(), time.perf_counter_ns()
        stop.set()
        worker.join(10.0)
    finally:
        if isinstance(renderer, ThreadRenderer):
            renderer.close()
        robot.close()
    assert before is not None and after is not None
    blocked = (t1 - t0) - (after[0] - before[0]) - (after[1] - before[1])
    n = max(1, frames[0])
    return {"us_per_frame": max(0.0, blocked) / n / 1e3, "fps": frames[0] / seconds}


MAX_DURATION, MAX_ROUNDS = 600.0, 20


def check_args(args: Any) -> None:
    issues = []
    if not 2.0 <= args.duration <= MAX_DURATION:
        issues.append(f"--duration {args.duration:g}: out of range; valid: 2..{MAX_DURATION:g} s")
    if not 1 <= args.rounds <= MAX_ROUNDS:
        issues.append(f"--rounds {args.rounds}: out of range; valid: 1..{MAX_ROUNDS}")
    if not 1 <= args.fps <= 240:
        issues.append(f"--fps {args.fps}: out of range; valid: 1..240 (what a headset may request)")
    if issues:
        raise ConfigError(issues)


def run(args: Any) -> dict[str, Any]:
    check_args(args)
    results: dict[str, list[dict[str, Any]]] = {c: [] for c in CASES}
    waits: dict[str, list[dict[str, float]]] = {c: [] for c in CASES}
    title = f"xrtk bench camera: default_video, a headset asking {args.fps} fps, {args.rounds} x 2 runs of {args.duration:g} s"
    with Progress(title, total=4 * args.rounds, unit="run") as bar:
        for _ in range(args.rounds):
            for case in CASES:
                res = run_case(case, args.duration, args.fps)
                results[case].append(res)
                bar.advance(note=f"{case}: {res['fps']:.1f} fps, tick p99 {res['p99']:.0f} us")
            for case in CASES:
                w = gil_wait(case, min(args.duration, 10.0))
                if w is not None:
                    waits[case].append(w)
                bar.advance(
                    note=f"{case}: GIL wait " + (f"{w['us_per_frame']:.0f} us per frame" if w else "n/a")
                )
    med = {
        c: {k: float(np.median([r[k] for r in rs])) for k in ("fps", "p50", "p99", "overruns")}
        for c, rs in results.items()
    }
    base = med[CASES[1]]
    rows = [
        {
            "case": f"{c} ({args.fps} fps asked)",
            "fps": round(m["fps"], 1),
            "median_us": round(m["p50"], 1),
            "p99_us": round(m["p99"], 1),
            "overruns": f"{100 * m['overruns']:.2f} %",
            "vs_baseline": f"{m['fps'] / base['fps']:.2f}x fps" if base["fps"] else "n/a",
        }
        for c, m in med.items()
    ]
    for c, ws in waits.items():
        if ws:
            us = float(np.median([w["us_per_frame"] for w in ws]))
            rows.append(
                {
                    "case": f"GIL wait of a Python thread per frame: {c}",
                    "fps": round(float(np.median([w["fps"] for w in ws])), 1),
                    "median_us": round(us, 1),
                    "p99_us": round(float(np.max([w["us_per_frame"] for w in ws])), 1),
                    "overruns": "",
                    "vs_baseline": "",
                }
            )
    proc = med[CASES[0]]
    notes = [
        f"target: the render process achieves >= {FPS_TARGET:.0%} of {args.fps} fps: {proc['fps']:.1f} fps: "
        + ("met" if proc["fps"] >= FPS_TARGET * args.fps else "MISSED"),
        f"target: loop tick p99 with the render process <= the render thread's: {proc['p99']:.0f} vs "
        f"{base['p99']:.0f} us: " + ("met" if proc["p99"] <= base["p99"] else "MISSED"),
        "median_us / p99_us: the control loop's tick; fps: the source's achieved rate (run summary video.fps)",
        (
            "GIL rows: frames back to back beside a pure-Python thread; median_us / p99_us: its wait for the "
            "interpreter per frame (median / max over rounds), fps: the render rate then"
        ),
    ]
    return {
        "rows": rows,
        "columns": ["case", "fps", "median_us", "p99_us", "overruns", "vs_baseline"],
        "notes": notes,
        "rounds": results,
        "gil_wait": waits,
    }


def add_arguments(parser: Any) -> None:
    parser.add_argument(
        "--duration", type=float, default=15.0, help=f"seconds per run, 2..{MAX_DURATION:g} (default 15)"
    )
    parser.add_argument(
        "--rounds", type=int, default=3, help=f"runs per case, alternated, 1..{MAX_ROUNDS} (default 3)"
    )
    parser.add_argument(
        "--fps", type=int, default=60, help="the rate the headset asks for (default 60, the stock request)"
    )


@hookimpl
def xrtk_benchmarks() -> list[Benchmark]:
    return [
        Benchmark(
            "camera",
            "MuJoCo camera: achieved fps and the loop's tick, render process vs a render thread",
            run,
            add_arguments,
        )
    ]
