"""``xrtk dataset export --format lerobot-v2.1``: the layout openpi's pinned lerobot (v2.1) reads.

v3.0 as xrtk writes it keeps one parquet and one MP4 per camera per episode, so the export copies
(hard-links where possible) those files under their v2.1 names and writes the v2.1 metadata:
``info.json`` (``codebase_version: v2.1``, ``total_chunks``, ``total_videos``, episode-based path
templates), ``episodes.jsonl``, ``episodes_stats.jsonl`` and ``tasks.jsonl``. Frames of a v3.0
video file shared by several episodes (other writers) are re-encoded per episode.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path
from typing import Any

from xrtk.plugins.lerobot import layout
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
    for ep in ds.episodes:
        _export_episode(ds, ep, out)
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


def _export_episode(ds: Dataset, ep: Any, out: Path) -> None:
    """One episode's data file and videos under their v2.1 names (linked; cut out of shared files)."""
    import pyarrow.compute as pc
    import pyarrow.parquet as pq

    c = ep.index // layout.CHUNKS_SIZE
    dst = out / V21_DATA_PATH.format(episode_chunk=c, episode_index=ep.index)
    table = pq.read_table(ep.data)
    if table.num_rows != ep.length:
        table = table.filter(pc.equal(table.column("episode_index"), ep.index))
        layout.write_table_atomic(dst, table)
    else:
        _link_or_copy(ep.data, dst)
    for key, (vsrc, t_from, _t_to) in ep.videos.items():
        vdst = out / V21_VIDEO_PATH.format(episode_chunk=c, video_key=key, episode_index=ep.index)
        if (
            t_from == 0.0
            and ds.episode_rows[ep.index].get(f"videos/{key}/to_timestamp") == ep.length / ds.fps
        ):
            _link_or_copy(vsrc, vdst)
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
