"""What lerobot 0.4.4 itself writes for the frames of an xrtk dataset, and the layout of any v3.0 dataset.

``python lerobot_pack.py SRC DST BOUNDS_JSON`` (in an environment with lerobot, ``XRTK_LEROBOT_PYTHON``)
records every episode of the xrtk dataset SRC again with ``LeRobotDataset.create`` / ``add_frame`` /
``save_episode`` into DST (the same features, fps, robot type and tasks; H.264; the chunk settings
of BOUNDS_JSON, empty for lerobot's defaults) and prints :func:`describe` of DST as one JSON line.
:func:`describe` needs only pyarrow, so tests/test_dataset_lerobot_layout.py runs it on xrtk's
dataset in xrtk's environment and compares the two.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any


def describe(root: str | Path) -> dict[str, Any]:
    """Files, parquet schemas, info.json and the episodes' rows (without their stats) of a v3.0 dataset."""
    import pyarrow.parquet as pq

    root = Path(root)
    files = sorted(
        str(p.relative_to(root))
        for p in root.rglob("*")
        if p.is_file() and p.suffix in (".parquet", ".mp4", ".json")
    )
    schemas = {
        f: [[x.name, str(x.type)] for x in pq.read_schema(root / f)] for f in files if f.endswith(".parquet")
    }
    episodes = []
    for f in files:
        if f.startswith("meta/episodes/"):
            for row in pq.read_table(root / f).to_pylist():
                episodes.append({k: v for k, v in row.items() if not k.startswith("stats/")})
    info = json.loads((root / "meta/info.json").read_text())
    return {"files": files, "schemas": schemas, "info": info, "episodes": episodes}


def repack(src: str, dst: str, bounds: dict[str, Any]) -> dict[str, Any]:
    import numpy as np
    import pyarrow.parquet as pq
    from dataset_helpers import decoded_frames  # beside this script (numpy and PyAV only)
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.datasets.utils import DEFAULT_FEATURES

    src_root = Path(src)
    info = json.loads((src_root / "meta/info.json").read_text())
    features = {}
    for key, f in info["features"].items():
        if key in DEFAULT_FEATURES:
            continue
        f = {k: v for k, v in f.items() if k != "info"}  # lerobot fills the video info itself
        f["shape"] = tuple(f["shape"])
        features[key] = f
    ds = LeRobotDataset.create(
        "local/lerobot-pack", info["fps"], features, root=dst, robot_type=info["robot_type"], vcodec="h264"
    )
    if bounds:
        ds.meta.update_chunk_settings(**bounds)
    fps = info["fps"]
    video_keys = [k for k, f in features.items() if f["dtype"] == "video"]
    rows = []
    for p in sorted((src_root / "meta/episodes").rglob("*.parquet")):
        rows.extend(pq.read_table(p).to_pylist())
    for ep in rows:
        data = pq.read_table(
            src_root
            / info["data_path"].format(chunk_index=ep["data/chunk_index"], file_index=ep["data/file_index"]),
            filters=[("episode_index", "=", ep["episode_index"])],
        ).to_pydict()
        images = {
            k: decoded_frames(
                src_root
                / info["video_path"].format(
                    video_key=k,
                    chunk_index=ep[f"videos/{k}/chunk_index"],
                    file_index=ep[f"videos/{k}/file_index"],
                ),
                ep[f"videos/{k}/from_timestamp"],
                ep[f"videos/{k}/to_timestamp"],
                fps,
            )
            for k in video_keys
        }
        for i in range(ep["length"]):
            frame: dict[str, Any] = {"task": ep["tasks"][0]}
            for key, f in features.items():
                if f["dtype"] == "video":
                    frame[key] = images[key][i]
                else:
                    frame[key] = np.asarray(data[key][i], dtype=f["dtype"]).reshape(f["shape"])
            ds.add_frame(frame)
        ds.save_episode()
    ds.finalize()
    return describe(dst)


if __name__ == "__main__":
    print(json.dumps(repack(sys.argv[1], sys.argv[2], json.loads(sys.argv[3]))))
