"""xrtk packs a dataset exactly as lerobot 0.4.4 packs the same frames, and lerobot reads xrtk's packed files.

xrtk writes five episodes; tests/lerobot_pack.py records the same frames with lerobot's own
``LeRobotDataset.create`` / ``add_frame`` / ``save_episode`` and the same chunk settings, in an
environment with lerobot 0.4.4 (``XRTK_LEROBOT_PYTHON``, see docs/datasets.md; skipped without).
Compared: the files' paths, every parquet schema (data, episodes metadata, tasks), info.json
(bounds, path templates, features with the video info lerobot derives itself) and every episode's
offsets (data file, rows, video file, from/to timestamps, metadata file). Bounds are chosen so that
the decisions do not hang on the exact byte sizes of the two encoders: a tiny data bound (every
episode a new data file), a tiny video bound, and lerobot's defaults; two files per chunk folder.
Then lerobot's ``LeRobotDataset`` reads xrtk's packed dataset: every frame, and each episode's first
and last picture decoded at its timestamps out of the packed MP4.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))

from dataset_helpers import picture, run_with_lerobot, tiny_writer, write_episode

LENGTHS = [30, 12, 25, 8, 20]
CONFIGS = {
    "tiny data bound": {"chunks_size": 2, "data_files_size_in_mb": 0.0001, "video_files_size_in_mb": 1000},
    "tiny video bound": {"chunks_size": 2, "data_files_size_in_mb": 1000, "video_files_size_in_mb": 0.0001},
    "lerobot's defaults": {},
}


def _xrtk_dataset(root: Path, bounds: dict) -> None:
    w = tiny_writer(root, ("a", "b"), bounds or None)
    for e, n in enumerate(LENGTHS):
        write_episode(w, e, n)


@pytest.mark.parametrize("config", list(CONFIGS))
def test_the_layout_is_lerobots(tmp_path, config):
    import lerobot_pack

    bounds = CONFIGS[config]
    ours = tmp_path / "xrtk"
    _xrtk_dataset(ours, bounds)
    theirs = run_with_lerobot("lerobot_pack.py", str(ours), str(tmp_path / "lerobot"), json.dumps(bounds))
    mine = lerobot_pack.describe(ours)
    # lerobot 0.4.4 buffers episode rows and starts a new episodes-metadata file only when it flushes them
    # (every 10 episodes), xrtk checks the bound at each episode: with the tiny data bound (which the
    # metadata files share) the metadata files differ; everything else is the same
    meta_too = config != "tiny data bound"
    assert len({(r["data/chunk_index"], r["data/file_index"]) for r in mine["episodes"]}) == (
        len(LENGTHS) if config == "tiny data bound" else 1
    )

    def files(d):
        return [f for f in d["files"] if meta_too or not f.startswith("meta/episodes/")]

    assert [f for f in files(mine) if f != "meta/xrtk.json"] == files(theirs)  # xrtk.json: xrtk's own
    for f, schema in theirs["schemas"].items():
        if not meta_too and f.startswith("meta/episodes/"):
            continue
        ours_schema = mine["schemas"][f]
        extra = ours_schema[len(schema) :]
        assert ours_schema[: len(schema)] == schema, f  # the same columns, types and order
        assert all(name.startswith("xrtk/") for name, _ in extra), (f, extra)  # then xrtk's counters
    assert mine["info"] == theirs["info"]
    assert len(mine["episodes"]) == len(theirs["episodes"]) == len(LENGTHS)
    for a, b in zip(mine["episodes"], theirs["episodes"]):
        for key, value in b.items():
            if key.startswith("meta/episodes/") and not meta_too:
                continue
            if isinstance(value, float):
                assert a[key] == pytest.approx(value, abs=1e-9), (b["episode_index"], key)
            else:
                assert a[key] == value, (b["episode_index"], key)


@pytest.mark.parametrize("config", ["tiny data bound", "tiny video bound"])
def test_lerobot_reads_xrtks_packed_files(tmp_path, config):
    """Every frame through LeRobotDataset; each episode's ends: its rows, and its pictures at its timestamps."""
    root = tmp_path / "xrtk"
    _xrtk_dataset(root, CONFIGS[config])
    r = run_with_lerobot("lerobot_readback.py", str(root))
    assert r["episodes"] == len(LENGTHS) and r["frames"] == sum(LENGTHS)
    start = 0
    for e, n in enumerate(LENGTHS):
        first, last = r["episode_ends"][str(e)]
        assert (first["index"], first["frame_index"], last["index"], last["frame_index"]) == (
            start,
            0,
            start + n - 1,
            n - 1,
        )
        assert first["action"][0] == pytest.approx(e) and last["action"][0] == pytest.approx(
            e + (n - 1) / 100
        )
        for item, k in ((first, 0), (last, n - 1)):
            img = np.asarray(item["images"]["observation.images.cam"]).transpose(1, 2, 0) * 255
            dist = [np.abs(img - picture(other, k)).mean() for other in range(len(LENGTHS))]
            assert int(np.argmin(dist)) == e, (e, k, dist)  # this episode's picture, not a neighbour's
        start += n
