"""Helpers for the dataset tests: a registry with the stand-in devices, recorded runs, a deterministic feed.

The stand-ins (robot ``fake-arm``, control mode ``follow``, camera ``pattern``) are the shipped
:mod:`xrtk.plugins.lerobot.fakes`, the ones ``xrtk bench record`` uses.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

WAIT_S = 120.0  # generous: only ever reached when something is broken


def registry():
    from xrtk.devices import synthetic
    from xrtk.plugins.lerobot import fakes, recorder, replay_source
    from xrtk.registry import Registry

    reg = Registry()
    reg.register(synthetic, name="xrtk:synthetic", distribution="xrtk", version="test")
    reg.register(fakes, name="xrtk:lerobot-fakes", distribution="xrtk", version="test")
    reg.register(recorder, name="xrtk:lerobot", distribution="xrtk", version="test")
    reg.register(replay_source, name="xrtk:lerobot-replay", distribution="xrtk", version="test")
    return reg


def pipeline_text(
    root: Path,
    episode_s: float = 1.0,
    cameras: int = 2,
    extra: str = "",
    joints: int = 14,
    task: str = "fold the towel",
    auto_start: bool = True,
    prefix: str = "",
) -> str:
    """The test pipeline (``prefix``: more top-level YAML, e.g. a safety section)."""
    cams = "".join(
        f"    - {{type: pattern, name: cam{i}, width: 64, height: 48, fps: 50}}\n" for i in range(cameras)
    )
    video = f"video:\n  sources:\n{cams}" if cameras else ""
    return (
        f"name: dataset-test\ntask: {task}\nrate_hz: 90\nxr: {{type: synthetic}}\n"
        f"robot: {{type: fake-arm, joints: {joints}}}\ncontrol: [{{type: follow}}]\n{video}"
        f"recorder: {{type: lerobot, root: '{root}', auto_start: {str(auto_start).lower()}, episode_s: {episode_s}, "
        f"keyboard: false{extra}}}\n{prefix}"
    )


def build(root: Path, **kw) -> Any:
    from xrtk.pipeline import build_pipeline, load_pipeline

    return build_pipeline(
        load_pipeline("dataset-test.yaml", registry=registry(), text=pipeline_text(root, **kw))
    )


def record_until(root: Path, episodes: int, frames: int = 10, **kw) -> dict:
    """Run the test pipeline until its recorder has begun ``episodes`` episodes and emitted ``frames`` frames
    of the last one (then it stops; the last episode is saved at exit). Independent of the machine's speed."""
    from xrtk.loop import ControlLoop

    def on_tick(loop: Any) -> None:
        rec = loop.p.recorder
        if rec.episodes_begun >= episodes and rec.episode_frames >= frames:
            loop.stop("enough recorded")

    summary = ControlLoop(build(root, **kw), on_tick=on_tick).run(WAIT_S, install_signals=False)
    assert summary["stop_reason"] == "enough recorded", summary["stop_reason"]
    return summary


def wait_for(cond: Callable[[], Any], what: str, timeout: float = WAIT_S) -> Any:
    """Poll ``cond`` until it is true (a condition, never a fixed delay)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        v = cond()
        if v:
            return v
        time.sleep(0.01)
    raise AssertionError(f"timed out after {timeout:g} s waiting for {what}")


class Feed:
    """Calls ``rec.add`` like a control loop would, on a simulated clock (no wall-clock time involved).

    Each tick's XR frame is the synthetic operator's, passed through ``frame_for(i, frame)``; its
    images are ``images_for(i)`` (a dict camera -> VideoFrame); its button events come from an
    operator gate, as in the loop. ``stamp`` is the next tick's time.
    A feed runs far faster than real time, so it waits while the recorder's queue or ring is half
    full: no frame is dropped however slow the machine (dropping is what a real loop does instead).
    """

    def __init__(self, rec: Any, rate_hz: float = 90.0, start_ns: int = 10**12, joints: int = 14):
        from xrtk.devices.synthetic import SyntheticOperator, SyntheticSettings
        from xrtk.operator import GateSettings, OperatorGate

        self.rec, self.period = rec, int(1e9 / rate_hz)
        self.gate = OperatorGate(GateSettings(), clock=lambda: self.stamp)
        self.stamp = start_ns
        self.op = SyntheticOperator(SyntheticSettings())
        self.names = tuple(f"joint_{i}" for i in range(joints))
        self.tick = 0

    def run(
        self,
        seconds: float,
        frame_for: Callable | None = None,
        images_for: Callable | None = None,
        rate_hz: float | None = None,
    ) -> None:
        from xrtk.interfaces import RecordSample
        from xrtk.types import RobotCommand, RobotState

        period = int(1e9 / rate_hz) if rate_hz else self.period
        n = len(self.names)
        for i in range(round(seconds * 1e9 / period)):
            frame = self.op.frame_at(self.tick / 90.0)
            frame.recv_ns = self.stamp
            frame.device_stamp_ns = 1_700_000_000 * 10**9 + self.stamp  # the headset's Unix ns
            if frame_for is not None:
                frame = frame_for(i, frame)
            q = np.full(n, self.tick * 0.001)
            images = images_for(i) if images_for is not None else {}
            ti = self.gate.step(frame)
            self._keep_up()
            self.rec.add(
                RecordSample(
                    self.stamp,
                    RobotState(self.names, q, np.zeros(n), self.stamp),
                    RobotCommand(self.names, q + 0.5),
                    frame,
                    images,
                    ti.pressed,
                    ti.released,
                )
            )
            self.stamp += period
            self.tick += 1

    def _keep_up(self) -> None:
        rec, half = self.rec, self.rec.s.queue_frames // 2
        wait_for(
            lambda: not rec.recording or (rec.pending_frames < half and rec.writer_backlog < half),
            "the recorder to catch up",
        )


def pattern_images(cameras: list[str], height: int = 48, width: int = 64) -> Callable[[int], dict]:
    """``images_for`` giving every camera a gradient shifted by one column per tick (never uniform; ticks differ)."""
    from xrtk.interfaces import VideoFrame

    y, x = np.mgrid[0:height, 0:width]
    base = np.stack([x * 255 // (width - 1), y * 255 // (height - 1), np.full_like(x, 128)], -1).astype(
        np.uint8
    )

    def images_for(i: int) -> dict:
        img = np.roll(base, i, axis=1)
        return {c: VideoFrame(img, 0, i) for c in cameras}

    return images_for


def tiny_writer(root: Path, joints: tuple[str, ...], packing: dict | None = None, codec: str = "h264") -> Any:
    """A DatasetWriter in-process: the given joints, XR features, one 32x16 camera at 50 FPS (``packing``: its
    bounds, lerobot's defaults if None)."""
    from xrtk.plugins.lerobot import features
    from xrtk.plugins.lerobot.writer import DatasetWriter

    f = {
        **features.robot_features(joints),
        **features.xr_features(False),
        "observation.images.cam": features.video_feature(16, 32, 50, codec, {}),
        **{k: dict(v) for k, v in features.DEFAULT_FEATURES.items()},
    }
    preset = {"h264": "ultrafast", "hevc": "ultrafast", "av1": "12"}[codec]
    config = {
        "root": str(root),
        "fps": 50,
        "features": f,
        "cameras": ["observation.images.cam"],
        "video": {"codec": codec, "crf": 23, "gop": 2, "preset": preset},
        "packing": packing,
    }
    return DatasetWriter(config)


def decoded_frames(path: Path, t_from: float = 0.0, t_to: float | None = None, fps: int = 50) -> list:
    """The decoded RGB frames of an MP4, or only those in [t_from, t_to) (one episode of a packed file)."""
    import av

    half = 0.5 / fps
    with av.open(str(path)) as c:
        return [
            f.to_ndarray(format="rgb24")
            for f in c.decode(video=0)
            if t_to is None or t_from - half <= float(f.pts * f.time_base) < t_to - half
        ]


def process_state(pid: int) -> str:
    """The process's state letter (R, S, T stopped, Z zombie ...); "" once it is gone."""
    try:
        with open(f"/proc/{pid}/stat") as fh:
            return fh.read().split(")")[-1].split()[0]
    except FileNotFoundError:
        return ""


def process_alive(pid: int) -> bool:
    return process_state(pid) not in ("", "Z")


def wait_gone(pids: list[int]) -> None:
    wait_for(lambda: not any(process_alive(p) for p in pids), f"processes {pids} to end")


def child_pids(parent: int) -> list[int]:
    """The processes whose parent is ``parent`` (a recording process's writer)."""
    out = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                stat = (d / "stat").read_text()
            except OSError:
                continue
            if int(stat.split(")")[-1].split()[1]) == parent:
                out.append(int(d.name))
    return out


def picture(episode: int, k: int) -> np.ndarray:
    """Frame k of an episode: a gradient moved by k, the episode in the blue channel (never flat)."""
    y, x = np.mgrid[0:16, 0:32]
    img = np.stack([(x * 8 + k * 5) % 256, y * 16, np.full_like(x, 20 * episode % 256)], -1)
    return img.astype(np.uint8)


def write_episode(w, episode: int, n: int, task: str = "pack") -> None:
    """Episode ``episode`` of ``n`` frames; its action's first value is episode + k / 100, the rest noise
    (so the data files grow as real ones do)."""
    rng = np.random.default_rng(episode)
    rowf, rowi = np.zeros(w.layout.nf), np.zeros(w.layout.ni, np.int64)
    w.start(task)
    for k in range(n):
        rowf[:] = rng.standard_normal(w.layout.nf)
        w.layout.fill(rowf, rowi, {"action": np.full(w.features["action"]["shape"][0], episode + k / 100)})
        rowi[:] = episode
        w.frame(k, 1, rowf, rowi, [picture(episode, k)])
    saved = w.end({"frames": n})
    assert saved.length == n, saved


def run_with_lerobot(script: str, *args: str) -> dict:
    """Run tests/SCRIPT ARGS with a Python that has lerobot and return the JSON of its last line.

    That Python is XRTK_LEROBOT_PYTHON, else this one if it has lerobot (lerobot pins av and torch
    versions apart from xrtk's, so it usually lives in its own environment); without, the test is
    skipped, or fails with XRTK_REQUIRE_LEROBOT=1 (as CI sets where it built that environment)."""
    import json
    import os
    import subprocess
    import sys

    import pytest

    python = os.environ.get("XRTK_LEROBOT_PYTHON")
    if not python:
        import importlib.util

        if importlib.util.find_spec("lerobot") is None:
            if os.environ.get("XRTK_REQUIRE_LEROBOT") == "1":
                pytest.fail("no lerobot to run the test with (XRTK_REQUIRE_LEROBOT=1)", pytrace=False)
            pytest.skip("lerobot is not installed (XRTK_LEROBOT_PYTHON names a Python that has it)")
        python = sys.executable
    here = Path(__file__).resolve().parent
    out = subprocess.run(
        [python, str(here / script), *args], capture_output=True, text=True, timeout=600, check=False
    )
    assert out.returncode == 0, out.stderr[-3000:]
    return json.loads(out.stdout.strip().splitlines()[-1])
