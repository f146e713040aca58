"""A dataset recorded by `xrtk run` of the shipped record pipeline validates; replay drives a robot with it."""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import pytest
from dataset_helpers import Feed, build, record_until, registry


def test_xrtk_run_record_pipeline_validates(tmp_path, capsys):
    from xrtk.cli import main
    from xrtk.plugins.lerobot import check

    root = tmp_path / "rec"
    rc = main(
        [
            "run",
            "record",
            "--duration",
            "2.5",
            "--quiet",
            "--set",
            f"recorder.root={root}",
            "--set",
            "recorder.episode_s=1.0",
        ]
    )
    assert rc == 0
    rep = check.validate(root)
    assert rep.ok, rep.errors
    ds = check.Dataset(root)
    # 2.5 s of 1 s episodes: a full first one whenever the camera's first picture came within 1.5 s
    assert ds.episodes[0].length == 50
    assert ds.video_keys == ["observation.images.head"]
    assert ds.features["observation.images.head"]["shape"] == [240, 424, 3]
    assert ds.info["robot_type"] == "dual_ur5e"
    names = ds.features["action"]["names"]
    assert "left_shoulder_pan_joint" in names and "right_gripper" in names
    d = ds.read_episode(ds.episodes[0])
    # the IK moved the arms during the episode
    assert (d["action"].max(0) - d["action"].min(0)).max() > 0.01
    assert ds.episodes[0].tasks == ["move both grippers through the workspace"]


def test_dataset_replay_drives_the_robot(tmp_path, capsys):
    from xrtk.plugins.lerobot.commands import cmd_replay

    root = tmp_path / "ds"
    record_until(root, episodes=1, frames=30, episode_s=0, cameras=0)
    pipe = tmp_path / "arm.yaml"
    pipe.write_text("xr: {type: synthetic}\nrobot: {type: fake-arm, joints: 14}\n")

    class Args:
        path = str(root)
        pipeline = str(pipe)
        episode = 0
        speed = 1.0
        overrides = ()

    Args.registry = registry()
    assert cmd_replay(Args) == 0
    out = capsys.readouterr().out
    assert "replayed episode 0" in out and "on fake_arm (fake-arm)" in out
    # the fake arm reaches each target at once: it reproduces the recorded state almost exactly
    err = float(out.split("mean |error| ")[1].split(",")[0])
    assert err < 0.05


def test_a_replay_that_delivers_nothing_is_an_error_not_a_wait(tmp_path):
    """lerobot-replay is not a person who may still put a headset on (live = False): an episode without
    XR data fails the start instead of the robot holding, waiting for frames that never come."""
    from xrtk.errors import DeviceError
    from xrtk.loop import ControlLoop
    from xrtk.pipeline import build_pipeline, load_pipeline
    from xrtk.plugins.lerobot.replay_source import DatasetReplaySource

    assert DatasetReplaySource.live is False
    root = tmp_path / "ds"
    rec = build(root, episode_s=0, cameras=0, auto_start=False).recorder
    rec.connect()
    try:
        rec.start_episode()
        Feed(rec).run(0.5, lambda i, frame: None)  # the headset never tracked
        rec.end_episode()
    finally:
        rec.close()
    assert rec.totals["episodes_saved"] == 1
    text = (
        f"xr: {{type: lerobot-replay, root: '{root}'}}\nrobot: {{type: fake-arm, joints: 14}}\n"
        "loop: {start_timeout_s: 0.3}\n"
    )
    pipe = build_pipeline(load_pipeline("replay.yaml", registry=registry(), text=text))
    with pytest.raises(
        DeviceError, match=r"the lerobot-replay XR source delivered no fresh frame within 0.3 s"
    ):
        ControlLoop(pipe).run(2.0, install_signals=False)
