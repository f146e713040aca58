"""The writer process: encodes camera frames to MP4, writes parquet and commits episodes.

It runs in its own process (spawned, niced) so encoding and disk I/O never hold the control
loop's GIL or wait on its thread. It receives small messages on a pipe and frame data through a
shared-memory ring (:class:`Ring`); it reports ``saved`` / ``discarded`` / ``error`` on a second
pipe. If the recording process dies (the pipe reaches EOF) the episode in progress is committed
with what has arrived (``xrtk/interrupted`` true), so even a kill -9 of xrtk keeps the data; if
the writer dies too (power loss), :func:`xrtk.plugins.lerobot.layout.recover` drops the partial
episode at the next start.
"""

from __future__ import annotations

import mmap
import os
import signal
import time
import traceback
from fractions import Fraction
from pathlib import Path
from typing import Any

import numpy as np
from xrtk.plugins.lerobot import layout
from xrtk.plugins.lerobot.features import DEFAULT_FEATURES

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
                rowi[off:off + size] = v
            else:
                rowf[off:off + size] = v


class Ring:
    """A file-backed shared-memory ring (``/dev/shm``): a header (consumed count) and ``nslots`` slots.

    A slot holds one frame: float64 row, int64 row, then one RGB image per camera. The producer
    (recorder process) writes slots in order; the writer process advances ``consumed`` when done.
    """

    def __init__(self, path: str, nslots: int, nf: int, ni: int, shapes: list[tuple[int, int]], create: bool):
        self.path, self.nslots, self.nf, self.ni, self.shapes = path, nslots, nf, ni, [tuple(s) for s in shapes]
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

    def spec(self) -> tuple:
        return (self.path, self.nslots, self.nf, self.ni, self.shapes)

    def _base(self, slot: int) -> int:
        return HEADER + (slot % self.nslots) * self.slot_bytes

    def rowf(self, slot: int) -> np.ndarray:
        b = self._base(slot)
        return self.buf[b:b + 8 * self.nf].view(np.float64)

    def rowi(self, slot: int) -> np.ndarray:
        b = self._base(slot) + 8 * self.nf
        return self.buf[b:b + 8 * self.ni].view(np.int64)

    def image(self, slot: int, cam: int) -> np.ndarray:
        b = self._base(slot) + self.row_bytes + sum(self.img_sizes[:cam])
        h, w = self.shapes[cam]
        return self.buf[b:b + self.img_sizes[cam]].reshape(h, w, 3)

    def close(self) -> None:
        self.buf = self.consumed = None  # type: ignore[assignment]
        try:
            self.mm.close()
        except BufferError:
            pass


class VideoEncoder:
    """One MP4 stream: RGB frames in, pts = frame index, time base 1/fps."""

    def __init__(self, path: Path, height: int, width: int, fps: int, codec: str, crf: int, gop: int, preset: str):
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
            except Exception:  # noqa: BLE001, S110 - it is broken already
                pass
            return
        try:
            for pkt in self.stream.encode(None):
                c.mux(pkt)
        finally:
            c.close()


class EpisodeInProgress:
    def __init__(self, index: int, task: str, from_index: int, started_unix: float):
        self.index, self.task, self.from_index, self.started_unix = index, task, from_index, started_unix
        self.rows_f: list[np.ndarray] = []
        self.rows_i: list[np.ndarray] = []
        self.encoders: dict[str, VideoEncoder] = {}
        self.last_images: list[np.ndarray | None] = []
        self.hist: dict[str, np.ndarray] = {}
        self.hist_frames: dict[str, int] = {}
        self.gap_frames = 0
        self.image_drops = 0

    @property
    def length(self) -> int:
        return len(self.rows_f)


class DatasetWriter:
    """Appends episodes to one dataset (in the writer process; also usable in-process for tests/tools)."""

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

    # -- episode lifecycle -----------------------------------------------------------------------
    def start(self, task: str) -> int:
        if self.ep is not None:
            self.discard()
        index = len(self.episodes)
        from_index = int(sum(e["length"] for e in self.episodes))
        self.ep = EpisodeInProgress(index, task, from_index, time.time())
        ep = self.ep
        ep.last_images = [None] * len(self.cameras)
        for key in self.cameras:
            h, w, _ = self.features[key]["shape"]
            path = layout.video_path(self.root, key, index)
            path.parent.mkdir(parents=True, exist_ok=True)
            v = self.cfg["video"]
            ep.encoders[key] = VideoEncoder(layout.tmp_path(path), h, w, self.fps, v["codec"], v["crf"], v["gop"],
                                            v["preset"])
            ep.hist[key] = np.zeros((3, 256), dtype=np.int64)
            ep.hist_frames[key] = 0
        return index

    def frame(self, k: int, n: int, rowf: np.ndarray, rowi: np.ndarray, images: list[np.ndarray | None]) -> None:
        """Frames ``k .. k+n-1`` of the episode all hold this sample; a gap before ``k`` repeats the last frame."""
        ep = self.ep
        if ep is None:
            return
        gap = k - ep.length
        if gap > 0 and ep.length:
            ep.gap_frames += gap
            for _ in range(gap):
                self._append(ep.rows_f[-1], ep.rows_i[-1], [None] * len(self.cameras))
        rowf = np.array(rowf, dtype=np.float64)
        rowi = np.array(rowi, dtype=np.int64)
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
            if img is None:
                img = ep.last_images[c]
                if img is None:
                    h, w, _ = self.features[key]["shape"]
                    img = np.zeros((h, w, 3), dtype=np.uint8)
            else:
                ep.last_images[c] = img = np.array(img, copy=True)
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
            except Exception:  # noqa: BLE001, S110 - discarding anyway
                pass
            try:
                enc.path.unlink()
            except OSError:
                pass

    def end(self, counters: dict[str, Any], min_frames: int = 1) -> dict[str, Any]:
        """Commit the episode in progress; returns what was saved (or why not)."""
        ep = self.ep
        if ep is None:
            return {"saved": False, "reason": "no episode in progress"}
        want = int(counters.get("frames", 0))
        if ep.length and want > ep.length:  # the last frames never arrived: keep the grid complete
            ep.gap_frames += want - ep.length
            for _ in range(want - ep.length):
                self._append(ep.rows_f[-1], ep.rows_i[-1], [None] * len(self.cameras))
        n = ep.length
        if n < max(1, min_frames):
            self.discard()
            return {"saved": False, "reason": f"only {n} frames (min_frames {min_frames})", "episode_index": ep.index}
        try:
            return self._commit(ep, counters)
        except BaseException:
            self.discard()
            raise

    def _commit(self, ep: EpisodeInProgress, counters: dict[str, Any]) -> dict[str, Any]:
        import pyarrow as pa

        root, n, fps = self.root, ep.length, self.fps
        for key, enc in ep.encoders.items():
            enc.close()
            if enc.frames != n:
                raise RuntimeError(f"{key}: encoded {enc.frames} frames for {n} rows")
        for key, enc in ep.encoders.items():
            layout.commit_file(enc.path, layout.video_path(root, key, ep.index))
        ep.encoders = {}
        F = np.stack(ep.rows_f) if self.layout.nf else np.zeros((n, 0))
        I = np.stack(ep.rows_i) if self.layout.ni else np.zeros((n, 0), dtype=np.int64)
        if ep.task not in self.tasks:
            self.tasks[ep.task] = len(self.tasks)
        task_index = self.tasks[ep.task]
        cols: dict[str, Any] = {}
        stats: dict[str, dict[str, list]] = {}
        for key, dtype, size, off in self.layout.items:
            a = (I if dtype == "int64" else F)[:, off:off + size].astype(np.int64 if dtype == "int64" else np.float32)
            typ = pa.int64() if dtype == "int64" else pa.float32()
            cols[key] = pa.FixedSizeListArray.from_arrays(pa.array(a.reshape(-1), type=typ), size)
            stats[key] = layout.array_stats(a)
        k = np.arange(n, dtype=np.int64)
        defaults = {
            "timestamp": (k / fps).astype(np.float32),
            "frame_index": k,
            "episode_index": np.full(n, ep.index, dtype=np.int64),
            "index": ep.from_index + k,
            "task_index": np.full(n, task_index, dtype=np.int64),
        }
        for key, a in defaults.items():
            cols[key] = pa.array(a)
            stats[key] = layout.array_stats(a)
        for key in self.cameras:
            stats[key] = layout.histogram_stats(ep.hist[key], ep.hist_frames[key])
        layout.write_table_atomic(layout.data_path(root, ep.index), pa.table(cols))
        layout.write_table_atomic(root / layout.TASKS_FILE, layout.tasks_table(self.tasks))
        chunk, file = layout.location(ep.index)
        row: dict[str, Any] = {
            "episode_index": ep.index, "tasks": [ep.task], "length": n,
            "data/chunk_index": chunk, "data/file_index": file,
            "dataset_from_index": ep.from_index, "dataset_to_index": ep.from_index + n,
        }
        for key in self.cameras:
            row.update({f"videos/{key}/chunk_index": chunk, f"videos/{key}/file_index": file,
                        f"videos/{key}/from_timestamp": 0.0, f"videos/{key}/to_timestamp": n / fps})
        row.update({"meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0})
        row.update(layout.flatten_stats(stats))
        row.update({
            "xrtk/dropped_frames": ep.gap_frames + ep.image_drops,
            "xrtk/repeated_frames": int(counters.get("repeated_frames", 0)),
            "xrtk/tracking_lost_frames": int(counters.get("tracking_lost_frames", 0)),
            "xrtk/hand_tracking_lost_frames": int(counters.get("hand_tracking_lost_frames", 0)),
            "xrtk/missing_camera_frames": int(counters.get("missing_camera_frames", 0)),
            "xrtk/interrupted": bool(counters.get("interrupted", False)),
            "xrtk/start_time_unix": float(ep.started_unix),
        })
        episodes = self.episodes + [row]
        info = layout.make_info(self.features, fps, self.cfg.get("robot_type", ""), episodes, self.tasks)
        if not (root / layout.XRTK_FILE).exists() and self.cfg.get("xrtk_meta"):
            layout.write_json_atomic(root / layout.XRTK_FILE, self.cfg["xrtk_meta"])
        layout.write_json_atomic(root / layout.INFO_FILE, info)
        layout.write_table_atomic(root / layout.EPISODES_FILE, layout.episodes_table(episodes))  # commit point
        self.episodes = episodes
        self.ep = None
        layout.write_json_atomic(root / layout.STATS_FILE,
                                 layout.aggregate_stats([layout.unflatten_stats(e) for e in episodes]))
        return {"saved": True, "episode_index": ep.index, "length": n, "task": ep.task,
                "dropped_frames": row["xrtk/dropped_frames"]}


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


def writer_main(conn_in: Any, conn_out: Any, cfg: dict[str, Any]) -> None:
    """The writer process's entry point."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C goes to the recording process, which ends episodes
    _lower_priority(cfg)
    w: Any = DatasetWriter(cfg) if "features" in cfg else None
    failed = False
    counters: dict[str, Any] = {}
    while True:
        try:
            msg = conn_in.recv()
        except (EOFError, OSError):
            # the recording process died: keep what arrived
            if w is not None and w.ep is not None and not failed:
                try:
                    w.end({**counters, "interrupted": True}, cfg.get("min_frames", 1))
                except BaseException:  # noqa: BLE001 - nobody left to tell
                    w.discard()
            break
        kind = msg[0]
        try:
            if kind == "configure":
                cfg.update(msg[1])
                w = DatasetWriter(cfg)
                w.ring = Ring(*msg[2], create=False)
                try:
                    os.unlink(msg[2][0])
                except OSError:
                    pass
            elif w is None:
                if kind == "close":
                    conn_out.send(("closed", None))
                    break
                raise RuntimeError(f"writer got {kind!r} before it was configured")
            elif kind == "frame":
                if failed or w.ep is None:
                    if msg[3] is not None and w.ring is not None:
                        w.ring.consumed[0] = msg[3] + 1
                    continue
                _, k, n, slot = msg[:4]
                if slot is None:
                    w.ep.image_drops += 1
                    w.frame(k, n, msg[4], msg[5], [None] * len(w.cameras))
                else:
                    ring = w.ring
                    assert ring is not None
                    missing = msg[4]
                    imgs = [None if (missing >> c) & 1 else ring.image(slot, c) for c in range(len(w.cameras))]
                    w.frame(k, n, ring.rowf(slot), ring.rowi(slot), imgs)
                    ring.consumed[0] = slot + 1
            elif kind == "counters":
                counters = msg[1]
            elif kind == "start":
                failed = False
                counters = {}
                index = w.start(msg[1])
                conn_out.send(("started", index))
            elif kind == "end":
                counters = msg[1]
                result = w.end(counters, msg[2])
                conn_out.send(("saved" if result.get("saved") else "discarded", result))
            elif kind == "discard":
                index = w.ep.index if w.ep else None
                w.discard()
                conn_out.send(("discarded", {"episode_index": index, "reason": "discarded"}))
            elif kind == "close":
                w.discard()
                conn_out.send(("closed", None))
                break
        except BaseException as exc:  # noqa: BLE001 - report, stop recording, keep serving
            failed = True
            try:
                conn_out.send(("error", _describe(exc), traceback.format_exc(limit=3)))
            except OSError:
                break
            try:
                if w is not None:
                    w.discard()
            except BaseException:  # noqa: BLE001, S110 - the error is reported already
                pass
    if w is not None and w.ring is not None:
        w.ring.close()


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

    cfg = conn_in.recv()
    lock = None
    if cfg.get("lock"):
        import fcntl

        lock = open(cfg["lock"], "a+")  # noqa: SIM115 - held for the life of the process
        deadline = time.monotonic() + 10
        while True:
            try:
                fcntl.flock(lock.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
                break
            except OSError:
                if time.monotonic() > deadline:
                    conn_out.send(("error", f"cannot lock {cfg['lock']}", ""))
                    return 1
                time.sleep(0.01)
    conn_out.send(("ready", os.getpid()))
    writer_main(conn_in, conn_out, cfg)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
