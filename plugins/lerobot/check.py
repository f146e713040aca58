"""Reading a LeRobot dataset (v3.0 as xrtk writes it, or the v2.1 export) and checking it: ``xrtk dataset info|validate``.

:func:`validate` checks the schema, that episodes and global indices are contiguous, that every
timestamp lies on the 1/fps grid (within 1e-4 s, the LeRobot reader's tolerance), that every MP4
has as many frames as its episode has parquet rows at the right size and times, and that the stats
cover every feature and agree with the data.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from xrtk.plugins.lerobot import layout
from xrtk.plugins.lerobot.features import DEFAULT_FEATURES

TOLERANCE_S = 1e-4


class NoDataset(FileNotFoundError):
    """``no dataset at PATH (why)``: the folder is missing or holds no meta/info.json."""


@dataclass
class EpisodeRef:
    index: int
    length: int
    tasks: list[str]
    data: Path
    videos: dict[str, tuple[Path, float, float]]  # key -> (file, from_timestamp, to_timestamp)
    from_index: int | None = None
    extra: dict[str, Any] = field(default_factory=dict)


class Dataset:
    """A LeRobot dataset folder: ``info``, ``episodes`` (EpisodeRef), ``tasks`` (task -> index)."""

    def __init__(self, root: str | Path):
        self.root = Path(root)
        info_p = self.root / layout.INFO_FILE
        if not self.root.is_dir():
            why = "folder does not exist" if not self.root.exists() else "not a folder"
            raise NoDataset(f"no dataset at {self.root} ({why})")
        if not info_p.exists():
            raise NoDataset(f"no dataset at {self.root} (no meta/info.json)")
        self.info: dict[str, Any] = json.loads(info_p.read_text(encoding="utf-8"))
        self.version = str(self.info.get("codebase_version", ""))
        self.fps = int(self.info["fps"])
        self.features: dict[str, dict[str, Any]] = self.info["features"]
        self.video_keys = layout.video_keys(self.features)
        if self.version == "v2.1":
            self._load_v21()
        else:
            self._load_v30()

    def _load_v30(self) -> None:
        self.tasks = layout.read_tasks(self.root)
        self.episode_rows = layout.read_episodes(self.root)
        self.episodes = []
        vp = self.info.get("video_path") or layout.VIDEO_PATH
        for r in self.episode_rows:
            data = self.root / self.info["data_path"].format(
                chunk_index=r["data/chunk_index"], file_index=r["data/file_index"]
            )
            videos = {}
            for key in self.video_keys:
                f = self.root / vp.format(
                    video_key=key,
                    chunk_index=r[f"videos/{key}/chunk_index"],
                    file_index=r[f"videos/{key}/file_index"],
                )
                videos[key] = (
                    f,
                    float(r[f"videos/{key}/from_timestamp"]),
                    float(r[f"videos/{key}/to_timestamp"]),
                )
            extra = {k: v for k, v in r.items() if k.startswith("xrtk/")}
            self.episodes.append(
                EpisodeRef(
                    int(r["episode_index"]),
                    int(r["length"]),
                    list(r["tasks"]),
                    data,
                    videos,
                    int(r["dataset_from_index"]),
                    extra,
                )
            )

    def _load_v21(self) -> None:
        self.tasks = {}
        for line in (self.root / "meta/tasks.jsonl").read_text(encoding="utf-8").splitlines():
            if line.strip():
                t = json.loads(line)
                self.tasks[t["task"]] = int(t["task_index"])
        self.episode_rows = [
            json.loads(line)
            for line in (self.root / "meta/episodes.jsonl").read_text(encoding="utf-8").splitlines()
            if line.strip()
        ]
        chunks = int(self.info.get("chunks_size", 1000))
        self.episodes = []
        start = 0
        for r in self.episode_rows:
            ep = int(r["episode_index"])
            c = ep // chunks
            data = self.root / self.info["data_path"].format(episode_chunk=c, episode_index=ep)
            n = int(r["length"])
            videos = {
                key: (
                    self.root
                    / self.info["video_path"].format(episode_chunk=c, video_key=key, episode_index=ep),
                    0.0,
                    n / self.fps,
                )
                for key in self.video_keys
            }
            self.episodes.append(EpisodeRef(ep, n, list(r["tasks"]), data, videos, start))
            start += n

    def read_episode(self, ep: EpisodeRef, columns: list[str] | None = None) -> dict[str, np.ndarray]:
        """The parquet rows of one episode as numpy arrays (vectors as (N, d))."""
        return table_to_numpy(episode_table(ep, columns))

    @property
    def total_frames(self) -> int:
        return int(sum(e.length for e in self.episodes))


def episode_table(ep: EpisodeRef, columns: list[str] | None = None) -> Any:
    """One episode's rows of its (maybe packed) data file: only the row groups that can hold it are read."""
    import pyarrow.parquet as pq

    return pq.read_table(ep.data, columns=columns, filters=[("episode_index", "=", ep.index)])


def table_to_numpy(t: Any) -> dict[str, np.ndarray]:
    import pyarrow as pa

    out = {}
    for name in t.column_names:
        col = t.column(name).combine_chunks()
        if pa.types.is_fixed_size_list(col.type):
            out[name] = col.flatten().to_numpy(zero_copy_only=False).reshape(len(col), col.type.list_size)
        elif pa.types.is_list(col.type):
            out[name] = np.array(col.to_pylist())
        elif pa.types.is_struct(col.type):
            out[name] = np.array(col.to_pylist(), dtype=object)
        else:
            out[name] = col.to_numpy(zero_copy_only=False)
    return out


def video_frames(path: Path, t_from: float = 0.0, t_to: float | None = None, fps: int = 0) -> dict[str, Any]:
    """Frame count (packets), size, codec and first/last frame time (s) of an MP4's video stream; with
    ``t_to``, of the frames in [t_from, t_to) only (an episode of a packed file; half a frame's slack)."""
    return _window(_video_times(path), t_from, t_to, fps)


def _video_times(path: Path) -> dict[str, Any]:
    import av

    with av.open(str(path)) as c:
        s = c.streams.video[0]
        times = sorted(float(p.pts * p.time_base) for p in c.demux(s) if p.pts is not None)
        return {
            "times": times,
            "width": s.codec_context.width,
            "height": s.codec_context.height,
            "codec": s.codec_context.name,
        }


def _window(v: dict[str, Any], t_from: float, t_to: float | None, fps: int) -> dict[str, Any]:
    times = v["times"]
    if t_to is not None:
        half = 0.5 / fps if fps else 0.0
        times = [t for t in times if t_from - half <= t < t_to - half]
    out = {k: v[k] for k in ("width", "height", "codec")}
    out.update(
        {"frames": len(times), "first": times[0] if times else None, "last": times[-1] if times else None}
    )
    return out


@dataclass
class Report:
    errors: list[str] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    checked: dict[str, int] = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return not self.errors


def _arrow_ok(typ: Any, f: dict[str, Any]) -> bool:
    import pyarrow as pa

    dtype = f["dtype"]
    want = {"float32": pa.float32(), "float64": pa.float64(), "int64": pa.int64(), "bool": pa.bool_()}.get(
        dtype
    )
    shape = list(f["shape"])
    size = int(np.prod(shape))
    if pa.types.is_fixed_size_list(typ) or pa.types.is_list(typ):
        if pa.types.is_fixed_size_list(typ) and typ.list_size != size:
            return False
        return want is None or typ.value_type == want
    return size == 1 and (want is None or typ == want)


def validate(root: str | Path, decode_videos: bool = True, max_errors: int = 50) -> Report:
    """Check a dataset; every problem found is one line in ``Report.errors``."""
    rep = Report()
    try:
        ds = Dataset(root)
    except NoDataset as exc:
        rep.errors.append(str(exc))
        return rep
    except (OSError, ValueError, KeyError) as exc:
        rep.errors.append(f"cannot read the dataset: {exc}")
        return rep
    if layout.pending_commit(ds.root):
        rep.errors.append(
            f"an episode's commit was interrupted ({layout.JOURNAL} is there): `xrtk dataset recover "
            f"{ds.root}` (or the next recording into the folder) completes it"
        )
    _check_info(ds, rep)
    expect_from = 0
    sums: dict[str, list] = {}
    files = _Files()
    for i, ep in enumerate(ds.episodes):
        if len(rep.errors) >= max_errors:
            rep.errors.append("too many errors; stopping")
            break
        _check_episode_rows(ds, ep, i, expect_from, sums, files, rep)
        _check_videos(ds, ep, decode_videos, files, rep)
        expect_from += ep.length
    rep.checked = {"episodes": len(ds.episodes), "frames": ds.total_frames, "videos": len(ds.video_keys)}
    _check_packed_rows(ds, rep)
    _check_stats(ds, sums, rep)
    _check_strays(ds, rep)
    return rep


class _Files:
    """What validate reads once per file of a packed dataset: data schemas, video packet times."""

    def __init__(self) -> None:
        self.schemas: dict[Path, Any] = {}
        self.videos: dict[Path, dict[str, Any]] = {}

    def schema(self, path: Path) -> Any:
        import pyarrow.parquet as pq

        if path not in self.schemas:
            self.schemas[path] = pq.read_schema(path)
        return self.schemas[path]

    def video(self, path: Path) -> dict[str, Any]:
        if path not in self.videos:
            self.videos[path] = _video_times(path)
        return self.videos[path]


def _check_packed_rows(ds: Dataset, rep: Report) -> None:
    """Each data file holds the rows of the episodes that point to it, and no others."""
    import pyarrow.parquet as pq

    if ds.version != "v3.0":
        return
    expected: dict[Path, list[int]] = {}
    for ep in ds.episodes:
        expected.setdefault(ep.data, []).append(ep.index)
    for path, indices in expected.items():
        if not path.exists():
            continue
        held = set(pq.read_table(path, columns=["episode_index"]).column(0).to_pylist())
        extra = sorted(held - set(indices))
        if extra:
            rep.errors.append(
                f"{path.relative_to(ds.root)} holds rows of episodes {extra[:5]} that point elsewhere or are not listed"
            )


def _check_info(ds: Dataset, rep: Report) -> None:
    info, err = ds.info, rep.errors.append
    for key in (
        "codebase_version",
        "fps",
        "features",
        "total_episodes",
        "total_frames",
        "total_tasks",
        "data_path",
        "chunks_size",
        "splits",
    ):
        if key not in info:
            err(f"meta/info.json: missing {key!r}")
    if ds.version not in ("v3.0", "v2.1"):
        err(f"meta/info.json: codebase_version {ds.version!r} (expected v3.0 or v2.1)")
    for key, f in ds.features.items():
        if not {"dtype", "shape"} <= set(f):
            err(f"feature {key}: needs dtype and shape")
        elif f["dtype"] == "video" and "info" not in f and ds.version == "v3.0":
            rep.warnings.append(f"feature {key}: no video info")
    for key in DEFAULT_FEATURES:
        if key not in ds.features:
            err(f"feature {key}: missing (every LeRobot dataset has it)")
    if info.get("total_episodes") != len(ds.episodes):
        err(f"info.json total_episodes {info.get('total_episodes')} but {len(ds.episodes)} episodes listed")
    if info.get("total_frames") != ds.total_frames:
        err(f"info.json total_frames {info.get('total_frames')} but the episodes hold {ds.total_frames}")
    if info.get("total_tasks") != len(ds.tasks):
        err(f"info.json total_tasks {info.get('total_tasks')} but {len(ds.tasks)} tasks listed")


def _check_episode_rows(
    ds: Dataset, ep: EpisodeRef, i: int, expect_from: int, sums: dict[str, list], files: _Files, rep: Report
) -> None:
    """The episode's metadata and parquet rows; adds its column sums to ``sums`` (for the stats check)."""
    where, err = f"episode {ep.index}", rep.errors.append
    if ep.index != i:
        err(f"{where}: episode_index out of order (expected {i})")
    for t in ep.tasks:
        if t not in ds.tasks:
            err(f"{where}: task {t!r} is not in the tasks file")
    if ep.from_index is not None and ep.from_index != expect_from:
        err(f"{where}: dataset_from_index {ep.from_index}, expected {expect_from}")
    if not ep.data.exists():
        err(f"{where}: data file {ep.data.relative_to(ds.root)} is missing")
        return
    row_features = {k: f for k, f in ds.features.items() if f.get("dtype") not in ("video", "image")}
    schema = {f.name: f.type for f in files.schema(ep.data)}
    for key, f in row_features.items():
        if key not in schema:
            err(f"{where}: column {key} missing from {ep.data.name}")
        elif not _arrow_ok(schema[key], f):
            err(f"{where}: column {key} has type {schema[key]}, feature says {f['dtype']} {f['shape']}")
    for name in schema:
        if name not in ds.features:
            err(f"{where}: column {name} is not a declared feature")
    data = table_to_numpy(episode_table(ep))
    _check_indices(ds, ep, data, expect_from, rep)
    n = len(data["frame_index"])
    for key, f in row_features.items():
        if key in data and f["dtype"] in ("float32", "float64", "int64") and key not in ("index",):
            a = np.asarray(data[key], dtype=np.float64).reshape(n, -1)
            if f["dtype"].startswith("float") and not np.isfinite(a).all():
                err(f"{where}: {key} holds NaN or inf")
            s = sums.setdefault(key, [0, 0.0])
            s[0] += n
            s[1] = s[1] + a.sum(0)


def _check_indices(
    ds: Dataset, ep: EpisodeRef, data: dict[str, np.ndarray], expect_from: int, rep: Report
) -> None:
    where, err, fps = f"episode {ep.index}", rep.errors.append, ds.fps
    n = len(data["frame_index"])
    if n != ep.length:
        err(f"{where}: {n} rows, episodes metadata says {ep.length}")
    k = np.arange(n)
    if not np.array_equal(data["frame_index"], k):
        err(f"{where}: frame_index is not 0..{n - 1}")
    if not np.all(data["episode_index"] == ep.index):
        err(f"{where}: rows with another episode_index")
    if not np.array_equal(data["index"], expect_from + k):
        err(f"{where}: index is not contiguous from {expect_from}")
    dev = np.abs(data["timestamp"].astype(np.float64) - k / fps)
    if n and dev.max() > TOLERANCE_S:
        j = int(dev.argmax())
        err(
            f"{where}: timestamp of frame {j} is {data['timestamp'][j]:.6f} s, off the 1/{fps} s grid by "
            f"{dev[j]:.2e} s (tolerance {TOLERANCE_S})"
        )
    if not set(np.unique(data["task_index"]).tolist()) <= set(ds.tasks.values()):
        err(f"{where}: task_index not in the tasks file")


def _check_videos(ds: Dataset, ep: EpisodeRef, decode: bool, files: _Files, rep: Report) -> None:
    """The episode's frames of each video (its window [from_timestamp, to_timestamp) of a packed file)."""
    where, err, fps = f"episode {ep.index}", rep.errors.append, ds.fps
    for key, (path, t_from, t_to) in ep.videos.items():
        if not path.exists():
            err(f"{where}: video {path.relative_to(ds.root)} is missing")
            continue
        if not decode:
            continue
        try:
            whole = files.video(path)
        except Exception as exc:  # noqa: BLE001 - any demux failure is a broken file
            err(f"{where}: video {path.relative_to(ds.root)} cannot be read: {exc}")
            continue
        shape = ds.features[key]["shape"]
        v = _window(whole, t_from, None if ds.version == "v2.1" else t_to, fps)
        if v["frames"] != ep.length:
            err(f"{where}: video {key} has {v['frames']} frames, the parquet {ep.length} rows")
        if (v["height"], v["width"]) != (shape[0], shape[1]):
            err(f"{where}: video {key} is {v['width']}x{v['height']}, feature says {shape[1]}x{shape[0]}")
        if v["first"] is not None and (
            abs(v["first"] - t_from) > TOLERANCE_S or abs(v["last"] - (t_to - 1 / fps)) > TOLERANCE_S
        ):
            err(
                f"{where}: video {key} frames span {v['first']:.4f}..{v['last']:.4f} s, expected "
                f"{t_from:.4f}..{t_to - 1 / fps:.4f} s"
            )
        _check_video_start(rep, f"{where}: video {key}", path, t_from, fps)


#: an episode whose video starts with this many constant frames is flagged (the black-frame fault wrote 8-11)
START_FRAMES = 5
BLANK_RANGE = 8  # a decoded frame whose pixel values span at most this many levels is blank (one flat colour)
SAME_DIFF = 0.5  # mean |difference| (levels) under which two decoded frames count as the same picture


def video_start(path: Path, t_from: float = 0.0, fps: int = 50, limit: int = 0) -> dict[str, int]:
    """How a video (from ``t_from`` s) starts: ``blank`` leading blank frames, ``same`` leading frames equal to
    the first, ``decoded`` frames looked at (at most ``limit``, default one second), ``later_content``: 1 if a
    non-blank frame follows the blank ones."""
    import av

    limit = limit or fps
    out = {"blank": 0, "same": 0, "decoded": 0, "later_content": 0}
    first = None
    blank_run = same_run = True
    with av.open(str(path)) as c:
        if t_from > 0:  # an episode inside a packed file: from the keyframe before it
            s = c.streams.video[0]
            c.seek(max(int((t_from - 0.5 / fps) / s.time_base), 0), stream=s, backward=True, any_frame=False)
        for frame in c.decode(video=0):
            if frame.pts is not None and float(frame.pts * frame.time_base) < t_from - 0.5 / fps:
                continue
            img = frame.to_ndarray(format="rgb24")
            first = img if first is None else first
            out["decoded"] += 1
            blank = int(img.max()) - int(img.min()) <= BLANK_RANGE
            blank_run = blank_run and blank
            same_run = same_run and float(np.abs(img.astype(np.int16) - first).mean()) < SAME_DIFF
            out["blank"] += int(blank_run)
            out["same"] += int(same_run)
            if not blank and out["blank"]:
                out["later_content"] = 1
            if not (blank_run or same_run) or out["decoded"] >= limit:
                break
    return out


def _check_video_start(rep: Report, where: str, path: Path, t_from: float, fps: int) -> None:
    """Constant frames at an episode's start: frames written before the camera delivered a picture."""
    try:
        st = video_start(path, t_from, fps)
    except Exception:  # noqa: BLE001 - a broken file is reported by the frame count check
        return
    more = "+" if st["decoded"] >= fps else ""
    if st["blank"] >= START_FRAMES and st["later_content"]:
        rep.errors.append(
            f"{where} starts with {st['blank']} blank frames (one flat colour, then pictures): "
            "frames written before the camera delivered a picture"
        )
    elif st["same"] >= START_FRAMES:
        rep.warnings.append(
            f"{where}: the first {st['same']}{more} frames are the same picture (a camera that "
            "had not started, or froze?)"
        )


def _check_stats(ds: Dataset, sums: dict[str, list], rep: Report) -> None:
    if ds.version == "v2.1":
        p = ds.root / "meta/episodes_stats.jsonl"
        if not p.exists():
            rep.errors.append("meta/episodes_stats.jsonl is missing")
        return
    p = ds.root / layout.STATS_FILE
    if not p.exists():
        if ds.episodes:
            rep.errors.append("meta/stats.json is missing")
        return
    stats = json.loads(p.read_text(encoding="utf-8"))
    for key, f in ds.features.items():
        if key not in stats:
            rep.errors.append(f"meta/stats.json: no stats for {key}")
            continue
        st = stats[key]
        for name in ("min", "max", "mean", "std", "count"):
            if name not in st:
                rep.errors.append(f"meta/stats.json: {key} lacks {name}")
        if "mean" in st and f["dtype"] != "video":
            if np.size(st["mean"]) != int(np.prod(f["shape"])):
                rep.errors.append(
                    f"meta/stats.json: {key} mean has {np.size(st['mean'])} values, feature {f['shape']}"
                )
            elif key in sums and sums[key][0]:
                mean = np.asarray(sums[key][1]) / sums[key][0]
                if not np.allclose(
                    mean, np.asarray(st["mean"], dtype=np.float64).reshape(-1), rtol=1e-4, atol=1e-4
                ):
                    rep.errors.append(f"meta/stats.json: {key} mean disagrees with the data")
        if "count" in st and f["dtype"] != "video" and st["count"][0] != ds.total_frames:
            rep.errors.append(
                f"meta/stats.json: {key} count {st['count'][0]}, the dataset has {ds.total_frames} frames"
            )


def _check_strays(ds: Dataset, rep: Report) -> None:
    known = {e.data.resolve() for e in ds.episodes} | {
        v[0].resolve() for e in ds.episodes for v in e.videos.values()
    }
    for sub in ("data", "videos"):
        base = ds.root / sub
        if base.exists():
            for p in base.rglob("*"):
                if p.is_file() and p.resolve() not in known:
                    rep.warnings.append(
                        f"{p.relative_to(ds.root)}: not part of any episode (left by an interrupted "
                        "recording; the next recording into this folder removes it)"
                    )


def describe(root: str | Path, episodes: int = 20) -> str:
    """The text ``xrtk dataset info`` prints."""
    ds = Dataset(root)
    lines = [
        f"{ds.root}: LeRobotDataset {ds.version}, robot {ds.info.get('robot_type') or '-'}, {ds.fps} fps",
        (
            f"  episodes {len(ds.episodes)}, frames {ds.total_frames} ({ds.total_frames / ds.fps:.1f} s), "
            f"tasks {len(ds.tasks)}, cameras {', '.join(ds.video_keys) or '-'}"
        ),
        "  features:",
    ]
    for key, f in ds.features.items():
        extra = ""
        if f["dtype"] == "video":
            vi = f.get("info", {})
            extra = f"  {vi.get('video.codec', '?')} {vi.get('video.pix_fmt', '')}"
        names = f.get("names")
        if f["dtype"] != "video" and isinstance(names, list) and names and len(names) <= 8:
            extra = "  " + ", ".join(map(str, names))
        lines.append(f"    {key:<32} {f['dtype']:<8} {list(f['shape'])!s:<14}{extra}")
    if ds.tasks:
        lines.append("  tasks:")
        for t, i in sorted(ds.tasks.items(), key=lambda kv: kv[1]):
            lines.append(f"    {i}: {t}")
    lines.append("  episodes:")
    for e in ds.episodes[:episodes]:
        x = e.extra
        more = ""
        if x:
            more = (
                f"  dropped {x.get('xrtk/dropped_frames', 0)}, tracking lost {x.get('xrtk/tracking_lost_frames', 0)}"
                + (", interrupted" if x.get("xrtk/interrupted") else "")
            )
        lines.append(
            f"    {e.index:>5}  {e.length:>6} frames {e.length / ds.fps:7.1f} s  {'; '.join(e.tasks)}{more}"
        )
    if len(ds.episodes) > episodes:
        lines.append(f"    ... {len(ds.episodes) - episodes} more")
    return "\n".join(lines)
