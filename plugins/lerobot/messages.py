"""The pipe protocol between the recorder and its writer process: one frozen dataclass per message.

The recorder's packer thread sends (through :class:`~xrtk.plugins.lerobot.client.WriterClient`):

* :class:`Setup` (first, once): the writer's configuration (root, fps, video options, lock file);
* :class:`Configure`: the full feature set and the shared-memory ring (once the camera sizes are known);
* :class:`Start` an episode, then per dataset frame :class:`Frame` (its row and images in a ring
  slot) or :class:`FrameWithoutImages` (the ring was full: the row itself, the images dropped);
* :class:`End` (commit) or :class:`Discard` the episode; :class:`Close` at shutdown.

The writer process answers :class:`Ready` (once), :class:`Started`, :class:`Saved`,
:class:`Discarded`, :class:`Interrupted` (an exception ended the episode: saved as interrupted, or
lost), :class:`WriteFailed` (a write failed: recording stops) and :class:`Closed`.

Messages travel pickled over a pipe (``multiprocessing.connection``), so they are plain frozen
dataclasses of builtins and numpy arrays, importable by both processes; each side dispatches on the
message's type. :class:`Saved` and :class:`Discarded` are also what
:meth:`~xrtk.plugins.lerobot.writer.DatasetWriter.end` returns in-process.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np


@dataclass(frozen=True)
class RingSpec:
    """Where the shared-memory ring is and how its slots are laid out (see ``writer.Ring``)."""

    path: str
    nslots: int
    nf: int  # float64 values per row
    ni: int  # int64 values per row
    shapes: tuple[tuple[int, int], ...]  # (height, width) of each camera's RGB image


# -- recorder -> writer -----------------------------------------------------------------------------


@dataclass(frozen=True)
class Setup:
    """The writer's configuration (``root``, ``fps``, ``robot_type``, ``video``, ``nice``, ``sched``,
    ``min_frames``, ``lock``): the first message, before the writer reports :class:`Ready`."""

    cfg: dict[str, Any]


@dataclass(frozen=True)
class Configure:
    """The dataset's features (video ones included), its video keys in ring order, the ``meta/xrtk.json``
    contents, and the ring the frames arrive in (a new ring replaces the previous one)."""

    features: dict[str, dict[str, Any]]
    cameras: list[str]
    xrtk_meta: dict[str, Any]
    ring: RingSpec


@dataclass(frozen=True)
class Start:
    """Begin an episode with ``task``; ``gen`` is the recorder's number for it (echoed in replies)."""

    task: str
    gen: int = 0


@dataclass(frozen=True)
class Frame:
    """Grid frames ``k .. k+n-1`` hold the row and images in ring ``slot``; bit ``c`` of ``missing`` set:
    camera ``c`` had no picture (its previous one is repeated)."""

    k: int
    n: int
    slot: int
    missing: int = 0


@dataclass(frozen=True)
class FrameWithoutImages:
    """Grid frames ``k .. k+n-1`` hold this row; its images were dropped (the ring was full)."""

    k: int
    n: int
    rowf: np.ndarray
    rowi: np.ndarray


@dataclass(frozen=True)
class End:
    """Commit the episode: ``counters`` are the xrtk counters plus ``frames`` (the grid length the
    recorder emitted; missing last frames repeat the last one) and ``interrupted``."""

    counters: dict[str, Any]
    min_frames: int = 1


@dataclass(frozen=True)
class Discard:
    """Drop the episode in progress."""


@dataclass(frozen=True)
class Close:
    """Finish: drop an episode still in progress, answer :class:`Closed` and exit."""


ToWriter = Setup | Configure | Start | Frame | FrameWithoutImages | End | Discard | Close


# -- writer -> recorder -----------------------------------------------------------------------------


@dataclass(frozen=True)
class Ready:
    """The writer process holds the dataset lock and serves messages."""

    pid: int


@dataclass(frozen=True)
class Started:
    """Episode ``episode_index`` (the recorder's ``gen``) has begun."""

    episode_index: int
    gen: int


@dataclass(frozen=True)
class Saved:
    """An episode was committed."""

    episode_index: int
    length: int
    task: str
    gen: int
    interrupted: bool = False
    counters: dict[str, int] = field(default_factory=dict)


@dataclass(frozen=True)
class Discarded:
    """An episode was not saved (discarded, too short, a camera never delivered, ...): ``reason``."""

    reason: str
    episode_index: int | None = None
    gen: int | None = None


@dataclass(frozen=True)
class Interrupted:
    """An exception ended the episode: ``result`` says whether what had arrived was saved; ``why`` and
    ``trace`` describe the exception."""

    result: Saved | Discarded
    why: str
    trace: str = ""


@dataclass(frozen=True)
class WriteFailed:
    """A write failed (full disk, I/O error, the lock): the episode is dropped, recording stops."""

    why: str
    trace: str = ""


@dataclass(frozen=True)
class Closed:
    """The answer to :class:`Close`: the writer is done."""


Reply = Ready | Started | Saved | Discarded | Interrupted | WriteFailed | Closed
