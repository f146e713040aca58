"""A short recorded run: the dataset validates, sits on the 1/fps grid, videos match the parquet rows."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))

from dataset_helpers import record_until


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    root = tmp_path_factory.mktemp("ds") / "demo"
    # XR data counts as lost only when absent (not when a loaded machine delays a tick by 0.1 s)
    summary = record_until(
        root, episodes=3, frames=12, episode_s=1.0, cameras=2, extra=", tracking_timeout_s: 60"
    )
    return root, summary


def test_recorded_run_validates(recorded):
    from xrtk.plugins.lerobot import check

    root, summary = recorded
    rep = check.validate(root)
    assert rep.ok, rep.errors
    assert rep.warnings == []
    info = json.loads((root / "meta/info.json").read_text())
    assert info["codebase_version"] == "v3.0"
    assert info["fps"] == 50
    # 1 s episodes at 50 fps, stopped 12 frames into the third: two full episodes and the partial one saved at exit
    assert info["total_episodes"] == 3
    assert summary["recorder"]["episodes_saved"] == 3
    ds = check.Dataset(root)
    assert [e.length for e in ds.episodes[:2]] == [50, 50]
    assert ds.episodes[2].length >= 12
    # packed as lerobot packs them: all three episodes in one file of each kind (far below the bounds)
    files = sorted(
        str(p.relative_to(root)) for p in root.rglob("*") if p.is_file() and p.name != ".xrtk.lock"
    )
    assert files == [
        "data/chunk-000/file-000.parquet",
        "meta/episodes/chunk-000/file-000.parquet",
        "meta/info.json",
        "meta/stats.json",
        "meta/tasks.parquet",
        "meta/xrtk.json",
        "videos/observation.images.cam0/chunk-000/file-000.mp4",
        "videos/observation.images.cam1/chunk-000/file-000.mp4",
    ]
    assert (info["chunks_size"], info["data_files_size_in_mb"], info["video_files_size_in_mb"]) == (
        1000,
        100,
        200,
    )


def test_features_state_action_and_xr(recorded):
    from xrtk.plugins.lerobot import check

    root, _ = recorded
    ds = check.Dataset(root)
    f = ds.features
    names = [f"joint_{i}" for i in range(14)]
    for key in ("observation.state", "action"):
        assert f[key] == {"dtype": "float32", "shape": [14], "names": names}
    assert f["observation.images.cam0"]["dtype"] == "video"
    assert f["observation.images.cam0"]["shape"] == [48, 64, 3]
    assert f["observation.images.cam0"]["info"]["video.codec"] == "h264"
    for key in (
        "xr.head.pose",
        "xr.left.pose",
        "xr.right.pose",
        "xr.right.inputs",
        "xr.left_hand.joints",
        "xr.right_hand.joints",
        "xr.status",
    ):
        assert key in f
    d = ds.read_episode(ds.episodes[0])
    assert d["observation.state"].dtype == np.float32 and d["observation.state"].shape == (50, 14)
    assert d["action"].shape == (50, 14)
    # the fake arm reaches each command at once: state at frame k+1 is the action at frame k give or take a tick
    assert np.abs(d["action"]).max() > 0.1
    # the XR stream is the synthetic operator's: right controller near (0.2, -0.35, -0.35), unit quaternions
    pose = d["xr.right.pose"]
    assert np.allclose(pose[:, :3].mean(0), [0.2, -0.35, -0.35], atol=0.1)
    assert np.allclose(np.linalg.norm(pose[:, 3:], axis=1), 1.0, atol=1e-5)
    assert d["xr.left_hand.joints"].shape == (50, 26 * 7)
    assert (d["xr.status"][:, :5] == 1).all()  # head, both controllers, both hands present


def test_timestamps_exactly_on_grid(recorded):
    from xrtk.plugins.lerobot import check

    root, _ = recorded
    ds = check.Dataset(root)
    for ep in ds.episodes:
        d = ds.read_episode(ep)
        k = np.arange(ep.length)
        assert np.array_equal(d["frame_index"], k)
        assert np.array_equal(d["timestamp"], (k / 50).astype(np.float32))
        assert np.array_equal(d["index"], ep.from_index + k)


def test_video_frame_counts_match_rows(recorded):
    from xrtk.plugins.lerobot import check

    root, _ = recorded
    ds = check.Dataset(root)
    start = 0
    for ep in ds.episodes:
        for key, (path, t0, t1) in ep.videos.items():
            assert t0 == pytest.approx(start / 50) and t1 == pytest.approx((start + ep.length) / 50)
            v = check.video_frames(path, t0, t1, 50)
            assert v["frames"] == ep.length, (key, ep.index)
            assert (v["height"], v["width"]) == (48, 64)
            assert abs(v["first"] - t0) < 1e-6 and abs(v["last"] - (t1 - 1 / 50)) < 1e-6
        start += ep.length
    whole = check.video_frames(ds.episodes[0].videos["observation.images.cam0"][0])
    assert whole["frames"] == start  # the packed file holds every episode's frames, nothing else


def test_stats_and_episode_metadata(recorded):
    from xrtk.plugins.lerobot import layout

    root, _ = recorded
    stats = json.loads((root / "meta/stats.json").read_text())
    assert stats["observation.state"]["count"] == [sum(e["length"] for e in layout.read_episodes(root))]
    assert np.array(stats["observation.images.cam0"]["mean"]).shape == (3, 1, 1)
    for q in ("q01", "q50", "q99"):
        assert len(stats["action"][q]) == 14
    rows = layout.read_episodes(root)
    assert [r["xrtk/dropped_frames"] for r in rows] == [0, 0, 0]
    assert all(r["xrtk/tracking_lost_frames"] == 0 for r in rows)
    assert rows[1]["dataset_from_index"] == 50 and rows[1]["tasks"] == ["fold the towel"]
    assert layout.read_tasks(root) == {"fold the towel": 0}


def test_validate_catches_a_broken_timestamp(recorded, tmp_path):
    import shutil

    import pyarrow as pa
    import pyarrow.parquet as pq

    from xrtk.plugins.lerobot import check

    root, _ = recorded
    copy = tmp_path / "copy"
    shutil.copytree(root, copy)
    p = copy / "data/chunk-000/file-000.parquet"
    t = pq.read_table(p)
    ts = t.column("timestamp").to_numpy().copy()
    ts[50 + 7] += 0.004  # episode 1's frame 7
    t = t.set_column(t.schema.get_field_index("timestamp"), "timestamp", pa.array(ts))
    pq.write_table(t, p)
    (copy / "videos/observation.images.cam1/chunk-000/file-000.mp4").unlink()
    rep = check.validate(copy)
    assert any("episode 1: timestamp of frame 7" in e for e in rep.errors), rep.errors
    assert any("episode 0: video" in e and "missing" in e for e in rep.errors), rep.errors
