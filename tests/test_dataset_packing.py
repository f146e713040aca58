"""Episodes packed as lerobot 0.4.4 packs them: size-bounded data, video and metadata files, chunked.

Small bounds force several files and chunk folders. Each placement is checked against lerobot
0.4.4's rules (lerobot/datasets/lerobot_dataset.py) written out here from the file sizes at the
moment of the decision; every episode's rows and frames are then found through its offsets.
tests/test_dataset_lerobot_layout.py compares the result with what lerobot itself writes.
"""

from __future__ import annotations

import itertools
import json
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))

from dataset_helpers import decoded_frames, picture, tiny_writer, write_episode

MB = 1024**2
KEY = "observation.images.cam"
LENGTHS = [30, 12, 25, 40, 8, 33, 20, 15, 27, 10, 36]


def expected_placements(
    sizes: dict[Path, int], root: Path, rows: list[dict], n: int, staged_mb: float, b: dict
) -> dict:
    """lerobot 0.4.4's decisions for the next episode of ``n`` frames (its video ``staged_mb`` MiB), from the
    file ``sizes`` before it was written."""

    def _size(p: Path) -> float:
        return sizes.get(p, 0) / MB

    def nxt(c, f):
        return (c + 1, 0) if f == b["chunks_size"] - 1 else (c, f + 1)

    if not rows:
        return {"data": (0, 0), "video": (0, 0), "meta": (0, 0), "from_timestamp": 0.0}
    last = rows[-1]
    d = (last["data/chunk_index"], last["data/file_index"])
    in_file = [r for r in rows if (r["data/chunk_index"], r["data/file_index"]) == d]
    size = _size(root / f"data/chunk-{d[0]:03d}/file-{d[1]:03d}.parquet")
    frames = sum(r["length"] for r in in_file)
    data = nxt(*d) if size + size / frames * n >= b["data_files_size_in_mb"] else d
    v = (last[f"videos/{KEY}/chunk_index"], last[f"videos/{KEY}/file_index"])
    vsize = _size(root / f"videos/{KEY}/chunk-{v[0]:03d}/file-{v[1]:03d}.mp4")
    roll = vsize + staged_mb >= b["video_files_size_in_mb"]
    m = (last["meta/episodes/chunk_index"], last["meta/episodes/file_index"])
    in_meta = [r for r in rows if (r["meta/episodes/chunk_index"], r["meta/episodes/file_index"]) == m]
    msize = _size(root / f"meta/episodes/chunk-{m[0]:03d}/file-{m[1]:03d}.parquet")
    meta = nxt(*m) if msize + msize / len(in_meta) >= b["data_files_size_in_mb"] else m
    return {
        "data": data,
        "video": nxt(*v) if roll else v,
        "meta": meta,
        "from_timestamp": 0.0 if roll else last[f"videos/{KEY}/to_timestamp"],
    }


#: data ~70 kB and video ~3 kB an episode: 2-4 episodes a file; an episodes-metadata file (~110 kB for one
#: row: ~600 stats columns) reaches 0.2 MiB with its second row, so each row starts a new one
BOUNDS = {"chunks_size": 2, "data_files_size_in_mb": 0.2, "video_files_size_in_mb": 0.012}


@pytest.fixture(scope="module")
def packed(tmp_path_factory):
    """11 episodes with small bounds, each placement compared with lerobot's rule as it is made."""
    from xrtk.plugins.lerobot import layout, packing

    root = tmp_path_factory.mktemp("packed") / "ds"
    staged: list[float] = []
    place_video = packing.place_video

    def spy(root_, key, episodes, path, bounds):
        staged.append(path.stat().st_size / MB)
        return place_video(root_, key, episodes, path, bounds)

    packing.place_video = spy
    decisions = []
    try:
        w = tiny_writer(root, ("a", "b"), BOUNDS)
        for e, n in enumerate(LENGTHS):
            rows = layout.read_episodes(root)
            sizes = {p: p.stat().st_size for p in root.rglob("*") if p.is_file()}
            write_episode(w, e, n)
            want = expected_placements(sizes, root, rows, n, staged[-1], BOUNDS)
            decisions.append((want, layout.read_episodes(root)[-1]))
    finally:
        packing.place_video = place_video
    return root, decisions


def test_each_placement_follows_lerobots_rules(packed):
    _, decisions = packed
    for i, (want, row) in enumerate(decisions):
        got = {
            "data": (row["data/chunk_index"], row["data/file_index"]),
            "video": (row[f"videos/{KEY}/chunk_index"], row[f"videos/{KEY}/file_index"]),
            "meta": (row["meta/episodes/chunk_index"], row["meta/episodes/file_index"]),
            "from_timestamp": row[f"videos/{KEY}/from_timestamp"],
        }
        assert {k: v for k, v in got.items() if k != "from_timestamp"} == {
            k: v for k, v in want.items() if k != "from_timestamp"
        }, (i, got, want)
        assert got["from_timestamp"] == pytest.approx(want["from_timestamp"]), i
        assert row[f"videos/{KEY}/to_timestamp"] == pytest.approx(got["from_timestamp"] + row["length"] / 50)


def test_several_files_and_chunks_each_holding_whole_episodes(packed):
    import pyarrow.parquet as pq

    from xrtk.plugins.lerobot import check, layout

    root, _ = packed
    rows = layout.read_episodes(root)
    assert [r["episode_index"] for r in rows] == list(range(len(LENGTHS)))
    for kind, c, f in (
        ("data", "data/chunk_index", "data/file_index"),
        ("video", f"videos/{KEY}/chunk_index", f"videos/{KEY}/file_index"),
        ("meta", "meta/episodes/chunk_index", "meta/episodes/file_index"),
    ):
        locs = [(r[c], r[f]) for r in rows]
        assert locs == sorted(locs), kind  # episodes fill the files in order
        assert len(set(locs)) >= 3 and max(ch for ch, _ in locs) >= 1, (kind, locs)  # files and chunks
        if kind != "meta":
            assert any(locs.count(x) > 1 for x in locs), (kind, locs)  # files holding several episodes
        assert all(fi < BOUNDS["chunks_size"] for _, fi in locs)
    assert rows[0]["dataset_from_index"] == 0
    for a, b in itertools.pairwise(rows):
        assert b["dataset_from_index"] == a["dataset_to_index"] == a["dataset_from_index"] + a["length"]
    ds = check.Dataset(root)
    for ep in ds.episodes:
        t = pq.read_table(ep.data)
        held = sorted(set(t.column("episode_index").to_pylist()))
        assert held == [e.index for e in ds.episodes if e.data == ep.data]  # only whole episodes
        d = ds.read_episode(ep)
        assert np.array_equal(d["frame_index"], np.arange(ep.length))
        assert np.allclose(d["action"][:, 0], ep.index + np.arange(ep.length) / 100, atol=1e-5)
        path, t0, t1 = ep.videos[KEY]
        frames = decoded_frames(path, t0, t1)
        assert len(frames) == ep.length
        for k in (0, ep.length - 1):  # the episode's own pictures, found by its offsets
            dist = [np.abs(frames[k].astype(int) - picture(e, k)).mean() for e in range(len(LENGTHS))]
            assert int(np.argmin(dist)) == ep.index, (ep.index, k, dist)
    for path in {e.videos[KEY][0] for e in ds.episodes}:
        assert len(decoded_frames(path)) == sum(e.length for e in ds.episodes if e.videos[KEY][0] == path)
    info = json.loads((root / "meta/info.json").read_text())
    assert {k: info[k] for k in BOUNDS} == BOUNDS
    assert info["data_path"] == "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
    assert info["video_path"] == "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
    rep = check.validate(root)
    assert rep.ok and not rep.warnings, (rep.errors, rep.warnings)


def test_each_data_file_has_one_row_group_per_episode(packed):
    """As lerobot's ParquetWriter writes them; an episode's read touches only its own row group."""
    import pyarrow.parquet as pq

    from xrtk.plugins.lerobot import layout

    root, _ = packed
    rows = layout.read_episodes(root)
    for path in sorted((root / "data").rglob("*.parquet")):
        loc = layout.chunk_file_of(path)
        lengths = [r["length"] for r in rows if (r["data/chunk_index"], r["data/file_index"]) == loc]
        meta = pq.ParquetFile(path).metadata
        assert [meta.row_group(i).num_rows for i in range(meta.num_row_groups)] == lengths


def test_export_v21_cuts_packed_files_without_reencoding(packed, tmp_path):
    import pyarrow.parquet as pq

    from xrtk.plugins.lerobot import check
    from xrtk.plugins.lerobot.export import export_v21

    root, _ = packed
    out = tmp_path / "v21"
    export_v21(root, out)
    rep = check.validate(out)
    assert rep.ok and not rep.warnings, (rep.errors, rep.warnings)
    src = check.Dataset(root)
    for ep in src.episodes:
        t = pq.read_table(out / f"data/chunk-000/episode_{ep.index:06d}.parquet")
        assert t.column("episode_index").to_pylist() == [ep.index] * ep.length
        v21 = decoded_frames(out / f"videos/chunk-000/{KEY}/episode_{ep.index:06d}.mp4")
        packed_frames = decoded_frames(*ep.videos[KEY])
        assert len(v21) == ep.length
        assert all(np.array_equal(a, b) for a, b in zip(v21, packed_frames))  # remuxed: the same pictures


def test_a_new_session_appends_to_the_last_files_while_under_the_bounds(tmp_path):
    from xrtk.plugins.lerobot import check, layout

    root = tmp_path / "ds"
    write_episode(tiny_writer(root, ("a",)), 0, 20)
    w = tiny_writer(root, ("a",))  # a new recording session (a new writer) into the dataset
    write_episode(w, 1, 15, task="other")
    write_episode(w, 2, 10)
    rows = layout.read_episodes(root)
    for r in rows:
        assert (r["data/chunk_index"], r["data/file_index"]) == (0, 0)
        assert (r[f"videos/{KEY}/chunk_index"], r[f"videos/{KEY}/file_index"]) == (0, 0)
        assert (r["meta/episodes/chunk_index"], r["meta/episodes/file_index"]) == (0, 0)
    assert [r[f"videos/{KEY}/from_timestamp"] for r in rows] == pytest.approx([0.0, 0.4, 0.7])
    assert layout.read_tasks(root) == {"pack": 0, "other": 1}
    rep = check.validate(root)
    assert rep.ok and not rep.warnings, (rep.errors, rep.warnings)
    # a bound of 0: every episode opens new files
    w = tiny_writer(
        root, ("a",), {"chunks_size": 1000, "data_files_size_in_mb": 0, "video_files_size_in_mb": 0}
    )
    write_episode(w, 3, 5)
    last = layout.read_episodes(root)[-1]
    assert (last["data/file_index"], last[f"videos/{KEY}/file_index"], last["meta/episodes/file_index"]) == (
        1,
        1,
        1,
    )
    assert last[f"videos/{KEY}/from_timestamp"] == 0.0 and last["dataset_from_index"] == 45
    assert check.validate(root).ok


@pytest.mark.parametrize("codec", ["h264", "hevc", "av1"])
def test_concatenated_videos_keep_every_frame_on_the_grid(tmp_path, codec):
    """The remux concatenation lerobot uses keeps frame times at exactly k/fps for each codec xrtk records."""
    from xrtk.plugins.lerobot import check, layout

    root = tmp_path / "ds"
    w = tiny_writer(root, ("a",), codec=codec)
    for e, n in enumerate((17, 9, 24)):
        write_episode(w, e, n)
    path = layout.video_file(root, KEY, 0, 0)
    times = check.video_frames(path)
    assert (
        times["frames"] == 50 and times["first"] == 0.0 and times["last"] == pytest.approx(49 / 50, abs=1e-6)
    )
    assert check.validate(root).ok


def test_the_next_episode_records_while_a_commit_runs(tmp_path, monkeypatch):
    """A commit (seconds, appending to big packed files) runs on the writer's committer thread: the writer
    keeps taking the next episode's frames out of the ring meanwhile, and the replies follow the commits."""
    import threading

    from xrtk.plugins.lerobot import check, features, messages, packing, writer
    from xrtk.plugins.lerobot.writer import RowLayout

    f = {
        **features.robot_features(("a",)),
        **features.xr_features(False),
        KEY: features.video_feature(16, 32, 50, "h264", {}),
        **{k: dict(v) for k, v in features.DEFAULT_FEATURES.items()},
    }
    lay = RowLayout(f)
    ring = writer.Ring(str(tmp_path / "ring"), 8, lay.nf, lay.ni, [(16, 32)], create=True)
    out: list = []
    server = writer.WriterServer(
        type("Out", (), {"send": staticmethod(out.append)})(),
        {
            "root": str(tmp_path / "ds"),
            "fps": 50,
            "video": {"codec": "h264", "crf": 23, "gop": 2, "preset": "ultrafast"},
        },
    )
    server.handle(messages.Configure(f, [KEY], {}, ring.spec()))
    entered, release = threading.Event(), threading.Event()
    write_data = packing.write_data

    calls = []

    def held(*a, **kw):  # the third episode's commit waits for the test
        calls.append(1)
        if len(calls) == 3:
            entered.set()
            assert release.wait(60), "never released"
        return write_data(*a, **kw)

    monkeypatch.setattr(packing, "write_data", held)
    slot = 0

    def frames(episode: int, n: int) -> None:
        nonlocal slot
        for k in range(n):
            ring.image(slot, 0)[:] = picture(episode, k)
            assert server.handle(messages.Frame(k, 1, slot, 0))
            slot += 1

    for gen in (1, 2):
        server.handle(messages.Start("t", gen))
        frames(gen - 1, 20)
        server.handle(messages.End({"frames": 20}, 5))
        server.committer.drain()
    server.handle(messages.Start("t", 3))
    frames(2, 10)  # the next episode's first frames
    server.handle(messages.End({"frames": 10}, 5))
    assert entered.wait(60)  # ... its commit is held
    server.handle(messages.Start("t", 4))
    frames(3, 30)  # 30 frames through an 8-slot ring: consumed while the commit waits
    assert int(ring.consumed[0]) == slot
    release.set()
    server.handle(messages.End({"frames": 30}, 5))
    assert not server.handle(messages.Close())
    kinds = [(type(r).__name__, getattr(r, "gen", None)) for r in out]
    assert kinds == [
        ("Started", 1),
        ("Saved", 1),
        ("Started", 2),
        ("Saved", 2),
        ("Started", 3),
        ("Started", 4),
        ("Saved", 3),
        ("Saved", 4),
        ("Closed", None),
    ], kinds
    server.close()
    ds = check.Dataset(tmp_path / "ds")
    assert [e.length for e in ds.episodes] == [20, 20, 10, 30]
    assert check.validate(tmp_path / "ds").ok
