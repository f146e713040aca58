"""No frame is written that no camera produced: episodes begin once every camera delivered; validate flags blank starts.

Fault 6: when the camera sizes were known up front (declared by the source, or from an existing
dataset's info.json) episode 0 began before the cameras delivered and the writer encoded black
frames for the grid points before the first picture (8-11 at 50 fps in every run, and on append).
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))

from dataset_helpers import Feed, build, decoded_frames, pattern_images, tiny_writer

CAMS = ["cam0", "cam1"]


def _late_cameras(first: dict[str, int]):
    """images_for: camera c delivers from tick ``first[c]`` on (the pattern shifted by the tick)."""
    pictures = pattern_images(CAMS)

    def images_for(i: int) -> dict:
        return {c: v for c, v in pictures(i).items() if i >= first.get(c, 0)}

    return images_for


def _record(root: Path, first: dict[str, int], seconds: float = 1.0, **kw) -> object:
    """Record one episode; the pattern cameras declare their size, and an existing dataset's info.json has it."""
    rec = build(root, episode_s=0, cameras=2, auto_start=False, **kw).recorder
    rec.connect()
    try:
        rec.start_episode()
        Feed(rec).run(seconds, images_for=_late_cameras(first))
        rec.end_episode()
    finally:
        rec.close()
    return rec


def _check_first_pictures(root: Path, episode: int, first_tick: int) -> None:
    """Frame 0 of each camera's video is the picture the camera delivered at ``first_tick``, nothing darker."""
    from xrtk.plugins.lerobot import check

    ds = check.Dataset(root)
    ep = ds.episodes[episode]
    want = pattern_images(CAMS)(first_tick)["cam0"].image.astype(np.int16)
    for key, window in ep.videos.items():
        frames = decoded_frames(*window)
        assert len(frames) == ep.length
        assert np.abs(frames[0].astype(np.int16) - want).mean() < 3, (
            f"{key}: frame 0 is not the first picture"
        )
        assert min(int(f.max()) - int(f.min()) for f in frames) > 100, f"{key}: a blank frame"
    rep = check.validate(root)
    assert rep.ok and not rep.warnings, (rep.errors, rep.warnings)


def test_the_first_episode_begins_when_every_camera_has_delivered(tmp_path):
    root = tmp_path / "ds"
    _record(root, {"cam0": 9, "cam1": 14})  # 90 Hz ticks: cam1 delivers 155 ms after the start request
    _check_first_pictures(root, 0, first_tick=14)
    from xrtk.plugins.lerobot import layout

    row = layout.read_episodes(root)[0]
    # the episode spans ticks 14..89 of the second: 76 ticks at 90 Hz onto the 50 fps grid
    assert row["length"] == (89 - 14) * 50 // 90 + 1
    assert row["xrtk/missing_camera_frames"] == 0


def test_appending_also_waits_for_every_camera(tmp_path):
    root = tmp_path / "ds"
    _record(root, {})
    _record(root, {"cam0": 20, "cam1": 5})  # sizes now come from info.json
    _check_first_pictures(root, 1, first_tick=20)


def test_a_camera_that_never_delivers_is_a_clear_error(tmp_path):
    from xrtk.plugins.lerobot import layout

    root = tmp_path / "ds"
    rec = build(root, episode_s=0, cameras=2, auto_start=False, extra=", camera_timeout_s: 0.5").recorder
    rec.connect()
    try:
        rec.start_episode()
        feed = Feed(rec)
        feed.run(0.4, images_for=_late_cameras({"cam1": 10**9}))
        assert rec.recording  # still waiting
        feed.run(0.2, images_for=_late_cameras({"cam1": 10**9}))
        assert not rec.recording
    finally:
        rec.close()
    assert rec.health()["error"] == "no episode started: camera cam1 delivered no picture within 0.5 s"
    assert layout.read_episodes(root) == []


def test_missing_camera_frames_counts_grid_points(tmp_path):
    """A 25 Hz loop fills two grid points per tick; a camera absent for 5 ticks misses 10 grid points."""
    from xrtk.plugins.lerobot import check

    root = tmp_path / "ds"
    pictures = pattern_images(CAMS)

    def images_for(i: int) -> dict:
        return {c: v for c, v in pictures(i).items() if not (c == "cam1" and 10 <= i < 15)}

    rec = build(root, episode_s=0, cameras=2, auto_start=False).recorder
    rec.connect()
    try:
        rec.start_episode()
        Feed(rec, rate_hz=25.0).run(1.0, images_for=images_for)
        rec.end_episode()
    finally:
        rec.close()
    from xrtk.plugins.lerobot import layout

    row = layout.read_episodes(root)[0]
    assert row["xrtk/missing_camera_frames"] == 10 and row["xrtk/repeated_frames"] == 24
    # tick i >= 1 fills grid points 2i-1 and 2i: the gap repeats cam1's picture of tick 9 (grid points 17..18)
    # over grid points 19..28
    ds = check.Dataset(root)
    frames = decoded_frames(*ds.episodes[0].videos["observation.images.cam1"])
    for j in range(19, 29):
        assert np.abs(frames[j].astype(np.int16) - frames[18]).mean() < 3, j
    assert np.abs(frames[29].astype(np.int16) - frames[18]).mean() > 10


def test_the_writer_never_encodes_a_frame_no_camera_produced(tmp_path):
    """Grid points before a camera's first picture (its images were dropped) get that first picture."""
    from xrtk.plugins.lerobot import check

    w = tiny_writer(tmp_path, ("a",))
    y, x = np.mgrid[0:16, 0:32]
    pics = [np.stack([x * 4 + 15 * k, y * 8, np.full_like(x, 100)], -1).astype(np.uint8) for k in range(8)]
    rowf, rowi = np.zeros(w.layout.nf), np.zeros(w.layout.ni, np.int64)
    w.start("t")
    w.frame(1, 2, rowf, rowi, [None])  # frame 0 never arrived, frames 1-2 without their picture
    for k in range(3, 8):
        w.frame(k, 1, rowf, rowi, [pics[k]])
    assert w.end({"frames": 8}).length == 8
    frames = decoded_frames(*check.Dataset(tmp_path).episodes[0].videos["observation.images.cam"])
    assert len(frames) == 8
    for j in range(8):  # each decoded frame is nearest to the picture it must show
        dist = [np.abs(frames[j].astype(np.int16) - p).mean() for p in pics]
        assert int(np.argmin(dist)) == max(3, j), (j, dist)
    w.start("t")
    w.frame(0, 6, rowf, rowi, [None])  # no picture at all in this episode
    r = w.end({"frames": 6})
    assert r.reason == "no picture of observation.images.cam reached the writer"


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    root = tmp_path_factory.mktemp("blank") / "ds"
    _record(root, {}, seconds=0.5)
    _record(root, {}, seconds=0.5)
    return root


def _replace_video(root: Path, episode: int, key: str, first: list[np.ndarray]) -> None:
    """Re-encode one episode's video with ``first`` in place of its first frames; the packed file is rebuilt
    as the writer builds it (each episode encoded on its own, the MP4s concatenated)."""
    from xrtk.plugins.lerobot import check, packing
    from xrtk.plugins.lerobot.writer import VideoEncoder

    episodes = check.Dataset(root).episodes
    path = episodes[episode].videos[key][0]
    parts = []
    for ep in episodes:
        if ep.videos[key][0] != path:
            continue
        frames = decoded_frames(*ep.videos[key])
        if ep.index == episode:
            frames[: len(first)] = first
        part = root / f"part-{ep.index}.mp4"
        enc = VideoEncoder(part, frames[0].shape[0], frames[0].shape[1], 50, "h264", 23, 2, "ultrafast")
        for fr in frames:
            enc.add(fr)
        enc.close()
        parts.append(part)
    packing.concat_videos(parts, path)
    for part in parts:
        part.unlink()


def test_validate_flags_blank_frames_at_an_episode_start(recorded, tmp_path):
    import shutil

    from xrtk.plugins.lerobot import check

    root = tmp_path / "copy"
    shutil.copytree(recorded, root)
    _replace_video(root, 1, "observation.images.cam1", [np.zeros((48, 64, 3), np.uint8)] * 9)
    rep = check.validate(root)
    assert rep.errors == [
        (
            "episode 1: video observation.images.cam1 starts with 9 blank frames (one flat colour, "
            "then pictures): frames written before the camera delivered a picture"
        )
    ]


def test_validate_warns_of_identical_frames_at_an_episode_start(recorded, tmp_path):
    import shutil

    from xrtk.plugins.lerobot import check

    root = tmp_path / "copy"
    shutil.copytree(recorded, root)
    frame0 = decoded_frames(*check.Dataset(root).episodes[0].videos["observation.images.cam0"])[0]
    _replace_video(root, 0, "observation.images.cam0", [frame0] * 7)
    rep = check.validate(root)
    assert rep.ok, rep.errors
    assert rep.warnings == [
        (
            "episode 0: video observation.images.cam0: the first 7 frames are the same picture "
            "(a camera that had not started, or froze?)"
        )
    ]
