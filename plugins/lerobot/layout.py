"""The on-disk layout of a LeRobotDataset v3.0 written by xrtk, and its metadata files.

Every episode is written to its own data file and its own MP4 per camera (``file_index`` =
episode index within its chunk): a finished file is never opened again, so a crash can only ever
lose the episode being recorded. The commit point of an episode is the atomic replacement of
``meta/episodes/chunk-000/file-000.parquet``; ``meta/info.json`` and ``meta/stats.json`` are
derived from it and rewritten after it. :func:`recover` removes whatever a crash left behind
(files of an uncommitted episode, temporary files) and re-derives info/stats if they lag.
"""

from __future__ import annotations

import json
import os
import re
from pathlib import Path
from typing import Any

import numpy as np

CODEBASE_VERSION = "v3.0"
CHUNKS_SIZE = 1000
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
EPISODES_FILE = "meta/episodes/chunk-000/file-000.parquet"
INFO_FILE = "meta/info.json"
STATS_FILE = "meta/stats.json"
TASKS_FILE = "meta/tasks.parquet"
XRTK_FILE = "meta/xrtk.json"
QUANTILES = {"q01": 0.01, "q10": 0.10, "q50": 0.50, "q90": 0.90, "q99": 0.99}
TMP_MARK = ".xrtk-tmp"
#: xrtk's per-episode counters: episode row columns ``xrtk/<name>`` and recorder health() totals
COUNTERS = (
    "dropped_frames",
    "repeated_frames",
    "tracking_lost_frames",
    "hand_tracking_lost_frames",
    "missing_camera_frames",
    "invalid_xr_frames",
)


def location(episode_index: int) -> tuple[int, int]:
    """(chunk_index, file_index) of an episode's files."""
    return divmod(int(episode_index), CHUNKS_SIZE)


def data_path(root: Path, episode_index: int) -> Path:
    c, f = location(episode_index)
    return root / DATA_PATH.format(chunk_index=c, file_index=f)


def video_path(root: Path, key: str, episode_index: int) -> Path:
    c, f = location(episode_index)
    return root / VIDEO_PATH.format(video_key=key, chunk_index=c, file_index=f)


def tmp_path(path: Path) -> Path:
    return path.with_name(f"{path.name}{TMP_MARK}{os.getpid()}")


def _fsync_dir(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def commit_file(tmp: Path, final: Path) -> None:
    """fsync ``tmp`` and atomically rename it to ``final``."""
    fd = os.open(tmp, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)
    os.replace(tmp, final)
    _fsync_dir(final.parent)


def write_bytes_atomic(path: Path, data: bytes) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = tmp_path(path)
    with open(tmp, "wb") as fh:
        fh.write(data)
    commit_file(tmp, path)


def write_json_atomic(path: Path, obj: Any) -> None:
    write_bytes_atomic(path, (json.dumps(obj, indent=4, ensure_ascii=False) + "\n").encode())


def write_table_atomic(path: Path, table: Any) -> None:
    import pyarrow.parquet as pq

    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = tmp_path(path)
    pq.write_table(table, tmp)
    commit_file(tmp, path)


# ----------------------------------------------------------------------------------------------
# stats


def array_stats(a: np.ndarray) -> dict[str, list]:
    """min, max, mean, std, count and quantiles over axis 0 of ``a`` (N, d)."""
    a = np.asarray(a, dtype=np.float64)
    if a.ndim == 1:
        a = a[:, None]
    out = {
        "min": a.min(0).tolist(),
        "max": a.max(0).tolist(),
        "mean": a.mean(0).tolist(),
        "std": a.std(0).tolist(),
        "count": [int(a.shape[0])],
    }
    qs = np.quantile(a, list(QUANTILES.values()), axis=0)
    for name, q in zip(QUANTILES, qs):
        out[name] = q.tolist()
    return out


def histogram_stats(hist: np.ndarray, count_frames: int) -> dict[str, list]:
    """Per-channel image stats (shape (3, 1, 1), values 0..1) from 256-bin histograms ``hist`` (3, 256)."""
    levels = np.arange(256, dtype=np.float64) / 255.0
    out: dict[str, list] = {k: [] for k in ("min", "max", "mean", "std", *QUANTILES)}
    for h in hist:
        n = h.sum()
        if n == 0:
            for values in out.values():
                values.append([[0.0]])
            continue
        nz = np.nonzero(h)[0]
        mean = float((h * levels).sum() / n)
        var = float((h * (levels - mean) ** 2).sum() / n)
        cdf = np.cumsum(h) / n
        out["min"].append([[float(levels[nz[0]])]])
        out["max"].append([[float(levels[nz[-1]])]])
        out["mean"].append([[mean]])
        out["std"].append([[var**0.5]])
        for name, q in QUANTILES.items():
            out[name].append([[float(levels[min(255, int(np.searchsorted(cdf, q)))])]])
    result: dict[str, list] = dict(out)
    result["count"] = [int(count_frames)]
    return result


def aggregate_stats(per_episode: list[dict[str, dict[str, list]]]) -> dict[str, dict[str, list]]:
    """Dataset stats from per-episode stats: exact min/max/mean/std, count-weighted quantiles (approximate)."""
    keys: list[str] = []
    for s in per_episode:
        keys.extend(k for k in s if k not in keys)
    out: dict[str, dict[str, list]] = {}
    for key in keys:
        items = [s[key] for s in per_episode if key in s]
        counts = np.array([float(i["count"][0]) for i in items])
        total = counts.sum()
        if total <= 0:
            continue
        w = counts / total
        means = np.array([i["mean"] for i in items], dtype=np.float64)
        stds = np.array([i["std"] for i in items], dtype=np.float64)
        shape = (-1,) + (1,) * (means.ndim - 1)
        mean = (means * w.reshape(shape)).sum(0)
        var = ((stds**2 + (means - mean) ** 2) * w.reshape(shape)).sum(0)
        agg = {
            "min": np.min([i["min"] for i in items], axis=0).tolist(),
            "max": np.max([i["max"] for i in items], axis=0).tolist(),
            "mean": mean.tolist(),
            "std": np.sqrt(np.maximum(var, 0)).tolist(),
            "count": [int(total)],
        }
        for q in QUANTILES:
            if all(q in i for i in items):
                vals = np.array([i[q] for i in items], dtype=np.float64)
                agg[q] = (vals * w.reshape(shape)).sum(0).tolist()
        out[key] = agg
    return out


# ----------------------------------------------------------------------------------------------
# metadata


def tasks_table(tasks: dict[str, int]) -> Any:
    """meta/tasks.parquet: column ``task_index``, pandas index = the task string (as LeRobot reads it)."""
    import pyarrow as pa

    items = sorted(tasks.items(), key=lambda kv: kv[1])
    table = pa.table(
        {
            "task_index": pa.array([i for _, i in items], pa.int64()),
            "task": pa.array([t for t, _ in items], pa.string()),
        }
    )
    pandas_meta = {
        "index_columns": ["task"],
        "column_indexes": [
            {
                "name": None,
                "field_name": None,
                "pandas_type": "unicode",
                "numpy_type": "object",
                "metadata": {"encoding": "UTF-8"},
            }
        ],
        "columns": [
            {
                "name": "task_index",
                "field_name": "task_index",
                "pandas_type": "int64",
                "numpy_type": "int64",
                "metadata": None,
            },
            {
                "name": "task",
                "field_name": "task",
                "pandas_type": "unicode",
                "numpy_type": "object",
                "metadata": None,
            },
        ],
        "creator": {"library": "pyarrow", "version": pa.__version__},
        "pandas_version": "2.2.3",
    }
    return table.replace_schema_metadata({b"pandas": json.dumps(pandas_meta).encode()})


def read_tasks(root: Path) -> dict[str, int]:
    import pyarrow.parquet as pq

    p = root / TASKS_FILE
    if not p.exists():
        return {}
    t = pq.read_table(p).to_pydict()
    return {str(task): int(i) for task, i in zip(t["task"], t["task_index"])}


def flatten_stats(stats: dict[str, dict[str, list]]) -> dict[str, list]:
    return {f"stats/{feat}/{name}": v for feat, d in stats.items() for name, v in d.items()}


def unflatten_stats(row: dict[str, Any]) -> dict[str, dict[str, list]]:
    out: dict[str, dict[str, list]] = {}
    for k, v in row.items():
        if k.startswith("stats/") and v is not None:
            feat, name = k[len("stats/") :].rsplit("/", 1)
            out.setdefault(feat, {})[name] = v
    return out


def episodes_table(episodes: list[dict[str, Any]]) -> Any:
    """One row per episode; columns are the union over all rows (rows written by an older xrtk lack newer
    counters: null there), in first-seen order."""
    import pyarrow as pa

    keys = dict.fromkeys(k for e in episodes for k in e)
    return pa.table({k: pa.array([e.get(k) for e in episodes]) for k in keys})


def read_episodes(root: Path) -> list[dict[str, Any]]:
    import pyarrow.parquet as pq

    p = root / EPISODES_FILE
    if not p.exists():
        return []
    return pq.read_table(p).to_pylist()


def read_info(root: Path) -> dict[str, Any] | None:
    p = root / INFO_FILE
    if not p.exists():
        return None
    return json.loads(p.read_text(encoding="utf-8"))


def make_info(
    features: dict[str, dict[str, Any]],
    fps: int,
    robot_type: str,
    episodes: list[dict[str, Any]],
    tasks: dict[str, int],
) -> dict[str, Any]:
    n = len(episodes)
    return {
        "codebase_version": CODEBASE_VERSION,
        "robot_type": robot_type,
        "total_episodes": n,
        "total_frames": int(sum(e["length"] for e in episodes)),
        "total_tasks": len(tasks),
        "chunks_size": CHUNKS_SIZE,
        "data_files_size_in_mb": 100,
        "video_files_size_in_mb": 200,
        "fps": int(fps),
        "splits": {"train": f"0:{n}"} if n else {},
        "data_path": DATA_PATH,
        "video_path": VIDEO_PATH if any(f["dtype"] == "video" for f in features.values()) else None,
        "features": features,
    }


def video_keys(features: dict[str, dict[str, Any]]) -> list[str]:
    return [k for k, f in features.items() if f["dtype"] == "video"]


_FILE_RE = re.compile(r"chunk-(\d{3,})/file-(\d{3,})\.(parquet|mp4)$")


def _episode_of(path: Path) -> int | None:
    m = _FILE_RE.search(path.as_posix())
    return int(m.group(1)) * CHUNKS_SIZE + int(m.group(2)) if m else None


def recover(root: Path) -> dict[str, Any]:
    """Make ``root`` consistent after a crash. Returns what was done (JSON-able).

    Keeps every committed episode (rows of the episodes file); deletes data/video files of
    uncommitted episodes and temporary files; rewrites info.json and stats.json if they lag.
    """
    report: dict[str, Any] = {"removed": [], "rewrote": []}
    if not root.exists():
        return report
    episodes = read_episodes(root)
    n = len(episodes)
    for sub in ("data", "videos", "meta"):
        base = root / sub
        if not base.exists():
            continue
        for p in sorted(base.rglob("*")):
            if not p.is_file():
                continue
            ep = _episode_of(p) if sub != "meta" else None
            if TMP_MARK in p.name or (ep is not None and ep >= n):
                p.unlink()
                report["removed"].append(str(p.relative_to(root)))
    info = read_info(root)
    if info is not None and (info.get("total_episodes") != n or (n and not (root / STATS_FILE).exists())):
        tasks = read_tasks(root)
        info.update(make_info(info["features"], info["fps"], info.get("robot_type", ""), episodes, tasks))
        write_json_atomic(root / INFO_FILE, info)
        write_json_atomic(root / STATS_FILE, aggregate_stats([unflatten_stats(e) for e in episodes]))
        report["rewrote"] += [INFO_FILE, STATS_FILE]
    return report
