"""What a lerobot recorder writes and where: the folder, its features and cameras, the writer's configuration.

Built once from the recorder's settings and the pipeline (robot joints, video sources, control rate,
frame mapping); used at connect (the folder must be writable, an existing dataset compatible) and
whenever a writer process is (re)started and configured.
"""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from xrtk.errors import DeviceError
from xrtk.interfaces import BuildContext
from xrtk.plugins.lerobot import features as feat
from xrtk.plugins.lerobot import layout

log = logging.getLogger("xrtk.recorder")

DEFAULT_PRESET = {"h264": "ultrafast", "hevc": "ultrafast", "av1": "12"}
DEFAULT_CRF = {"h264": 23, "hevc": 28, "av1": 30}


@dataclass(frozen=True)
class Opened:
    """The folder as found at start: the index of the next episode, the camera sizes of an existing dataset."""

    next_episode: int
    shapes: list[tuple[int, int]] | None


class DatasetTarget:
    """The dataset a recorder appends to (``s``: its LeRobotRecorderSettings)."""

    def __init__(self, s: Any, ctx: BuildContext):
        desc = ctx.description
        if desc is None:
            raise ValueError("the lerobot recorder needs a robot (its joint names)")
        self.s, self.ctx, self.desc = s, ctx, desc
        self.root = Path(s.root).expanduser().resolve()
        self.fps = int(s.fps)
        self.base = bool(desc.base)
        self.cameras = _cameras(s.cameras, tuple(ctx.video.sources) if ctx.video is not None else ())
        self.video_keys = [f"observation.images.{c}" for c in self.cameras]
        self.video_opts = {
            "codec": s.codec,
            "crf": s.crf or DEFAULT_CRF[s.codec],
            "gop": s.gop,
            "preset": s.preset or DEFAULT_PRESET[s.codec],
        }
        self.row_features = {
            **feat.robot_features(desc.joint_names, self.base),
            **feat.xr_features(s.record_body),
        }

    def check_writable(self) -> None:
        """The folder exists (created) and takes a file; DeviceError otherwise."""
        try:
            self.root.mkdir(parents=True, exist_ok=True)
            probe = self.root / f".xrtk-probe-{os.getpid()}"
            probe.write_bytes(b"x")
            probe.unlink()
        except OSError as exc:
            raise DeviceError(
                f"recorder: cannot write the dataset folder {self.root}: {exc.strerror or exc}"
            ) from None

    def open(self) -> Opened:
        """:meth:`recover`, and check that an existing dataset fits this recorder (DeviceError otherwise)."""
        next_episode = self.recover()
        info = layout.read_info(self.root)
        shapes = None
        if info is not None:
            self._check_compatible(info)
            shapes = [tuple(info["features"][k]["shape"][:2]) for k in self.video_keys]
        return Opened(next_episode, shapes)  # type: ignore[arg-type]

    def recover(self) -> int:
        """Drop what an earlier crash (or a dead writer) left (the caller holds the lock); the next episode's index."""
        try:
            report = layout.recover(self.root)
        except Exception as exc:  # noqa: BLE001
            raise DeviceError(f"recorder: {self.root} holds a dataset that cannot be read: {exc}") from None
        if report["removed"]:
            log.warning(
                "recorder: dropped an unfinished episode from a previous run (%d files removed)",
                len(report["removed"]),
            )
        return len(layout.read_episodes(self.root))

    def _check_compatible(self, info: dict[str, Any]) -> None:
        problems = []
        if int(info.get("fps", 0)) != self.fps:
            problems.append(f"fps {info.get('fps')} (this recorder: {self.fps})")
        have = info.get("features", {})
        for key, f in self.row_features.items():
            if (
                key not in have
                or list(have[key]["shape"]) != list(f["shape"])
                or have[key].get("names") != f["names"]
            ):
                problems.append(f"feature {key} differs or is missing")
                break
        vids = layout.video_keys(have)
        if sorted(vids) != sorted(self.video_keys):
            problems.append(
                f"cameras {', '.join(vids) or '-'} (this pipeline: {', '.join(self.video_keys) or '-'})"
            )
        if problems:
            raise DeviceError(
                f"recorder: {self.root} is a dataset with "
                + "; ".join(problems)
                + ": record into another root"
            )

    def writer_cfg(self) -> dict[str, Any]:
        """The writer process's configuration (its Setup message)."""
        s = self.s
        return {
            "root": str(self.root),
            "fps": self.fps,
            "robot_type": s.robot_type or self.desc.name,
            "video": self.video_opts,
            "nice": s.nice,
            "sched": s.writer_priority,
            "min_frames": s.min_frames,
            "lock": str(self.root / ".xrtk.lock"),
            "packing": {
                "chunks_size": s.chunks_size,
                "data_files_size_in_mb": s.data_files_size_in_mb,
                "video_files_size_in_mb": s.video_files_size_in_mb,
            },
        }

    def features(self, shapes: list[tuple[int, int]]) -> dict[str, dict[str, Any]]:
        """Every feature of the dataset, the cameras at ``shapes`` (height, width)."""
        f = dict(self.row_features)
        opts = self.video_opts
        for key, (h, w) in zip(self.video_keys, shapes):
            f[key] = feat.video_feature(
                h,
                w,
                self.fps,
                opts["codec"],
                {"crf": opts["crf"], "g": opts["gop"], "preset": opts["preset"]},
            )
        f.update({k: dict(v) for k, v in feat.DEFAULT_FEATURES.items()})
        return f

    def meta(self) -> dict[str, Any]:
        """``meta/xrtk.json``: what the dataset was recorded with."""
        return {
            "xrtk_version": _version(),
            "robot": self.desc.name,
            "joint_names": list(self.desc.joint_names),
            "control_rate_hz": self.ctx.rate_hz,
            "frame_mapping": {
                "rotation": self.ctx.mapping.rotation.tolist(),
                "translation": self.ctx.mapping.translation.tolist(),
            },
            "cameras": list(self.cameras),
            "xr_pose_convention": "x, y, z, qx, qy, qz, qw; OpenXR headset frame",
            "action": "joint position targets sent to the robot (after the safety layer)",
        }


def _cameras(wanted: list[str], names: tuple[str, ...]) -> tuple[str, ...]:
    """The recorded cameras: ``wanted`` (each must be a video source of the pipeline), or all of them."""
    if not wanted:
        return names
    missing = [c for c in wanted if c not in names]
    if missing:
        raise ValueError(
            f"cameras: no video source named {', '.join(missing)}; "
            f"the pipeline has: {', '.join(names) or '(no video sources)'}"
        )
    return tuple(wanted)


def _version() -> str:
    try:
        from xrtk import __version__

        return str(__version__)
    except ImportError:  # pragma: no cover
        return ""
