"""v2.1 export in the layout openpi's lerobot reads; the CLI; re-targeting; LeRobotDataset read-back."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))

from dataset_helpers import pipeline_text, record_until, registry, run_with_lerobot


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    root = tmp_path_factory.mktemp("session") / "ds"
    record_until(root, episodes=2, frames=20, episode_s=0.8, cameras=2)
    return root


def test_export_v21_layout_for_openpi(session, tmp_path):
    import pyarrow.parquet as pq

    from xrtk.plugins.lerobot import check
    from xrtk.plugins.lerobot.export import export_v21

    out = tmp_path / "v21"
    r = export_v21(session, out)
    src = check.Dataset(session)
    n = len(src.episodes)
    assert r["episodes"] == n >= 2
    info = json.loads((out / "meta/info.json").read_text())
    assert info["codebase_version"] == "v2.1"
    assert info["data_path"] == "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet"
    assert (
        info["video_path"] == "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4"
    )
    assert info["total_episodes"] == n and info["total_frames"] == src.total_frames
    assert info["total_videos"] == 2 * n and info["total_chunks"] == 1 and info["chunks_size"] == 1000
    assert info["splits"] == {"train": f"0:{n}"}
    assert info["features"]["observation.state"]["names"] == [f"joint_{i}" for i in range(14)]
    episodes = [json.loads(x) for x in (out / "meta/episodes.jsonl").read_text().splitlines()]
    assert episodes[0] == {"episode_index": 0, "tasks": ["fold the towel"], "length": src.episodes[0].length}
    tasks = [json.loads(x) for x in (out / "meta/tasks.jsonl").read_text().splitlines()]
    assert tasks == [{"task_index": 0, "task": "fold the towel"}]
    stats = [json.loads(x) for x in (out / "meta/episodes_stats.jsonl").read_text().splitlines()]
    assert stats[1]["episode_index"] == 1
    assert set(stats[1]["stats"]["action"]) == {"min", "max", "mean", "std", "count"}
    assert np.array(stats[1]["stats"]["observation.images.cam1"]["mean"]).shape == (3, 1, 1)
    for ep in src.episodes:
        data = out / f"data/chunk-000/episode_{ep.index:06d}.parquet"
        t = pq.read_table(data)
        assert t.num_rows == ep.length
        assert t.column("episode_index").to_pylist() == [ep.index] * ep.length
        assert t.column("index").to_pylist()[0] == ep.from_index
        for cam in ("cam0", "cam1"):
            v = check.video_frames(
                out / f"videos/chunk-000/observation.images.{cam}/episode_{ep.index:06d}.mp4"
            )
            assert v["frames"] == ep.length
    rep = check.validate(out)
    assert rep.ok, rep.errors


def test_cli_info_validate_export(session, tmp_path, capsys):
    from xrtk.cli import main

    assert main(["dataset", "info", str(session)]) == 0
    out = capsys.readouterr().out
    assert "LeRobotDataset v3.0" in out and "observation.images.cam0" in out and "fold the towel" in out
    assert main(["dataset", "validate", str(session)]) == 0
    assert ": ok (" in capsys.readouterr().out
    assert (
        main(["dataset", "export", str(session), "--format", "lerobot-v2.1", "-o", str(tmp_path / "x")]) == 0
    )
    assert "as LeRobotDataset v2.1" in capsys.readouterr().out
    missing = tmp_path / "nothing"
    assert main(["dataset", "validate", str(missing)]) == 1
    assert f"no dataset at {missing} (folder does not exist)" in capsys.readouterr().out
    assert main(["dataset", "info", str(missing)]) == 2
    assert capsys.readouterr().err == f"xrtk: error: no dataset at {missing} (folder does not exist)\n"
    (tmp_path / "empty").mkdir()
    assert main(["dataset", "validate", str(tmp_path / "empty")]) == 1
    out = capsys.readouterr().out
    assert f"no dataset at {tmp_path / 'empty'} (no meta/info.json)" in out


def test_retarget_through_another_robot(session, tmp_path):
    from xrtk.plugins.lerobot import check
    from xrtk.plugins.lerobot.commands import retarget

    other = tmp_path / "other.yaml"
    other.write_text(pipeline_text(tmp_path / "unused", cameras=1, joints=6).split("recorder:")[0])
    out = tmp_path / "retargeted"
    res = retarget(str(session), str(other), str(out), registry(), episodes=[0], quiet=True)
    assert res[0]["saved"] == 1
    rep = check.validate(out)
    assert rep.ok, rep.errors
    src, dst = check.Dataset(session), check.Dataset(out)
    assert dst.features["action"]["shape"] == [6]
    assert dst.video_keys == ["observation.images.cam0"]
    assert dst.episodes[0].tasks == ["fold the towel"]
    # the replayed operator is the recorded one: every new frame is a recorded frame (found by the headset's
    # timestamp), in order, from the first to the last, with the same right-controller pose
    a = src.read_episode(src.episodes[0])
    b = dst.read_episode(dst.episodes[0])
    src_stamps = [int(x) for x in a["xr.time"][:, 0]]  # a repeated grid point repeats its stamp
    pose_at = {}
    for stamp, pose in zip(src_stamps, a["xr.right.pose"]):
        pose_at.setdefault(stamp, pose)
    stamps = [int(x) for x in b["xr.time"][:, 0]]
    assert all(x in pose_at for x in stamps) and stamps == sorted(stamps)
    assert stamps[0] in src_stamps[:2] and stamps[-1] in src_stamps[-3:]
    for stamp, pose in zip(stamps, b["xr.right.pose"]):
        assert np.array_equal(pose, pose_at[stamp])
    # and the new robot followed it
    act = dst.read_episode(dst.episodes[0])["action"]
    assert np.abs(np.diff(act, axis=0)).max() > 0


def test_a_replayed_frame_is_the_recorded_one_and_read_only():
    """unpack_xr (the replay's frames) inverts pack_xr and builds through xrtk.xrframe: read-only arrays."""
    from xrtk.devices.synthetic import SyntheticOperator, SyntheticSettings
    from xrtk.plugins.lerobot import features

    f = SyntheticOperator(SyntheticSettings()).frame_at(0.4)
    assert f.left_hand is not None and f.body is not None and f.right is not None
    row = features.pack_xr(f, f.recv_ns, True)
    back = features.unpack_xr(row, recv_ns=5, source="lerobot-replay")
    again = features.pack_xr(back, 5, True)
    assert set(again) == set(row)
    for key in row:
        assert np.array_equal(again[key], row[key]), key
    arrays = [
        back.head.pose.position,
        back.right.pose.quaternion,
        back.right.axis,
        back.left_hand.poses,
        back.left_hand.flags,
        back.left_hand.radii,
        back.body.poses,
    ]
    assert not any(a.flags.writeable for a in arrays)
    assert (back.recv_ns, back.source, back.seq) == (5, "lerobot-replay", f.seq)
    assert features.unpack_xr(features.pack_xr(None, 0)) is None  # no XR data stored: no frame


def test_lerobot_reads_the_dataset(session):
    """LeRobotDataset (the lerobot library) opens the recorded dataset: every frame, shapes, task, timestamps.

    Runs where lerobot is importable, or with XRTK_LEROBOT_PYTHON=/path/to/python of an environment
    that has it (lerobot pins av and torch versions xrtk cannot share); skipped otherwise. See docs/datasets.md.
    """
    from xrtk.plugins.lerobot import check

    r = run_with_lerobot("lerobot_readback.py", str(session))
    src = check.Dataset(session)
    assert r["episodes"] == len(src.episodes) and r["frames"] == src.total_frames and r["fps"] == 50
    assert r["state_shape"] == [14] and r["action_shape"] == [14]
    assert r["image_shapes"] == {
        "observation.images.cam0": [3, 48, 64],
        "observation.images.cam1": [3, 48, 64],
    }
    assert r["task"] == "fold the towel" and r["tasks"] == ["fold the towel"]
    assert abs(r["timestamp_3"] - 3 / 50) < 1e-4
    assert r["last"] == [len(src.episodes) - 1, src.episodes[-1].length - 1]
    assert r["action_chunk"] == [10, 14]
