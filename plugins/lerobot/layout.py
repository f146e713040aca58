"""The on-disk layout of a LeRobotDataset v3.0 written by xrtk, its metadata files and its commits.

Episodes are packed as lerobot 0.4.4 packs them (:mod:`.packing` decides which file an episode goes
to): many episodes per data file, per video file and per episodes-metadata file, each file bounded
in size (``data_files_size_in_mb``, ``video_files_size_in_mb``), ``chunks_size`` files per chunk
folder. Every episode's offsets are in its row of ``meta/episodes``.

A finished file is never written in place: an episode is committed by writing a new version of
every file it changes next to it (``*.xrtk-tmp<pid>``, fsynced), then a journal
(:data:`JOURNAL`) listing the renames (the commit point), then renaming each version over its file,
then removing the journal (:class:`Commit`). :func:`recover` completes a journal left by a crash
and removes every other temporary file, so a crash at any moment leaves each episode either fully
committed or not there at all.
"""

from __future__ import annotations

import json
import os
import re
from pathlib import Path
from typing import Any

import numpy as np

CODEBASE_VERSION = "v3.0"
#: lerobot 0.4.4's defaults (lerobot/datasets/utils.py): files per chunk folder, file size bounds
DEFAULT_CHUNK_SIZE = 1000
DEFAULT_DATA_FILE_SIZE_IN_MB = 100
DEFAULT_VIDEO_FILE_SIZE_IN_MB = 200
CHUNKS_SIZE = DEFAULT_CHUNK_SIZE  # v2.1 exports: episodes per chunk folder
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
EPISODES_PATH = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
INFO_FILE = "meta/info.json"
STATS_FILE = "meta/stats.json"
TASKS_FILE = "meta/tasks.parquet"
XRTK_FILE = "meta/xrtk.json"
JOURNAL = ".xrtk-commit.json"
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


def next_location(chunk_index: int, file_index: int, chunks_size: int) -> tuple[int, int]:
    """The file after (chunk, file): lerobot's ``update_chunk_file_indices``."""
    if file_index >= chunks_size - 1:
        return chunk_index + 1, 0
    return chunk_index, file_index + 1


def data_file(root: Path, chunk_index: int, file_index: int) -> Path:
    return root / DATA_PATH.format(chunk_index=chunk_index, file_index=file_index)


def video_file(root: Path, key: str, chunk_index: int, file_index: int) -> Path:
    return root / VIDEO_PATH.format(video_key=key, chunk_index=chunk_index, file_index=file_index)


def episodes_file(root: Path, chunk_index: int, file_index: int) -> Path:
    return root / EPISODES_PATH.format(chunk_index=chunk_index, file_index=file_index)


def staging_video(root: Path, key: str, episode_index: int) -> Path:
    """Where the writer encodes an episode's video before it is packed (a temporary file)."""
    return tmp_path(root / "videos" / key / f"episode-{episode_index:06d}.mp4")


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
    _fsync(tmp)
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
    a = np.asarray(a)
    if a.ndim == 1:
        a = a[:, None]
    extremes = (
        a if np.issubdtype(a.dtype, np.integer) else a.astype(np.float64)
    )  # ints stay ints, as lerobot's
    a = a.astype(np.float64)
    out = {
        "min": extremes.min(0).tolist(),
        "max": extremes.max(0).tolist(),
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
    order = ("min", "max", "mean", "std")  # then count, then the quantiles: lerobot's order
    result: dict[str, list] = {k: out[k] for k in order}
    result["count"] = [int(count_frames)]
    result.update({k: out[k] for k in QUANTILES})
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
    """meta/tasks.parquet as lerobot 0.4.4 writes it (``DataFrame.to_parquet`` of a frame indexed by task
    text): column ``task_index``, the unnamed index ``__index_level_0__``."""
    import pyarrow as pa

    items = sorted(tasks.items(), key=lambda kv: kv[1])
    table = pa.table(
        {
            "task_index": pa.array([i for _, i in items], pa.int64()),
            TASK_INDEX_COLUMN: pa.array([t for t, _ in items], pa.large_string()),
        }
    )
    pandas_meta = {
        "index_columns": [TASK_INDEX_COLUMN],
        "column_indexes": [
            {
                "name": None,
                "field_name": None,
                "pandas_type": "unicode",
                "numpy_type": "str",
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
                "name": None,
                "field_name": TASK_INDEX_COLUMN,
                "pandas_type": "object",
                "numpy_type": "str",
                "metadata": None,
            },
        ],
        "attributes": {},
        "creator": {"library": "pyarrow", "version": pa.__version__},
        "pandas_version": "3.1.2",
    }
    return table.replace_schema_metadata({b"pandas": json.dumps(pandas_meta).encode()})


TASK_INDEX_COLUMN = "__index_level_0__"


def read_tasks(root: Path) -> dict[str, int]:
    """Task text -> task_index (the text in lerobot's unnamed index column, or in ``task`` as xrtk wrote it
    before)."""
    import pyarrow.parquet as pq

    p = root / TASKS_FILE
    if not p.exists():
        return {}
    t = pq.read_table(p).to_pydict()
    texts = t[TASK_INDEX_COLUMN] if TASK_INDEX_COLUMN in t else t["task"]
    return {str(task): int(i) for task, i in zip(texts, t["task_index"])}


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


_CHUNK_FILE = re.compile(r"chunk-(\d{3,})/file-(\d{3,})\.(parquet|mp4)$")


def chunk_file_of(path: Path) -> tuple[int, int] | None:
    """(chunk_index, file_index) of a packed file's path, None for any other name."""
    m = _CHUNK_FILE.search(path.as_posix())
    return (int(m.group(1)), int(m.group(2))) if m else None


def episodes_files(root: Path) -> list[Path]:
    """The episodes-metadata files in order (chunk, then file)."""
    base = root / "meta" / "episodes"
    if not base.is_dir():
        return []
    found = [(chunk_file_of(p), p) for p in base.glob("chunk-*/file-*.parquet")]
    return [p for loc, p in sorted((loc, p) for loc, p in found if loc is not None)]


def read_episodes(root: Path) -> list[dict[str, Any]]:
    """Every episode's row, from all of ``meta/episodes``, in file order."""
    import pyarrow.parquet as pq

    rows: list[dict[str, Any]] = []
    for p in episodes_files(root):
        rows.extend(pq.read_table(p).to_pylist())
    return rows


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
    bounds: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """``meta/info.json``; ``bounds``: chunks_size, data_files_size_in_mb, video_files_size_in_mb (lerobot's
    defaults where absent)."""
    n = len(episodes)
    b = bounds or {}
    return {
        "codebase_version": CODEBASE_VERSION,
        "robot_type": robot_type,
        "total_episodes": n,
        "total_frames": int(sum(e["length"] for e in episodes)),
        "total_tasks": len(tasks),
        "chunks_size": b.get("chunks_size", DEFAULT_CHUNK_SIZE),
        "data_files_size_in_mb": b.get("data_files_size_in_mb", DEFAULT_DATA_FILE_SIZE_IN_MB),
        "video_files_size_in_mb": b.get("video_files_size_in_mb", DEFAULT_VIDEO_FILE_SIZE_IN_MB),
        "fps": int(fps),
        "splits": {"train": f"0:{n}"} if n else {},
        "data_path": DATA_PATH,
        "video_path": VIDEO_PATH if any(f["dtype"] == "video" for f in features.values()) else None,
        "features": features,
    }


def video_keys(features: dict[str, dict[str, Any]]) -> list[str]:
    return [k for k, f in features.items() if f["dtype"] == "video"]


# ----------------------------------------------------------------------------------------------
# commits


class Commit:
    """The new versions of the files one episode changes, committed together through :data:`JOURNAL`.

    ``path(final)`` names a temporary version of ``final`` to write; :meth:`commit` fsyncs each,
    writes the journal (the commit point), renames each version over its file and removes the
    journal. Until the journal exists no finished file has changed; once it exists
    :func:`apply_journal` (run by :func:`recover`) finishes the renames.
    """

    def __init__(self, root: Path):
        self.root = root
        self.renames: list[tuple[Path, Path]] = []
        self.committed = False

    def abandon(self) -> None:
        """Remove the versions written so far (nothing changes), unless the journal made them the commit."""
        if self.committed or pending_commit(self.root):
            return
        for tmp, _ in self.renames:
            try:
                tmp.unlink()
            except OSError:
                pass

    def path(self, final: Path) -> Path:
        """A temporary version of ``final`` (its folder created), renamed over it at the commit."""
        final.parent.mkdir(parents=True, exist_ok=True)
        tmp = tmp_path(final)
        self.add(tmp, final)
        return tmp

    def add(self, tmp: Path, final: Path) -> None:
        """``tmp`` (written by the caller) becomes ``final`` at the commit."""
        final.parent.mkdir(parents=True, exist_ok=True)
        self.renames.append((tmp, final))

    def write_json(self, final: Path, obj: Any) -> None:
        self.path(final).write_bytes((json.dumps(obj, indent=4, ensure_ascii=False) + "\n").encode())

    def write_table(self, final: Path, table: Any) -> None:
        import pyarrow.parquet as pq

        pq.write_table(table, self.path(final))

    def commit(self) -> None:
        for tmp, _ in self.renames:
            _fsync(tmp)
        rel = [[str(t.relative_to(self.root)), str(f.relative_to(self.root))] for t, f in self.renames]
        write_json_atomic(self.root / JOURNAL, {"renames": rel})  # the commit point
        self.committed = True
        apply_journal(self.root)


def _fsync(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def apply_journal(root: Path) -> bool:
    """Finish a commit whose journal exists (rename each version still there over its file); whether one did."""
    journal = root / JOURNAL
    if not journal.exists():
        return False
    renames = json.loads(journal.read_text(encoding="utf-8"))["renames"]
    folders = set()
    for tmp, final in renames:
        src, dst = root / tmp, root / final
        if src.exists():
            replace(src, dst)
            folders.add(dst.parent)
    for folder in sorted(folders):
        _fsync_dir(folder)
    journal.unlink()
    _fsync_dir(root)
    return True


def replace(src: Path, dst: Path) -> None:
    """One rename of a commit (its own function: the crash tests stop the writer between two of them)."""
    os.replace(src, dst)


def pending_commit(root: Path) -> bool:
    """Whether a crash left a commit half done (the journal is there; :func:`recover` finishes it)."""
    return (root / JOURNAL).exists()


def referenced_files(root: Path, info: dict[str, Any], episodes: list[dict[str, Any]]) -> set[Path]:
    """The data and video files the episodes' rows point to."""
    keys = video_keys(info.get("features", {}))
    dp, vp = info.get("data_path") or DATA_PATH, info.get("video_path") or VIDEO_PATH
    out = set()
    for e in episodes:
        out.add(root / dp.format(chunk_index=e["data/chunk_index"], file_index=e["data/file_index"]))
        for k in keys:
            c, f = e.get(f"videos/{k}/chunk_index"), e.get(f"videos/{k}/file_index")
            if c is not None:
                out.add(root / vp.format(video_key=k, chunk_index=c, file_index=f))
    return out


def recover(root: Path) -> dict[str, Any]:
    """Make ``root`` consistent after a crash (the caller holds the folder's lock). Returns what was done.

    Finishes a commit whose journal exists, removes every temporary file (versions and staged videos
    of a commit that did not reach its journal, the journal's own temporary file), removes data and
    video files no episode refers to (left by xrtk versions before packing), and rewrites info.json
    and stats.json if they lag behind the episodes.
    """
    report: dict[str, Any] = {"removed": [], "rewrote": [], "completed_commit": False}
    if not root.exists():
        return report
    report["completed_commit"] = apply_journal(root)
    for p in sorted(root.glob(f"{JOURNAL}{TMP_MARK}*")):
        p.unlink()
        report["removed"].append(p.name)
    episodes = read_episodes(root)
    info = read_info(root)
    known = referenced_files(root, info, episodes) if info is not None else set()
    for sub in ("data", "videos", "meta"):
        base = root / sub
        if not base.exists():
            continue
        for p in sorted(base.rglob("*")):
            if not p.is_file():
                continue
            stray = sub != "meta" and chunk_file_of(p) is not None and p not in known
            if TMP_MARK in p.name or stray:
                p.unlink()
                report["removed"].append(str(p.relative_to(root)))
    if info is not None and (
        info.get("total_episodes") != len(episodes) or (episodes and not (root / STATS_FILE).exists())
    ):
        tasks = read_tasks(root)
        bounds = {
            k: info[k]
            for k in ("chunks_size", "data_files_size_in_mb", "video_files_size_in_mb")
            if k in info
        }
        info.update(
            make_info(info["features"], info["fps"], info.get("robot_type", ""), episodes, tasks, bounds)
        )
        write_json_atomic(root / INFO_FILE, info)
        write_json_atomic(root / STATS_FILE, aggregate_stats([unflatten_stats(e) for e in episodes]))
        report["rewrote"] += [INFO_FILE, STATS_FILE]
    return report
