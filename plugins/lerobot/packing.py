"""Which packed file an episode goes to, and the new version of that file: as lerobot 0.4.4 packs.

lerobot 0.4.4 (``LeRobotDataset._save_episode_data``, ``_save_episode_video``,
``LeRobotDatasetMetadata._save_episode_metadata``) appends each episode to the dataset's latest
data, video and episodes-metadata file, and starts the next file (``update_chunk_file_indices``:
``chunks_size`` files per chunk folder) when the latest one would reach its bound:

- data: ``size + size / frames_in_file * episode_frames >= data_files_size_in_mb``
- video (per camera): ``size + episode_video_size >= video_files_size_in_mb``; appending
  concatenates the MP4s by remuxing (no re-encoding), the episode spans ``from_timestamp`` (the
  previous episode's ``to_timestamp`` in that file, else 0) to ``from_timestamp`` + its duration
- episodes metadata: ``size + size / rows_in_file >= data_files_size_in_mb``

(sizes in MiB, as lerobot's ``get_file_size_in_mb``). One difference, on purpose: a new recording
session into an existing dataset continues its latest files while they are under their bounds, where
lerobot 0.4.4 always opens new ones on resume; both are valid v3.0 and read alike.

Nothing here changes a finished file: each new version is written to a temporary path of a
:class:`~.layout.Commit`, which renames them all at the episode's commit.
"""

from __future__ import annotations

import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from xrtk.plugins.lerobot import layout

MB = 1024**2


@dataclass(frozen=True)
class Bounds:
    """File size bounds (MiB) and files per chunk folder; lerobot 0.4.4's defaults."""

    chunks_size: int = layout.DEFAULT_CHUNK_SIZE
    data_files_size_in_mb: float = layout.DEFAULT_DATA_FILE_SIZE_IN_MB
    video_files_size_in_mb: float = layout.DEFAULT_VIDEO_FILE_SIZE_IN_MB

    @classmethod
    def of(cls, d: dict[str, Any] | None) -> Bounds:
        d = d or {}
        return cls(
            **{k: d[k] for k in ("chunks_size", "data_files_size_in_mb", "video_files_size_in_mb") if k in d}
        )

    def as_dict(self) -> dict[str, Any]:
        """As info.json holds them (whole MiB as integers, as lerobot writes them)."""
        return {
            "chunks_size": int(self.chunks_size),
            "data_files_size_in_mb": _number(self.data_files_size_in_mb),
            "video_files_size_in_mb": _number(self.video_files_size_in_mb),
        }


def _number(x: float) -> int | float:
    return int(x) if float(x).is_integer() else float(x)


def _size_mb(path: Path) -> float:
    return path.stat().st_size / MB


def _same_file_rows(episodes: list[dict[str, Any]], prefix: str) -> list[dict[str, Any]]:
    """The trailing rows that share the last row's ``{prefix}chunk_index`` / ``file_index``."""
    if not episodes:
        return []
    c, f = f"{prefix}chunk_index", f"{prefix}file_index"
    last = (episodes[-1].get(c), episodes[-1].get(f))
    rows = []
    for e in reversed(episodes):
        if (e.get(c), e.get(f)) != last:
            break
        rows.append(e)
    return rows[::-1]


@dataclass(frozen=True)
class Placement:
    """Where an episode goes in one kind of file: (chunk, file), and whether it joins the file there."""

    chunk_index: int
    file_index: int
    append: bool


def _place(last: tuple[int, int] | None, fits: bool, bounds: Bounds) -> Placement:
    if last is None:
        return Placement(0, 0, False)
    if fits:
        return Placement(last[0], last[1], True)
    return Placement(*layout.next_location(last[0], last[1], bounds.chunks_size), False)


def place_data(root: Path, episodes: list[dict[str, Any]], frames: int, bounds: Bounds) -> Placement:
    rows = _same_file_rows(episodes, "data/")
    if not rows:
        return _place(None, False, bounds)
    last = (int(rows[-1]["data/chunk_index"]), int(rows[-1]["data/file_index"]))
    path = layout.data_file(root, *last)
    in_file = int(rows[-1]["dataset_to_index"]) - int(rows[0]["dataset_from_index"])
    size = _size_mb(path) if path.exists() else 0.0
    per_frame = size / in_file if in_file > 0 else 0.0
    return _place(last, path.exists() and size + per_frame * frames < bounds.data_files_size_in_mb, bounds)


def place_video(
    root: Path, key: str, episodes: list[dict[str, Any]], staged: Path, bounds: Bounds
) -> tuple[Placement, float]:
    """Where the episode's video of ``key`` goes, and its ``from_timestamp`` there."""
    rows = _same_file_rows(episodes, f"videos/{key}/")
    if not rows or rows[-1].get(f"videos/{key}/chunk_index") is None:
        return _place(None, False, bounds), 0.0
    last = (int(rows[-1][f"videos/{key}/chunk_index"]), int(rows[-1][f"videos/{key}/file_index"]))
    path = layout.video_file(root, key, *last)
    fits = path.exists() and _size_mb(path) + _size_mb(staged) < bounds.video_files_size_in_mb
    p = _place(last, fits, bounds)
    return p, float(rows[-1][f"videos/{key}/to_timestamp"]) if p.append else 0.0


def place_meta(root: Path, episodes: list[dict[str, Any]], bounds: Bounds) -> Placement:
    rows = _same_file_rows(episodes, "meta/episodes/")
    if not rows:
        return _place(None, False, bounds)
    last = (int(rows[-1]["meta/episodes/chunk_index"]), int(rows[-1]["meta/episodes/file_index"]))
    path = layout.episodes_file(root, *last)
    size = _size_mb(path) if path.exists() else 0.0
    fits = path.exists() and size + size / len(rows) < bounds.data_files_size_in_mb
    return _place(last, fits, bounds)


def meta_rows_of(episodes: list[dict[str, Any]], p: Placement) -> list[dict[str, Any]]:
    """The rows already in the episodes-metadata file the new row joins (none for a new file)."""
    return _same_file_rows(episodes, "meta/episodes/") if p.append else []


# -- new file versions --------------------------------------------------------------------------------


def write_data(current: Path | None, table: Any, out: Path) -> None:
    """``current``'s row groups (one per episode, as lerobot's ParquetWriter writes them) and then ``table``."""
    import pyarrow.parquet as pq

    with pq.ParquetWriter(out, table.schema, compression="snappy", use_dictionary=True) as w:
        if current is not None:
            pf = pq.ParquetFile(current)
            for i in range(pf.num_row_groups):
                w.write_table(pf.read_row_group(i).cast(table.schema))
        w.write_table(table)


def concat_videos(paths: list[Path], out: Path) -> None:
    """The MP4s one after the other in ``out``, remuxed without re-encoding (lerobot's
    ``concatenate_video_files``: ffmpeg's concat demuxer, ``movflags=faststart``)."""
    import av

    with tempfile.NamedTemporaryFile("w", suffix=".ffconcat", dir=out.parent, delete=False) as fh:
        fh.write("ffconcat version 1.0\n")
        for p in paths:
            fh.write(f"file '{Path(p).resolve()}'\n")
        listing = Path(fh.name)
    try:
        with av.open(str(listing), "r", format="concat", options={"safe": "0"}) as src:
            with av.open(str(out), "w", format="mp4", options={"movflags": "faststart"}) as dst:
                streams = {}
                for s in src.streams.video:
                    streams[s.index] = dst.add_stream_from_template(template=s, opaque=True)
                    streams[s.index].time_base = s.time_base
                for pkt in src.demux():
                    if pkt.stream.index in streams and pkt.dts is not None:
                        pkt.stream = streams[pkt.stream.index]
                        dst.mux(pkt)
    finally:
        listing.unlink()


def cut_video(src: Path, out: Path, t_from: float, t_to: float, fps: int) -> bool:
    """Frames [t_from, t_to) of ``src`` into ``out``, remuxed without re-encoding, their times from 0.

    False (nothing written) if the first of those frames is not a keyframe (cutting there would need
    re-encoding) or there are none."""
    import av

    half = 0.5 / fps
    with av.open(str(src)) as c:
        s = c.streams.video[0]
        c.seek(max(int((t_from - half) / s.time_base), 0), stream=s, backward=True, any_frame=False)
        packets = []
        for pkt in c.demux(s):
            if pkt.pts is None:
                continue
            t = float(pkt.pts * s.time_base)
            if t < t_from - half:
                continue
            if t >= t_to - half:
                break
            packets.append(pkt)
        if not packets or not packets[0].is_keyframe:
            return False
        shift = min(p.dts if p.dts is not None else p.pts for p in packets)
        with av.open(str(out), "w", format="mp4", options={"movflags": "faststart"}) as o:
            dst = o.add_stream_from_template(template=s, opaque=True)
            dst.time_base = s.time_base
            for pkt in packets:
                pkt.pts -= shift
                if pkt.dts is not None:
                    pkt.dts -= shift
                pkt.stream = dst
                o.mux(pkt)
    return True
