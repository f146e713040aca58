"""XR source ``lerobot-replay``: plays back the raw XR stream stored in a dataset episode.

Frame k of the episode is served from ``k / fps`` seconds after the first ``latest()`` call (scaled by
``speed``), so control modes see the operator's motion at the original timing. If ``start_when`` is
set (a callable; ``xrtk retarget`` sets it to "the recorder has begun its episode"), the clock starts
at the first ``latest()`` at which it returns true, and frame 0 is served (fresh) until then. After the last
frame the source stops updating (its frames go stale and the loop's watchdog holds the robot),
unless ``loop`` is set. An episode without XR data delivers nothing: the loop's start fails (``live``
is False). Used by ``xrtk retarget`` and usable in any pipeline as ``xr: {type: lerobot-replay}``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

from xrtk.errors import DeviceError
from xrtk.hookspecs import Plugin, hookimpl
from xrtk.interfaces import BuildContext, XRSource
from xrtk.settings import setting
from xrtk.types import XRFrame


@dataclass
class DatasetReplaySettings:
    """Which recorded session to play back. ``root`` relative to the current directory."""

    root: str = setting("", "dataset folder recorded by the lerobot recorder")
    episode: int = setting(0, "episode index", min=0)
    speed: float = setting(1.0, "playback speed factor", min=0.01, max=100.0)
    loop: bool = setting(False, "start again after the last frame")

    def __post_init__(self) -> None:
        if not self.root:
            raise ValueError("root: the dataset to replay is required")


class DatasetReplaySource(XRSource):
    """Serves the XRFrames of one recorded episode on their original time grid.

    Not a person (``live`` False): if it has delivered no frame by the time the loop starts (an
    episode recorded without XR data), the start fails instead of the robot waiting for one.
    """

    live = False

    def __init__(self, settings: DatasetReplaySettings, ctx: BuildContext | None = None):
        self.s = settings
        self.rows: dict[str, Any] = {}
        self.length = 0
        self.fps = 0
        self.task = ""
        self._t0 = 0
        self._k = -1
        self._frame: XRFrame | None = None
        self.frames = 0
        self.connected = False
        self.start_when: Any = None

    def connect(self) -> None:
        from xrtk.plugins.lerobot.check import Dataset, NoDataset

        try:
            ds = Dataset(self.s.root)
        except NoDataset as exc:  # "no dataset at ROOT (...)"
            raise DeviceError(f"lerobot-replay: {exc}") from None
        except (OSError, ValueError, KeyError) as exc:
            raise DeviceError(f"lerobot-replay: cannot read {self.s.root}: {exc}") from None
        if self.s.episode >= len(ds.episodes):
            raise DeviceError(
                f"lerobot-replay: {self.s.root} has {len(ds.episodes)} episodes; no episode {self.s.episode}"
            )
        cols = [k for k in ds.features if k.startswith("xr.")]
        if "xr.status" not in cols:
            raise DeviceError(
                f"lerobot-replay: {self.s.root} holds no XR stream (xr.* features); record it with "
                "the lerobot recorder"
            )
        ep = ds.episodes[self.s.episode]
        data = ds.read_episode(ep, columns=cols + ["episode_index"])
        self.rows = {k: data[k] for k in cols}
        self.length = ep.length
        self.fps = ds.fps
        self.task = ep.tasks[0] if ep.tasks else ""
        self._t0 = 0  # the clock starts at the first latest() (the loop's first tick), not at connect
        self._k = -1
        self.connected = True

    def close(self) -> None:
        self.connected = False

    @property
    def duration_s(self) -> float:
        return self.length / self.fps / self.s.speed if self.fps else 0.0

    @property
    def finished(self) -> bool:
        return (
            self.connected
            and not self.s.loop
            and self._t0 > 0
            and time.monotonic_ns() - self._t0 >= self.duration_s * 1e9
        )

    def latest(self) -> XRFrame | None:
        from xrtk.plugins.lerobot.features import unpack_xr

        if not self.connected or not self.length:
            return None
        if self._t0 == 0:
            if self.start_when is not None and not self.start_when():
                return self._held_first_frame()
            self._t0 = time.monotonic_ns()
        period_ns = 1e9 / self.fps / self.s.speed
        n = int((time.monotonic_ns() - self._t0) // period_ns)
        k = n % self.length if self.s.loop else min(n, self.length - 1)
        if n != self._k and (self.s.loop or n < self.length or self._k < self.length - 1):
            self._k = n if (self.s.loop or n < self.length) else self.length - 1
            row = {key: v[k] for key, v in self.rows.items()}
            self._frame = unpack_xr(row, recv_ns=self._t0 + int(self._k * period_ns), source="lerobot-replay")
            self.frames += 1
        return self._frame

    def _held_first_frame(self) -> XRFrame | None:
        from xrtk.plugins.lerobot.features import unpack_xr

        frame = unpack_xr(
            {key: v[0] for key, v in self.rows.items()}, recv_ns=time.monotonic_ns(), source="lerobot-replay"
        )
        self._frame = frame
        return frame

    def health(self) -> dict:
        return {"frames": self.frames, "episode": self.s.episode, "length": self.length}


@hookimpl
def xrtk_xr_sources() -> list[Plugin]:
    return [
        Plugin(
            "lerobot-replay",
            DatasetReplaySource,
            DatasetReplaySettings,
            "plays back the XR stream recorded in a LeRobot dataset episode (for xrtk retarget)",
        )
    ]
