"""What ``xrtk dataset view`` shows, read from a dataset: one episode's rows, plots, videos and the playback clock.

Reads through :class:`xrtk.plugins.lerobot.check.Dataset` (v3.0 as xrtk writes it and v2.1
exports alike), so there is one reader of the folder layout. Nothing here touches viser: the
viewer (:mod:`xrtk.plugins.console.viewer`) draws what these objects compute, and the tests check
them without a browser.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from xrtk.errors import XrtkError
from xrtk.plugins.lerobot import layout
from xrtk.plugins.lerobot.features import BASE_NAMES

STATE, ACTION = "observation.state", "action"
#: the XR columns the viewer plots and draws (those present in the dataset are read)
XR_COLUMNS = (
    "xr.head.pose",
    "xr.left.pose",
    "xr.right.pose",
    "xr.left.inputs",
    "xr.right.inputs",
    "xr.status",
    "xr.time",
)
#: section -> its present flag's column in xr.status (features.XR_STATUS); an absent section is not plotted
PRESENT = {"head": 0, "left": 1, "right": 2}
GRIP, TRIGGER = 3, 4  # columns of xr.<side>.inputs (features.CONTROLLER_INPUTS)


@dataclass(frozen=True)
class Plot:
    """One plot: ``values`` (N, len(names)) over the episode's frames."""

    title: str
    names: tuple[str, ...]
    values: np.ndarray


#: at most this many points per plot line are sent to the page (a long episode is sampled evenly)
PLOT_POINTS = 2000


def plot_points(p: Plot, fps: int, limit: int = PLOT_POINTS) -> tuple[np.ndarray, np.ndarray]:
    """The times (s) and values (float32; NaN where not finite) of ``p`` to draw: every frame, or every
    k-th frame of a long episode so that at most ``limit`` are sent."""
    step = max(1, math.ceil(len(p.values) / limit))
    values = p.values[::step].astype(np.float32)
    values[~np.isfinite(values)] = np.nan
    return (np.arange(0, len(p.values), step) / fps).astype(np.float32), values


@dataclass(frozen=True)
class VideoRef:
    """One camera's video of an episode: frames start at ``t_from`` s of ``path``."""

    name: str
    path: Path
    t_from: float


@dataclass
class Episode:
    """One episode as the viewer needs it (vectors as (N, d) float arrays)."""

    index: int
    length: int
    fps: int
    task: str
    names: tuple[str, ...]  # the joint names of state and action
    state: np.ndarray
    action: np.ndarray | None
    xr: dict[str, np.ndarray] = field(default_factory=dict)
    videos: tuple[VideoRef, ...] = ()

    @property
    def duration_s(self) -> float:
        return self.length / self.fps

    def frame_at(self, t: float) -> int:
        """The frame shown at episode time ``t`` s: the last one whose timestamp (k / fps) is not after ``t``."""
        return min(max(math.floor(t * self.fps + 1e-6), 0), self.length - 1)

    def base_path(self) -> np.ndarray | None:
        """(N, 3) x, y (m) and yaw (rad) of a mobile base at each frame, integrated from the recorded
        ``base_vx, base_vy, base_wz`` (base frame; the midpoint heading, as the kinematic backend
        integrates it) from the origin at frame 0; None when the state holds no base."""
        if not all(n in self.names for n in BASE_NAMES):
            return None
        v = np.nan_to_num(self.state[:, [self.names.index(n) for n in BASE_NAMES]])
        dt = 1.0 / self.fps
        out = np.zeros((self.length, 3))
        pose = np.zeros(3)
        for k in range(self.length):
            out[k] = pose
            yaw = pose[2] + 0.5 * v[k, 2] * dt
            c, s = math.cos(yaw), math.sin(yaw)
            pose = pose + np.array([c * v[k, 0] - s * v[k, 1], s * v[k, 0] + c * v[k, 1], v[k, 2]]) * dt
        return out

    def present(self, section: str, values: np.ndarray) -> np.ndarray:
        """``values`` (one per frame) with NaN at the frames where the XR ``section`` was absent."""
        out = np.asarray(values, dtype=np.float64).copy()
        status = self.xr.get("xr.status")
        if status is not None:
            out[status[:, PRESENT[section]] == 0] = np.nan
        return out

    def plots(self) -> list[Plot]:
        """State, action and the recorded XR stream (what was recorded of it)."""
        out = [Plot("observation.state", self.names, self.state)]
        if self.action is not None:
            out.append(Plot("action", self.names, self.action))
        xr = self.xr
        pos = [
            (f"{s}.{c}", self.present(s, xr[f"xr.{s}.pose"][:, i]))
            for s in ("left", "right")
            if f"xr.{s}.pose" in xr
            for i, c in enumerate("xyz")
        ]
        if pos:
            out.append(Plot("XR controllers, position (m, headset frame)", *_columns(pos)))
        if "xr.head.pose" in xr:
            out.append(
                Plot(
                    "XR head, position (m, headset frame)",
                    *_columns(
                        [
                            (f"head.{c}", self.present("head", xr["xr.head.pose"][:, i]))
                            for i, c in enumerate("xyz")
                        ]
                    ),
                )
            )
        inputs = [
            (f"{s}.{n}", self.present(s, xr[f"xr.{s}.inputs"][:, i]))
            for s in ("left", "right")
            if f"xr.{s}.inputs" in xr
            for n, i in (("grip", GRIP), ("trigger", TRIGGER))
        ]
        if inputs:
            out.append(Plot("XR grip and trigger", *_columns(inputs)))
        if "xr.time" in xr:
            age = xr["xr.time"][:, 1].astype(np.float64)
            age[age < 0] = np.nan  # -1: no XR data at that frame
            out.append(Plot("XR frame age at the tick (ms)", ("age",), (age / 1000.0)[:, None]))
        return out


def _columns(pairs: list[tuple[str, np.ndarray]]) -> tuple[tuple[str, ...], np.ndarray]:
    return tuple(n for n, _ in pairs), np.stack([np.asarray(v, dtype=np.float64) for _, v in pairs], axis=1)


def xrtk_meta(ds: Any) -> dict[str, Any]:
    """``meta/xrtk.json`` (what xrtk recorded the dataset with; {} when absent or unreadable)."""
    try:
        meta = json.loads((ds.root / layout.XRTK_FILE).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return {}
    return meta if isinstance(meta, dict) else {}


def recorded_robot(ds: Any) -> str:
    """The robot a dataset was recorded with: ``meta/xrtk.json`` ``robot``, else info.json ``robot_type`` ("" if neither)."""
    return str(xrtk_meta(ds).get("robot") or ds.info.get("robot_type") or "")


def feature_names(feature: dict[str, Any], size: int, prefix: str) -> tuple[str, ...]:
    """A vector feature's element names (LeRobot writes a list, some writers ``{"motors": [...]}``), else
    ``prefix_0 ...``."""
    names = feature.get("names")
    if isinstance(names, dict):
        names = next(iter(names.values()), None)
    if isinstance(names, list) and len(names) == size:
        return tuple(str(n) for n in names)
    return tuple(f"{prefix}_{i}" for i in range(size))


def load_episode(ds: Any, k: int) -> Episode:
    """Episode ``k`` of the dataset ``ds`` (a check.Dataset); XrtkError for an index it does not have or a
    dataset without ``observation.state``."""
    n = len(ds.episodes)
    if not 0 <= k < n:
        have = f"episodes 0..{n - 1}" if n else "no episodes"
        raise XrtkError(f"{ds.root} has {have}; no episode {k}")
    if STATE not in ds.features:
        raise XrtkError(f"{ds.root}: no observation.state feature; nothing to replay")
    ep = ds.episodes[k]
    cols = [c for c in (STATE, ACTION, *XR_COLUMNS) if c in ds.features]
    data = ds.read_episode(ep, columns=[*cols, "episode_index"])
    names = feature_names(ds.features[STATE], data[STATE].shape[1], "state")
    action = data.get(ACTION)
    if action is not None:
        have = feature_names(ds.features[ACTION], action.shape[1], "state")
        if have != names:
            action = _by_name(action, list(have), names)
    videos = tuple(
        VideoRef(key.removeprefix("observation.images."), path, t_from)
        for key, (path, t_from, _t_to) in ep.videos.items()
    )
    return Episode(
        ep.index,
        ep.length,
        ds.fps,
        ep.tasks[0] if ep.tasks else "",
        names,
        np.asarray(data[STATE], dtype=np.float64),
        None if action is None else np.asarray(action, dtype=np.float64),
        {c: np.asarray(data[c]) for c in XR_COLUMNS if c in data},
        videos,
    )


def _by_name(values: np.ndarray, have: list[str], want: tuple[str, ...]) -> np.ndarray:
    """``values`` (N, len(have)) rearranged over ``want`` (NaN where ``have`` lacks a name)."""
    out = np.full((len(values), len(want)), np.nan)
    for i, name in enumerate(want):
        if name in have:
            out[:, i] = values[:, have.index(name)]
    return out


class JointMatch:
    """Maps dataset vectors (over the dataset's joint names) onto a robot model's joints, by name.

    Joints of the model that the dataset does not name stay at ``rest`` (the model's home).
    """

    def __init__(self, dataset_names: tuple[str, ...], model_names: tuple[str, ...], rest: np.ndarray):
        self.model_names = model_names
        self.rest = np.asarray(rest, dtype=np.float64)
        pairs = [(i, dataset_names.index(m)) for i, m in enumerate(model_names) if m in dataset_names]
        self.model_idx = np.array([i for i, _ in pairs], dtype=np.intp)
        self.data_idx = np.array([j for _, j in pairs], dtype=np.intp)
        self.missing = tuple(m for m in model_names if m not in dataset_names)

    @property
    def matched(self) -> int:
        return len(self.model_idx)

    def vector(self, row: np.ndarray) -> np.ndarray:
        """A joint vector over the model's joints from one dataset row (NaN entries keep the rest value)."""
        q = self.rest.copy()
        v = np.asarray(row, dtype=np.float64)[self.data_idx]
        ok = np.isfinite(v)
        q[self.model_idx[ok]] = v[ok]
        return q


class Playback:
    """Play / pause / scrub over an episode of ``duration_s`` seconds, on a clock the caller passes in.

    ``time(now)`` is the episode time shown at clock reading ``now`` (s): it advances at ``speed``
    while playing and stops at the end (or starts over with ``loop``).
    """

    def __init__(self, duration_s: float, speed: float = 1.0, loop: bool = False):
        self.duration_s = max(float(duration_s), 0.0)
        self.speed = speed
        self.loop = loop
        self.playing = False
        self._t = 0.0  # episode time at clock reading _since (while playing) or the paused time
        self._since = 0.0

    def time(self, now: float) -> float:
        if not self.playing:
            return self._t
        t = self._t + (now - self._since) * self.speed
        if t < self.duration_s:
            return t
        if self.loop and self.duration_s > 0:
            return t % self.duration_s
        self.playing, self._t = False, self.duration_s
        return self._t

    def play(self, now: float) -> None:
        if self.playing:
            return
        if self._t >= self.duration_s:  # at the end: play from the start
            self._t = 0.0
        self.playing, self._since = True, now

    def pause(self, now: float) -> None:
        self._t, self.playing = self.time(now), False

    def seek(self, t: float, now: float) -> None:
        """Jump to episode time ``t`` (clamped); playing goes on from there."""
        self._t, self._since = min(max(float(t), 0.0), self.duration_s), now

    def set_speed(self, speed: float, now: float) -> None:
        self._t, self._since, self.speed = self.time(now), now, float(speed)


class VideoReader:
    """Decodes frame ``k`` of one camera's episode video (PyAV): sequentially while playing forward, by a
    seek to the keyframe before it otherwise. Not thread-safe: one reader per thread."""

    AHEAD = 25  # frames: a jump forward further than this seeks instead of decoding through

    def __init__(self, ref: VideoRef, fps: int):
        import av

        self.ref, self.fps = ref, fps
        self._c = av.open(str(ref.path))
        self._s = self._c.streams.video[0]
        self._frames: Any = None
        self._k = -1  # index of the last decoded frame (-1: none)
        self._img: np.ndarray | None = None

    def frame(self, k: int) -> np.ndarray | None:
        """RGB (h, w, 3) of episode frame ``k`` (the last decoded frame if the file ends before it)."""
        if k == self._k and self._img is not None:
            return self._img
        if self._frames is None or k < self._k or k > self._k + self.AHEAD:
            self._seek(k)
        last = None
        for f in self._frames:
            fk = self._index(f)
            if fk < k:
                last = (fk, f)
                continue
            self._k, self._img = fk, f.to_ndarray(format="rgb24")
            return self._img
        if last is not None:  # the file ends before frame k: its last frame
            self._k, self._img = last[0], last[1].to_ndarray(format="rgb24")
        self._frames = None  # the end of the file: seek again next time
        return self._img

    def _index(self, f: Any) -> int:
        """The episode frame index of a decoded frame (by its time; the next one if it has none)."""
        if f.pts is None:
            return self._k + 1
        return round((float(f.pts * f.time_base) - self.ref.t_from) * self.fps)

    def _seek(self, k: int) -> None:
        t = self.ref.t_from + k / self.fps
        self._c.seek(max(int(t / self._s.time_base), 0), stream=self._s, backward=True, any_frame=False)
        self._frames = self._c.decode(self._s)
        self._k = -1

    def close(self) -> None:
        self._c.close()
