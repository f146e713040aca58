"""The writer process: encodes camera frames to MP4, writes parquet and commits episodes.

It runs in its own process (spawned, niced) so encoding and disk I/O never hold the control
loop's GIL or wait on its thread. It receives small typed messages (:mod:`.messages`) on a pipe
and frame data through a shared-memory ring (:class:`Ring`); it answers ``Started`` / ``Saved`` /
``Discarded`` / ``Interrupted`` / ``WriteFailed`` on a second pipe. Each finished episode is packed
into the dataset's files (:mod:`.packing`) and committed through a journal (:class:`~.layout.Commit`).
If the recording process dies (the pipe reaches EOF) the episode in progress is committed with what
has arrived (``xrtk/interrupted`` true), so even a kill -9 of xrtk keeps the data; if the writer dies
too (power loss), :func:`xrtk.plugins.lerobot.layout.recover` completes a commit that reached its
journal and drops anything else unfinished at the next start.
"""

from __future__ import annotations

import mmap
import os
import queue
import signal
import threading
import time
import traceback
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path
from typing import Any

import numpy as np

from xrtk.plugins.lerobot import layout, packing
from xrtk.plugins.lerobot import messages as m
from xrtk.plugins.lerobot.features import DEFAULT_FEATURES
from xrtk.plugins.lerobot.messages import Discarded, RingSpec, Saved

HEADER = 64
CODECS = {"h264": "libx264", "hevc": "libx265", "av1": "libsvtav1"}


class RowLayout:
    """Where each non-video feature lives in a slot's float64 and int64 row vectors."""

    def __init__(self, features: dict[str, dict[str, Any]]):
        self.items: list[tuple[str, str, int, int]] = []  # key, dtype, size, offset (in its vector)
        nf = ni = 0
        for key, f in features.items():
            if f["dtype"] in ("video", "image") or key in DEFAULT_FEATURES:
                continue
            size = int(np.prod(f["shape"]))
            if f["dtype"] == "int64":
                self.items.append((key, "int64", size, ni))
                ni += size
            else:
                self.items.append((key, f["dtype"], size, nf))
                nf += size
        self.nf, self.ni = nf, ni

    def fill(self, rowf: np.ndarray, rowi: np.ndarray, values: dict[str, np.ndarray]) -> None:
        for key, dtype, size, off in self.items:
            v = values.get(key)
            if v is None:
                continue
            if dtype == "int64":
                rowi[off : off + size] = v
            else:
                rowf[off : off + size] = v


class Ring:
    """A file-backed shared-memory ring (``/dev/shm``): a header (consumed count, work count) and ``nslots`` slots.

    A slot holds one frame: float64 row, int64 row, then one RGB image per camera. The producer
    (recorder process) writes slots in order; the writer process advances ``consumed`` when done, and
    ``work`` at each step of an episode's commit (a long commit is progress too, for ``close()``).
    """

    def __init__(self, path: str, nslots: int, nf: int, ni: int, shapes: list[tuple[int, int]], create: bool):
        self.path, self.nslots, self.nf, self.ni = path, nslots, nf, ni
        self.shapes = tuple((int(h), int(w)) for h, w in shapes)
        self.img_sizes = [h * w * 3 for h, w in self.shapes]
        self.row_bytes = 8 * (nf + ni)
        self.slot_bytes = ((self.row_bytes + sum(self.img_sizes) + 63) // 64) * 64
        size = HEADER + nslots * self.slot_bytes
        if create:
            fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_EXCL, 0o600)
            os.ftruncate(fd, size)
        else:
            fd = os.open(path, os.O_RDWR)
        try:
            self.mm = mmap.mmap(fd, size)
        finally:
            os.close(fd)
        self.buf = np.frombuffer(self.mm, dtype=np.uint8)
        self.consumed = np.frombuffer(self.mm, dtype=np.int64, count=1, offset=0)
        self.work = np.frombuffer(self.mm, dtype=np.int64, count=1, offset=8)

    def spec(self) -> RingSpec:
        return RingSpec(self.path, self.nslots, self.nf, self.ni, self.shapes)

    @classmethod
    def attach(cls, spec: RingSpec) -> Ring:
        """The ring another process created (the writer's side)."""
        return cls(spec.path, spec.nslots, spec.nf, spec.ni, list(spec.shapes), create=False)

    def _base(self, slot: int) -> int:
        return HEADER + (slot % self.nslots) * self.slot_bytes

    def rowf(self, slot: int) -> np.ndarray:
        b = self._base(slot)
        return self.buf[b : b + 8 * self.nf].view(np.float64)

    def rowi(self, slot: int) -> np.ndarray:
        b = self._base(slot) + 8 * self.nf
        return self.buf[b : b + 8 * self.ni].view(np.int64)

    def image(self, slot: int, cam: int) -> np.ndarray:
        b = self._base(slot) + self.row_bytes + sum(self.img_sizes[:cam])
        h, w = self.shapes[cam]
        return self.buf[b : b + self.img_sizes[cam]].reshape(h, w, 3)

    def close(self) -> None:
        self.buf = self.consumed = self.work = None  # type: ignore[assignment]
        try:
            self.mm.close()
        except BufferError:
            pass


class VideoEncoder:
    """One MP4 stream: RGB frames in, pts = frame index, time base 1/fps."""

    def __init__(
        self, path: Path, height: int, width: int, fps: int, codec: str, crf: int, gop: int, preset: str
    ):
        import av

        self.path = path
        self.container = av.open(str(path), mode="w", format="mp4")
        s = self.container.add_stream(CODECS.get(codec, codec), rate=fps)
        s.width, s.height, s.pix_fmt = width, height, "yuv420p"
        s.codec_context.time_base = Fraction(1, fps)
        opts = {"crf": str(crf), "g": str(gop)}
        if codec == "h264" or codec == "hevc":
            opts.update({"preset": preset, "threads": "1"})
            if codec == "h264":
                opts["bf"] = "0"
            else:
                opts["x265-params"] = "log-level=error"
        elif codec == "av1":
            opts.update({"preset": preset, "svtav1-params": "lp=1"})
        s.options = opts
        self.stream = s
        self.frames = 0
        self.broken = False

    def add(self, rgb: np.ndarray) -> None:
        import av
        import cv2

        yuv = cv2.cvtColor(rgb, cv2.COLOR_RGB2YUV_I420)
        f = av.VideoFrame.from_ndarray(yuv, format="yuv420p")
        f.pts = self.frames
        self.frames += 1
        try:
            for pkt in self.stream.encode(f):
                self.container.mux(pkt)
        except BaseException:
            self.broken = True
            raise

    def close(self) -> None:
        c, self.container = self.container, None
        if c is None:
            return
        if self.broken:  # flushing a muxer whose writes failed crashes libav: just close it
            try:
                c.close()
            except Exception:  # noqa: BLE001 - it is broken already
                pass
            return
        try:
            for pkt in self.stream.encode(None):
                c.mux(pkt)
        finally:
            c.close()


class EpisodeInProgress:
    def __init__(
        self, index: int, task: str, from_index: int, started_unix: float, cameras: int, gen: int = 0
    ):
        self.index, self.task, self.from_index, self.started_unix = index, task, from_index, started_unix
        self.gen = gen  # the recorder's number for this episode (echoed in replies)
        self.rows_f: list[np.ndarray] = []
        self.rows_i: list[np.ndarray] = []
        self.encoders: dict[str, VideoEncoder] = {}
        self.last_images: list[np.ndarray | None] = [None] * cameras
        self.pending: list[int] = [
            0
        ] * cameras  # frames waiting for the camera's first picture of the episode
        self.hist: dict[str, np.ndarray] = {}
        self.hist_frames: dict[str, int] = {}
        self.gap_frames = 0
        self.image_drops = 0

    @property
    def length(self) -> int:
        return len(self.rows_f)


@dataclass
class Finished:
    """An episode that has ended (its videos closed), waiting for :meth:`DatasetWriter.commit`."""

    ep: EpisodeInProgress
    counters: dict[str, Any]


class DatasetWriter:
    """Appends episodes to one dataset (in the writer process; also usable in-process for tests/tools).

    No frame is ever encoded that no camera produced: a grid point without a new picture repeats the
    previous one, and grid points before a camera's first picture of the episode (its images could not
    be handed over in time) are encoded as that first picture once it arrives.
    """

    def __init__(self, cfg: dict[str, Any]):
        self.cfg = cfg
        self.root = Path(cfg["root"])
        self.fps = int(cfg["fps"])
        self.features: dict[str, dict[str, Any]] = cfg["features"]
        self.cameras: list[str] = cfg["cameras"]  # video keys, ring order
        self.layout = RowLayout(self.features)
        self.episodes = layout.read_episodes(self.root)
        self.tasks = layout.read_tasks(self.root)
        self.ep: EpisodeInProgress | None = None
        self.ring: Ring | None = None
        self.stats_stride = max(1, self.fps // 10)
        self.bounds = packing.Bounds.of(cfg.get("packing"))
        self.committing = 0  # finished episodes not yet committed
        self._lock = threading.Lock()

    # -- episode lifecycle -----------------------------------------------------------------------
    def start(self, task: str, gen: int = 0) -> int:
        if self.ep is not None:
            self.discard()
        with self._lock:  # provisional (commit() fixes both): the episodes before it may still be committing
            index = len(self.episodes) + self.committing
        self.ep = ep = EpisodeInProgress(index, task, 0, time.time(), len(self.cameras), gen)
        for key in self.cameras:
            h, w, _ = self.features[key]["shape"]
            path = layout.staging_video(self.root, key, index)
            path.parent.mkdir(parents=True, exist_ok=True)
            v = self.cfg["video"]
            ep.encoders[key] = VideoEncoder(path, h, w, self.fps, v["codec"], v["crf"], v["gop"], v["preset"])
            ep.hist[key] = np.zeros((3, 256), dtype=np.int64)
            ep.hist_frames[key] = 0
        return index

    def frame(
        self, k: int, n: int, rowf: np.ndarray, rowi: np.ndarray, images: list[np.ndarray | None]
    ) -> None:
        """Frames ``k .. k+n-1`` of the episode all hold this sample; a gap before ``k`` repeats the last frame
        (or, before the episode's first frame, this one)."""
        ep = self.ep
        if ep is None:
            return
        rowf = np.array(rowf, dtype=np.float64)
        rowi = np.array(rowi, dtype=np.int64)
        gap = k - ep.length
        if gap > 0:
            ep.gap_frames += gap
            fill_f, fill_i = (ep.rows_f[-1], ep.rows_i[-1]) if ep.length else (rowf, rowi)
            for _ in range(gap):
                self._append(fill_f, fill_i, [None] * len(self.cameras))
        for j in range(n):
            self._append(rowf, rowi, images if j == 0 else [None] * len(self.cameras))

    def _append(self, rowf: np.ndarray, rowi: np.ndarray, images: list[np.ndarray | None]) -> None:
        ep = self.ep
        assert ep is not None
        i = ep.length
        ep.rows_f.append(rowf)
        ep.rows_i.append(rowi)
        for c, key in enumerate(self.cameras):
            img = images[c] if c < len(images) else None
            if img is not None:
                ep.last_images[c] = img = np.array(img, copy=True)
                for j in range(i - ep.pending[c], i):  # grid points that waited for this first picture
                    self._encode(ep, key, img, j)
                ep.pending[c] = 0
            elif ep.last_images[c] is None:
                ep.pending[c] += 1
                continue
            self._encode(ep, key, ep.last_images[c], i)

    def _encode(self, ep: EpisodeInProgress, key: str, img: np.ndarray, i: int) -> None:
        ep.encoders[key].add(img)
        if i % self.stats_stride == 0:
            small = img[::4, ::4].reshape(-1, 3)
            for ch in range(3):
                ep.hist[key][ch] += np.bincount(small[:, ch], minlength=256)
            ep.hist_frames[key] += 1

    def discard(self) -> None:
        ep, self.ep = self.ep, None
        if ep is None:
            return
        for enc in ep.encoders.values():
            try:
                enc.close()
            except Exception:  # noqa: BLE001 - discarding anyway
                pass
            try:
                enc.path.unlink()
            except OSError:
                pass

    def end(self, counters: dict[str, Any], min_frames: int = 1) -> Saved | Discarded:
        """Finish and commit the episode in progress, both in this thread; what was saved (or why not)."""
        done = self.finish(counters, min_frames)
        return done if isinstance(done, Discarded) else self.commit(done)

    def finish(self, counters: dict[str, Any], min_frames: int = 1) -> Finished | Discarded:
        """End the episode in progress (its last grid points, its videos closed), ready for :meth:`commit`,
        which may run on another thread while the next episode records; or why it is discarded."""
        ep = self.ep
        if ep is None:
            return Discarded("no episode in progress")
        want = int(counters.get("frames", 0))
        if ep.length and want > ep.length:  # the last frames never arrived: keep the grid complete
            ep.gap_frames += want - ep.length
            for _ in range(want - ep.length):
                self._append(ep.rows_f[-1], ep.rows_i[-1], [None] * len(self.cameras))
        n = ep.length
        blind = [key for c, key in enumerate(self.cameras) if ep.last_images[c] is None]
        reason = (
            f"only {n} frames (min_frames {min_frames})"
            if n < max(1, min_frames)
            else f"no picture of {', '.join(blind)} reached the writer"
            if blind
            else ""
        )
        if reason:
            self.discard()
            return Discarded(reason, ep.index, ep.gen)
        try:
            for key, enc in ep.encoders.items():
                enc.close()
                if enc.frames != ep.length:
                    raise RuntimeError(f"{key}: encoded {enc.frames} frames for {ep.length} rows")
        except BaseException:
            self.discard()
            raise
        self.ep = None
        with self._lock:
            self.committing += 1
        return Finished(ep, dict(counters))

    def commit(self, done: Finished) -> Saved:
        """Pack a finished episode into the dataset's files: new versions of each, committed together
        (:class:`~.layout.Commit`); a failure before the commit point leaves every file as it was.
        Episodes are committed in the order they finished (one thread at a time)."""
        commit = layout.Commit(self.root)
        try:
            return self._pack(done.ep, done.counters, commit)
        except BaseException:
            commit.abandon()
            for enc in done.ep.encoders.values():
                enc.path.unlink(missing_ok=True)
            raise
        finally:
            with self._lock:
                self.committing -= 1

    def _pack(self, ep: EpisodeInProgress, counters: dict[str, Any], commit: layout.Commit) -> Saved:
        """The episode's data, videos and row into new versions of the files, then the metadata; commit.
        Its index and first global index are fixed here (an earlier episode's commit may have failed)."""
        root = self.root
        ep.index = len(self.episodes)
        ep.from_index = int(sum(e["length"] for e in self.episodes))
        tasks = dict(self.tasks)
        if ep.task not in tasks:
            tasks[ep.task] = len(tasks)
            commit.write_table(root / layout.TASKS_FILE, layout.tasks_table(tasks))
        table, stats = self._columns(ep, tasks)
        counts = {
            **{c: int(counters.get(c, 0)) for c in layout.COUNTERS},
            "dropped_frames": ep.gap_frames + ep.image_drops,
        }
        interrupted = bool(counters.get("interrupted", False))
        data = self._pack_data(commit, table, ep.length)
        self._worked()
        videos: dict[str, Any] = {}
        for key, enc in ep.encoders.items():
            videos.update(self._pack_video(commit, key, enc.path, ep.length))
            self._worked()
        meta = packing.place_meta(root, self.episodes, self.bounds)
        row = self._episode_row(ep, data, videos, stats, meta, counts, interrupted)
        rows = [*packing.meta_rows_of(self.episodes, meta), row]
        commit.write_table(
            layout.episodes_file(root, meta.chunk_index, meta.file_index), layout.episodes_table(rows)
        )
        episodes = [*self.episodes, row]
        self._write_metadata(commit, episodes, tasks)
        self._worked()
        commit.commit()
        self.episodes, self.tasks = episodes, tasks
        ep.encoders = {}
        return Saved(ep.index, ep.length, ep.task, ep.gen, interrupted, counts)

    def _worked(self) -> None:
        """One step of a commit done: progress the recorder sees (its close() waits while there is some)."""
        if self.ring is not None and self.ring.work is not None:
            self.ring.work[0] += 1

    def _write_metadata(
        self, commit: layout.Commit, episodes: list[dict[str, Any]], tasks: dict[str, int]
    ) -> None:
        """info.json, stats.json (and xrtk.json the first time) as they are with ``episodes``."""
        root = self.root
        robot = self.cfg.get("robot_type", "")
        info = layout.make_info(self.features, self.fps, robot, episodes, tasks, self.bounds.as_dict())
        if not (root / layout.XRTK_FILE).exists() and self.cfg.get("xrtk_meta"):
            commit.write_json(root / layout.XRTK_FILE, self.cfg["xrtk_meta"])
        commit.write_json(root / layout.INFO_FILE, info)
        stats = layout.aggregate_stats([layout.unflatten_stats(e) for e in episodes])
        commit.write_json(root / layout.STATS_FILE, stats)

    def _pack_data(self, commit: layout.Commit, table: Any, frames: int) -> dict[str, int]:
        p = packing.place_data(self.root, self.episodes, frames, self.bounds)
        final = layout.data_file(self.root, p.chunk_index, p.file_index)
        packing.write_data(final if p.append else None, table, commit.path(final))
        return {"data/chunk_index": p.chunk_index, "data/file_index": p.file_index}

    def _pack_video(self, commit: layout.Commit, key: str, staged: Path, frames: int) -> dict[str, Any]:
        p, t_from = packing.place_video(self.root, key, self.episodes, staged, self.bounds)
        final = layout.video_file(self.root, key, p.chunk_index, p.file_index)
        if p.append:
            packing.concat_videos([final, staged], commit.path(final))
            staged.unlink()
        else:
            commit.add(staged, final)
        return {
            f"videos/{key}/chunk_index": p.chunk_index,
            f"videos/{key}/file_index": p.file_index,
            f"videos/{key}/from_timestamp": t_from,
            f"videos/{key}/to_timestamp": t_from + frames / self.fps,
        }

    def _columns(
        self, ep: EpisodeInProgress, tasks: dict[str, int]
    ) -> tuple[Any, dict[str, dict[str, list]]]:
        """The episode's data table (every non-video feature and LeRobot's defaults) and its stats."""
        import pyarrow as pa

        n = ep.length
        floats = np.stack(ep.rows_f) if self.layout.nf else np.zeros((n, 0))
        ints = np.stack(ep.rows_i) if self.layout.ni else np.zeros((n, 0), dtype=np.int64)
        cols: dict[str, Any] = {}
        stats: dict[str, dict[str, list]] = {}
        for key, dtype, size, off in self.layout.items:
            a = (ints if dtype == "int64" else floats)[:, off : off + size].astype(
                np.int64 if dtype == "int64" else np.float32
            )
            typ = pa.int64() if dtype == "int64" else pa.float32()
            cols[key] = pa.FixedSizeListArray.from_arrays(pa.array(a.reshape(-1), type=typ), size)
            stats[key] = layout.array_stats(a)
        k = np.arange(n, dtype=np.int64)
        defaults = {
            "timestamp": (k / self.fps).astype(np.float32),
            "frame_index": k,
            "episode_index": np.full(n, ep.index, dtype=np.int64),
            "index": ep.from_index + k,
            "task_index": np.full(n, tasks[ep.task], dtype=np.int64),
        }
        for key, a in defaults.items():
            cols[key] = pa.array(a)
            stats[key] = layout.array_stats(a)
        for key in self.cameras:
            stats[key] = layout.histogram_stats(ep.hist[key], ep.hist_frames[key])
        return pa.table(cols), {
            k: stats[k] for k in self.features if k in stats
        }  # in features order, as lerobot

    def _episode_row(
        self,
        ep: EpisodeInProgress,
        data: dict[str, int],
        videos: dict[str, Any],
        stats: dict[str, dict[str, list]],
        meta: packing.Placement,
        counts: dict[str, int],
        interrupted: bool,
    ) -> dict[str, Any]:
        """The episode's row of the episodes table: lerobot 0.4.4's columns in its order, then xrtk's counters."""
        return {
            "episode_index": ep.index,
            "tasks": [ep.task],
            "length": ep.length,
            **data,
            "dataset_from_index": ep.from_index,
            "dataset_to_index": ep.from_index + ep.length,
            **videos,
            **layout.flatten_stats(stats),
            "meta/episodes/chunk_index": meta.chunk_index,
            "meta/episodes/file_index": meta.file_index,
            **{f"xrtk/{c}": v for c, v in counts.items()},
            "xrtk/interrupted": interrupted,
            "xrtk/start_time_unix": float(ep.started_unix),
        }


def _describe(exc: BaseException) -> str:
    if isinstance(exc, OSError):
        where = f" ({exc.filename})" if getattr(exc, "filename", None) else ""
        return f"{exc.strerror or exc}{where}"
    return f"{type(exc).__name__}: {exc}"


def _lower_priority(cfg: dict[str, Any]) -> None:
    """Make encoding yield the CPU to the control loop at once: SCHED_IDLE where available, else nice."""
    policy = cfg.get("sched", "nice")
    if policy == "idle" and hasattr(os, "sched_setscheduler"):
        try:
            os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))
            return
        except OSError:
            pass
    try:
        os.nice(int(cfg.get("nice", 10)))
    except OSError:
        pass


class RecorderGone(Exception):
    """The reply pipe is closed: the recording process died."""


class Committer:
    """Commits finished episodes on its own thread, in the order they finished, while the next one
    records: appending to big packed files takes seconds, longer than the ring holds frames."""

    def __init__(self, commit: Any):
        self._commit = commit  # commit(writer, finished), never raises
        self._q: queue.Queue = queue.Queue()
        self._thread: threading.Thread | None = None

    def submit(self, w: DatasetWriter, done: Finished) -> None:
        if self._thread is None:
            self._thread = threading.Thread(target=self._run, name="xrtk-commit", daemon=True)
            self._thread.start()
        self._q.put((w, done))

    def drain(self) -> None:
        """Wait until every submitted episode is committed (or failed)."""
        self._q.join()

    def stop(self) -> None:
        if self._thread is not None:
            self._q.put(None)
            self._thread.join()
            self._thread = None

    def _run(self) -> None:
        while True:
            item = self._q.get()
            try:
                if item is None:
                    return
                self._commit(*item)
            finally:
                self._q.task_done()


class WriterServer:
    """Serves the recorder's messages (:mod:`.messages`) in the writer process, dispatching on their type.

    A finished episode is committed by a :class:`Committer` thread while the next one records; its
    ``Saved`` reply follows when the commit is done. A write that fails (``OSError``: full disk, I/O
    error) is reported as :class:`~.messages.WriteFailed` (the recorder stops recording; the episode is
    dropped). Any other exception ends only the episode in progress: it is committed with the frames
    that arrived (``xrtk/interrupted``) and reported as :class:`~.messages.Interrupted`; the next
    episode is served as usual.
    """

    def __init__(self, conn_out: Any, cfg: dict[str, Any]):
        self.out = conn_out
        self.cfg = cfg
        self.w: DatasetWriter | None = DatasetWriter(cfg) if "features" in cfg else None
        self.failed = False  # a write failed: frames are dropped until the next start
        self.counters: dict[str, Any] = {}
        self.committer = Committer(self._commit)
        self._send_lock = threading.Lock()
        self._handlers: dict[type, Any] = {
            m.Start: self._start,
            m.Frame: self._frame,
            m.FrameWithoutImages: self._frame_without_images,
            m.End: self._end,
            m.Discard: self._discard,
        }

    def handle(self, msg: m.ToWriter) -> bool:
        """Serve one message; False once the recorder sent :class:`~.messages.Close`. Raises RecorderGone."""
        try:
            return self._dispatch(msg)
        except RecorderGone:
            raise
        except OSError as exc:
            self.failed = True
            self._discard_quietly()
            self._reply(m.WriteFailed(_describe(exc), traceback.format_exc(limit=3)))
        except Exception as exc:  # noqa: BLE001 - ends this episode only
            self._reply(
                m.Interrupted(self._commit_interrupted(), _describe(exc), traceback.format_exc(limit=3))
            )
        return True

    def _reply(self, msg: m.Reply) -> None:
        try:
            with self._send_lock:
                self.out.send(msg)
        except OSError as exc:
            raise RecorderGone(str(exc)) from None

    def _commit(self, w: DatasetWriter, done: Finished) -> None:
        """On the committer thread: commit one finished episode and say how it went."""
        try:
            reply: m.Reply = w.commit(done)
        except OSError as exc:
            self.failed = True
            reply = m.WriteFailed(_describe(exc), traceback.format_exc(limit=3))
        except Exception as exc:  # noqa: BLE001 - ends this episode only
            lost = Discarded(f"cannot be saved: {_describe(exc)}", done.ep.index, done.ep.gen)
            reply = m.Interrupted(lost, _describe(exc), traceback.format_exc(limit=3))
        try:
            self._reply(reply)
        except RecorderGone:
            pass  # the recording process is gone; the episode is committed all the same

    def recording_process_gone(self) -> None:
        """The pipe to us reached EOF (the recording process died, or its packer did): keep what arrived."""
        self.committer.drain()
        if self.w is None or self.w.ep is None or self.failed:
            return
        try:
            self._reply(self._commit_interrupted())  # if anyone still listens
        except BaseException:  # noqa: BLE001 - nothing more can be done
            pass

    def close(self) -> None:
        self.committer.drain()
        self.committer.stop()
        if self.w is not None and self.w.ring is not None:
            self.w.ring.close()

    def _commit_interrupted(self) -> Saved | Discarded:
        """The episode in progress, committed now in this thread (after the ones finished before it)."""
        self.committer.drain()
        w = self.w
        if w is None or w.ep is None:
            return Discarded("no episode in progress")
        gen, index = w.ep.gen, w.ep.index
        try:
            return w.end({**self.counters, "frames": 0, "interrupted": True}, self.cfg.get("min_frames", 1))
        except Exception as exc:  # noqa: BLE001 - end() discarded it
            return Discarded(f"cannot be saved: {_describe(exc)}", index, gen)

    def _discard_quietly(self) -> None:
        try:
            if self.w is not None:
                self.w.discard()
        except Exception:  # noqa: BLE001 - the error is reported already
            pass

    def _dispatch(self, msg: m.ToWriter) -> bool:
        if isinstance(msg, m.Configure):
            self._configure(msg)
            return True
        if isinstance(msg, m.Close):
            self.committer.drain()
            if self.w is not None:
                self.w.discard()
            self._reply(m.Closed())
            return False
        handler = self._handlers.get(type(msg))
        if handler is None:
            raise RuntimeError(f"writer got an unknown message {type(msg).__name__}")
        if self.w is None:
            raise RuntimeError(f"writer got {type(msg).__name__} before it was configured")
        handler(self.w, msg)
        return True

    def _configure(self, msg: m.Configure) -> None:
        self.committer.drain()
        self.cfg.update({"features": msg.features, "cameras": msg.cameras, "xrtk_meta": msg.xrtk_meta})
        self.w = DatasetWriter(self.cfg)
        self.w.ring = Ring.attach(msg.ring)
        try:
            os.unlink(msg.ring.path)  # attached: the file is no longer needed (nothing is left on a crash)
        except OSError:
            pass

    def _start(self, w: DatasetWriter, msg: m.Start) -> None:
        self.failed = False
        self.counters = {}
        index = w.start(msg.task, msg.gen)
        self._reply(m.Started(index, msg.gen))

    def _end(self, w: DatasetWriter, msg: m.End) -> None:
        if w.ep is None:  # the episode already ended (interrupted, or a failed write)
            return
        if self.failed:  # a commit's write failed meanwhile: recording has stopped
            w.discard()
            return
        self.counters = msg.counters
        done = w.finish(self.counters, msg.min_frames)
        if isinstance(done, Discarded):
            self._reply(done)
        else:
            self.committer.submit(w, done)

    def _discard(self, w: DatasetWriter, msg: m.Discard) -> None:
        if w.ep is None:
            return
        index, gen = w.ep.index, w.ep.gen
        w.discard()
        self._reply(Discarded("discarded", index, gen))

    def _frame(self, w: DatasetWriter, msg: m.Frame) -> None:
        ring = w.ring
        assert ring is not None
        try:
            if self.failed or w.ep is None:
                return
            cams = range(len(w.cameras))
            imgs = [None if (msg.missing >> c) & 1 else ring.image(msg.slot, c) for c in cams]
            w.frame(msg.k, msg.n, ring.rowf(msg.slot), ring.rowi(msg.slot), imgs)
        finally:
            ring.consumed[0] = msg.slot + 1

    def _frame_without_images(self, w: DatasetWriter, msg: m.FrameWithoutImages) -> None:
        if self.failed or w.ep is None:
            return
        w.ep.image_drops += 1
        w.frame(msg.k, msg.n, msg.rowf, msg.rowi, [None] * len(w.cameras))


def writer_main(conn_in: Any, conn_out: Any, cfg: dict[str, Any]) -> None:
    """The writer process's loop: serve messages until :class:`~.messages.Close` or the pipe's EOF."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C goes to the recording process, which ends episodes
    _lower_priority(cfg)
    server = WriterServer(conn_out, cfg)
    try:
        while True:
            try:
                msg = conn_in.recv()
            except (EOFError, OSError):  # the recording process died
                server.recording_process_gone()
                break
            try:
                if not server.handle(msg):
                    break
            except RecorderGone:
                server.recording_process_gone()
                break
    finally:
        server.close()


def _take_lock(path: str) -> Any:
    """The dataset lock the recorder hands over (it releases it right after Setup); None if not within 10 s."""
    import fcntl

    lock = open(path, "a+")
    deadline = time.monotonic() + 10
    while True:
        try:
            fcntl.flock(lock.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
            return lock
        except OSError:
            if time.monotonic() > deadline:
                lock.close()
                return None
            time.sleep(0.01)


def main(argv: list[str] | None = None) -> int:
    """``python -m xrtk.plugins.lerobot.writer FD_IN FD_OUT``: the process the recorder starts."""
    import sys
    from multiprocessing.connection import Connection

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    os.environ.setdefault("SVT_LOG", "1")  # SVT-AV1: errors only
    args = sys.argv[1:] if argv is None else argv
    conn_in, conn_out = Connection(int(args[0]), writable=False), Connection(int(args[1]), readable=False)
    import av  # noqa: F401 - import before reporting ready, so the first episode does not wait for it
    import cv2  # noqa: F401
    import pyarrow.parquet  # noqa: F401

    setup = conn_in.recv()
    if not isinstance(setup, m.Setup):
        conn_out.send(m.WriteFailed(f"expected Setup first, got {type(setup).__name__}"))
        return 1
    cfg = setup.cfg
    lock = _take_lock(cfg["lock"]) if cfg.get("lock") else None
    if cfg.get("lock") and lock is None:
        conn_out.send(m.WriteFailed(f"cannot lock {cfg['lock']}"))
        return 1
    conn_out.send(m.Ready(os.getpid()))
    writer_main(conn_in, conn_out, cfg)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
