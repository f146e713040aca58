"""Read a dataset with the lerobot library's LeRobotDataset and check it; run as ``python lerobot_readback.py ROOT``.

Used by tests/test_dataset_export.py and tests/test_dataset_lerobot_layout.py, in this interpreter or
in another one that has lerobot (``XRTK_LEROBOT_PYTHON``). Prints one JSON line with what it found,
including each episode's first and last frame of each camera as lerobot decodes them (at the
episode's timestamps in its, maybe packed, video file). lerobot decodes with torchcodec; where its
library cannot load (no FFmpeg libraries on the machine) with its ``pyav`` backend (torchvision);
if torchvision has no VideoReader either (>= 0.26 dropped it), frames are decoded with PyAV here,
with lerobot's own timestamp tolerance check. The output names the decoder.
"""

from __future__ import annotations

import json
import sys


def main(root: str) -> dict:
    import lerobot.datasets.lerobot_dataset as lds

    decoder, backend = "lerobot (torchcodec)", None
    try:
        from torchcodec.decoders import VideoDecoder  # noqa: F401 - loads its FFmpeg-linked library
    except Exception:  # noqa: BLE001 - any import problem means lerobot falls back to torchvision
        import torchvision

        decoder, backend = "lerobot (pyav)", "pyav"
        if not hasattr(torchvision.io, "VideoReader"):
            decoder = "pyav stand-in"
            import av
            import numpy as np
            import torch

            def decode(video_path, timestamps, tolerance_s, backend=None):
                with av.open(str(video_path)) as c:
                    frames = [
                        (float(f.pts * f.time_base), f.to_ndarray(format="rgb24")) for f in c.decode(video=0)
                    ]
                ts = np.array([t for t, _ in frames])
                out = []
                for q in timestamps:
                    i = int(np.abs(ts - q).argmin())
                    if abs(ts[i] - q) >= tolerance_s:
                        raise AssertionError(f"no frame within {tolerance_s} s of {q} in {video_path}")
                    out.append(torch.from_numpy(frames[i][1]).permute(2, 0, 1).float() / 255)
                return torch.stack(out)

            lds.decode_video_frames = decode
    ds = lds.LeRobotDataset("local/xrtk", root=root, video_backend=backend)
    items = [ds[i] for i in range(ds.num_frames)]
    it = items[3]
    chunk = lds.LeRobotDataset(
        "local/xrtk",
        root=root,
        delta_timestamps={"action": [i / ds.fps for i in range(10)]},
        video_backend=backend,
    )[0]
    ends: dict[int, list] = {}  # episode -> its first and last item
    for item in items:
        ends.setdefault(int(item["episode_index"]), [item, item])[1] = item
    return {
        "decoder": decoder,
        "episodes": ds.num_episodes,
        "frames": ds.num_frames,
        "fps": ds.fps,
        "state_shape": list(it["observation.state"].shape),
        "action_shape": list(it["action"].shape),
        "image_shapes": {k: list(v.shape) for k, v in it.items() if k.startswith("observation.images.")},
        "task": it["task"],
        "timestamp_3": float(it["timestamp"]),
        "last": [int(items[-1]["episode_index"]), int(items[-1]["frame_index"])],
        "action_chunk": list(chunk["action"].shape),
        "tasks": list(ds.meta.tasks.index),
        "episode_ends": {
            str(e): [
                {
                    "index": int(x["index"]),
                    "frame_index": int(x["frame_index"]),
                    "action": [float(v) for v in x["action"]],
                    "images": {k: x[k].numpy().tolist() for k in ds.meta.video_keys},
                }
                for x in pair
            ]
            for e, pair in ends.items()
        },
    }


if __name__ == "__main__":
    print(json.dumps(main(sys.argv[1])))
