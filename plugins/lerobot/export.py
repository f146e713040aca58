"""``xrtk dataset export --format lerobot-v2.1``: the layout openpi's pinned lerobot (v2.1) reads.

v2.1 keeps one parquet and one MP4 per camera per episode. Each episode's rows are taken out of
its packed v3.0 data file (each file read once) and its frames cut out of the packed MP4s by
remuxing, without re-encoding (every episode xrtk or lerobot writes starts on a keyframe; a file
holding only that episode is hard-linked instead); frames that do not start on a keyframe (other
writers) are re-encoded. Then the v2.1 metadata: ``info.json`` (``codebase_version: v2.1``,
``total_chunks``, ``total_videos``, episode-based path templates), ``episodes.jsonl``,
``episodes_stats.jsonl`` and ``tasks.jsonl``.
"""

from __future__ import annotations

import collections
import json
import os
import shutil
from pathlib import Path
from typing import Any

from xrtk.plugins.lerobot import layout, packing
from xrtk.plugins.lerobot.check import Dataset

V21_DATA_PATH = "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet"
V21_VIDEO_PATH = "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4"
V21_STATS = ("min", "max", "mean", "std", "count")


def _link_or_copy(src: Path, dst: Path) -> None:
    dst.parent.mkdir(parents=True, exist_ok=True)
    if dst.exists():
        dst.unlink()
    try:
        os.link(src, dst)
    except OSError:
        shutil.copy2(src, dst)


def _jsonl(path: Path, rows: list[dict[str, Any]]) -> None:
    layout.write_bytes_atomic(path, "".join(json.dumps(r, ensure_ascii=False) + "\n" for r in rows).encode())


def _cut_video(src: Path, dst: Path, t_from: float, n: int, fps: int, codec: str) -> None:
    """Re-encode frames [t_from, t_from + n/fps) of ``src`` into ``dst`` (when episodes share a file)."""
    import av

    from xrtk.plugins.lerobot.writer import VideoEncoder

    dst.parent.mkdir(parents=True, exist_ok=True)
    enc = None
    with av.open(str(src)) as c:
        for frame in c.decode(video=0):
            t = float(frame.pts * frame.time_base)
            if t < t_from - 0.5 / fps:
                continue
            if enc is None:
                enc = VideoEncoder(dst, frame.height, frame.width, fps, codec, 23, 2, "veryfast")
            enc.add(frame.to_ndarray(format="rgb24"))
            if enc.frames >= n:
                break
    if enc is not None:
        enc.close()


def export_v21(src: str | Path, out: str | Path, overwrite: bool = False) -> dict[str, Any]:
    """Write ``src`` (a v3.0 dataset) as a LeRobotDataset v2.1 at ``out``. Returns a summary."""
    ds = Dataset(src)
    if ds.version != "v3.0":
        raise ValueError(f"{src}: codebase_version {ds.version}; export reads v3.0 datasets")
    out = Path(out)
    if out.exists() and any(out.iterdir()):
        if not overwrite:
            raise FileExistsError(f"{out} exists and is not empty (use --overwrite)")
        shutil.rmtree(out)
    rows_ep, rows_stats = [], []
    for path, eps in _by_data_file(ds.episodes):
        _export_data(ds, path, eps, out)
    refs = collections.Counter(v[0] for e in ds.episodes for v in e.videos.values())
    for ep in ds.episodes:
        _export_videos(ds, ep, out, {p for p, n in refs.items() if n == 1})
        rows_ep.append({"episode_index": ep.index, "tasks": ep.tasks, "length": ep.length})
        st = layout.unflatten_stats(ds.episode_rows[ep.index])
        rows_stats.append(
            {
                "episode_index": ep.index,
                "stats": {k: {n: v[n] for n in V21_STATS if n in v} for k, v in st.items()},
            }
        )
    n = len(ds.episodes)
    layout.write_json_atomic(out / "meta/info.json", _info_v21(ds))
    _jsonl(out / "meta/episodes.jsonl", rows_ep)
    _jsonl(out / "meta/episodes_stats.jsonl", rows_stats)
    _jsonl(
        out / "meta/tasks.jsonl",
        [{"task_index": i, "task": t} for t, i in sorted(ds.tasks.items(), key=lambda kv: kv[1])],
    )
    stats = ds.root / layout.STATS_FILE
    if stats.exists():
        _link_or_copy(stats, out / "meta/stats.json")
    for extra in (layout.XRTK_FILE,):
        if (ds.root / extra).exists():
            _link_or_copy(ds.root / extra, out / extra)
    return {"episodes": n, "frames": ds.total_frames, "videos": n * len(ds.video_keys), "out": str(out)}


def _by_data_file(episodes: list[Any]) -> list[tuple[Path, list[Any]]]:
    groups: dict[Path, list[Any]] = {}
    for ep in episodes:
        groups.setdefault(ep.data, []).append(ep)
    return list(groups.items())


def _export_data(ds: Dataset, path: Path, episodes: list[Any], out: Path) -> None:
    """The v2.1 data file of each episode in the packed file ``path`` (read once; linked if it holds one)."""
    import pyarrow.compute as pc
    import pyarrow.parquet as pq

    table = pq.read_table(path)
    for ep in episodes:
        c = ep.index // layout.CHUNKS_SIZE
        dst = out / V21_DATA_PATH.format(episode_chunk=c, episode_index=ep.index)
        if table.num_rows == ep.length:
            _link_or_copy(path, dst)
        else:
            layout.write_table_atomic(dst, table.filter(pc.equal(table.column("episode_index"), ep.index)))


def _export_videos(ds: Dataset, ep: Any, out: Path, sole: set[Path]) -> None:
    """The episode's v2.1 MP4 of each camera: linked if the file is just this episode (``sole``: files only
    one episode points to), else cut out."""
    c = ep.index // layout.CHUNKS_SIZE
    for key, (vsrc, t_from, t_to) in ep.videos.items():
        vdst = out / V21_VIDEO_PATH.format(episode_chunk=c, video_key=key, episode_index=ep.index)
        if t_from == 0.0 and vsrc in sole:
            _link_or_copy(vsrc, vdst)
            continue
        vdst.parent.mkdir(parents=True, exist_ok=True)
        tmp = layout.tmp_path(vdst)
        if packing.cut_video(vsrc, tmp, t_from, t_to, ds.fps):
            layout.commit_file(tmp, vdst)
        else:
            codec = ds.features[key].get("info", {}).get("video.codec", "h264")
            _cut_video(vsrc, vdst, t_from, ep.length, ds.fps, codec if codec in ("h264", "hevc") else "h264")


def _info_v21(ds: Dataset) -> dict[str, Any]:
    n, chunks = len(ds.episodes), layout.CHUNKS_SIZE
    return {
        "codebase_version": "v2.1",
        "robot_type": ds.info.get("robot_type", ""),
        "total_episodes": n,
        "total_frames": ds.total_frames,
        "total_tasks": len(ds.tasks),
        "total_videos": n * len(ds.video_keys),
        "total_chunks": (n + chunks - 1) // chunks if n else 0,
        "chunks_size": chunks,
        "fps": ds.fps,
        "splits": {"train": f"0:{n}"},
        "data_path": V21_DATA_PATH,
        "video_path": V21_VIDEO_PATH if ds.video_keys else None,
        "features": json.loads(json.dumps(ds.features)),
    }
