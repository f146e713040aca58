"""Helpers for the dataset tests: a registry with the fakes, the recorder, and a short recorded run."""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))


def registry():
    import dataset_fakes
    from xrtk.devices import synthetic
    from xrtk.plugins.lerobot import recorder, replay_source
    from xrtk.registry import Registry

    reg = Registry()
    reg.register(synthetic, name="xrtk:synthetic", distribution="xrtk", version="test")
    reg.register(dataset_fakes, name="tests:dataset_fakes", distribution="tests", version="0")
    reg.register(recorder, name="xrtk:lerobot", distribution="xrtk", version="test")
    reg.register(replay_source, name="xrtk:lerobot-replay", distribution="xrtk", version="test")
    return reg


def pipeline_text(root: Path, episode_s: float = 1.0, cameras: int = 2, extra: str = "", joints: int = 14,
                  task: str = "fold the towel") -> str:
    cams = "".join(f"    - {{type: pattern, name: cam{i}, width: 64, height: 48, fps: 50}}\n" for i in range(cameras))
    video = f"video:\n  sources:\n{cams}" if cameras else ""
    return (f"name: dataset-test\ntask: {task}\nrate_hz: 90\nxr: {{type: synthetic}}\n"
            f"robot: {{type: fake-arm, joints: {joints}}}\ncontrol: [{{type: follow}}]\n{video}"
            f"recorder: {{type: lerobot, root: '{root}', auto_start: true, episode_s: {episode_s}, keyboard: false"
            f"{extra}}}\n")


def record_run(root: Path, duration: float, **kw) -> dict:
    from xrtk.loop import ControlLoop
    from xrtk.pipeline import build_pipeline, load_pipeline

    spec = load_pipeline("dataset-test.yaml", registry=registry(), text=pipeline_text(root, **kw))
    return ControlLoop(build_pipeline(spec)).run(duration, install_signals=False)
