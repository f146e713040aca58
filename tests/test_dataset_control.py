"""Episode control from the controller (B starts/stops, right stick click discards), grid sampling, loss counters."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from dataset_helpers import pipeline_text, registry


def _samples(rec, frames_for, start_ns=10**12, rate_hz=90.0, seconds=1.0, images=None):
    """Feed ``rec.add`` with a 90 Hz stream whose XR frame at tick i is ``frames_for(i, stamp)``."""
    from xrtk.devices.synthetic import SyntheticOperator, SyntheticSettings
    from xrtk.interfaces import RecordSample
    from xrtk.types import RobotCommand, RobotState

    op = SyntheticOperator(SyntheticSettings())
    names = tuple(f"joint_{i}" for i in range(14))
    period = int(1e9 / rate_hz)
    for i in range(int(seconds * rate_hz)):
        stamp = start_ns + i * period
        base = op.frame_at(i / rate_hz)
        frame = frames_for(i, base)
        if frame is not None:
            frame.recv_ns = stamp
        q = np.full(14, i * 0.001)
        rec.add(RecordSample(stamp, RobotState(names, q, np.zeros(14), stamp), RobotCommand(names, q + 0.5),
                             frame, images or {}))
    return start_ns + int(seconds * rate_hz) * period


def test_buttons_start_stop_and_discard(tmp_path):
    from xrtk.pipeline import build_pipeline, load_pipeline
    from xrtk.plugins.lerobot import check, layout

    root = tmp_path / "ds"
    text = pipeline_text(root, episode_s=0, cameras=0).replace("auto_start: true", "auto_start: false")
    pipe = build_pipeline(load_pipeline("t.yaml", registry=registry(), text=text))
    rec = pipe.recorder
    rec.connect()
    try:
        def press_at(ticks, attr):
            def f(i, frame):
                setattr(frame.right, attr, i in ticks)
                return frame
            return f

        t = _samples(rec, press_at({5}, "secondary"), seconds=1.0)  # B at tick 5: start
        assert rec.recording
        t = _samples(rec, press_at({40}, "secondary"), start_ns=t, seconds=1.0)  # B again: stop -> saved
        assert not rec.recording
        t = _samples(rec, press_at({3}, "secondary"), start_ns=t, seconds=0.5)  # start another
        t = _samples(rec, press_at({10}, "axis_click"), start_ns=t, seconds=0.5)  # stick click: discard
        assert not rec.recording
        # an episode with tracking loss: XR missing for 30 ticks
        rec.start_episode("stack the cups")
        t = _samples(rec, lambda i, f: None if 20 <= i < 50 else f, start_ns=t, seconds=1.0)
        rec.end_episode()
    finally:
        rec.close()
    assert rec.totals["episodes_saved"] == 2 and rec.totals["episodes_discarded"] == 1
    rep = check.validate(root)
    assert rep.ok, rep.errors
    rows = layout.read_episodes(root)
    # episode 0 ran from tick 5 of the first second to tick 40 of the next: (85 + 40 - 5) ticks at 90 Hz
    span_s = (90 - 5 + 40) / 90
    assert rows[0]["length"] == int(span_s * 50) + 1 or rows[0]["length"] == int(span_s * 50)
    assert rows[0]["tasks"] == ["fold the towel"]
    assert rows[1]["tasks"] == ["stack the cups"]
    assert rows[0]["xrtk/tracking_lost_frames"] == 0
    # 30 ticks of 90 Hz without XR data ~ 16-17 frames of 50 fps
    assert 15 <= rows[1]["xrtk/tracking_lost_frames"] <= 18
    ds = check.Dataset(root)
    d = ds.read_episode(ds.episodes[1])
    lost = d["xr.status"][:, 8] == -1
    assert lost.sum() == rows[1]["xrtk/tracking_lost_frames"]
    # a 90 Hz stream onto the 50 fps grid: one frame per grid point, none repeated
    assert rows[1]["length"] == 50 and rows[1]["xrtk/repeated_frames"] == 0
    assert np.allclose(d["action"] - d["observation.state"], 0.5, atol=1e-6)


def test_slow_loop_fills_the_grid_by_repetition(tmp_path):
    from xrtk.pipeline import build_pipeline, load_pipeline
    from xrtk.plugins.lerobot import check, layout

    root = tmp_path / "ds"
    text = pipeline_text(root, episode_s=0, cameras=0)
    pipe = build_pipeline(load_pipeline("t.yaml", registry=registry(), text=text))
    rec = pipe.recorder
    rec.connect()
    try:
        _samples(rec, lambda i, f: f, rate_hz=30.0, seconds=1.0)  # a 30 Hz loop under a 50 fps dataset
    finally:
        rec.close()
    assert check.validate(root).ok
    row = layout.read_episodes(root)[0]
    # 30 ticks span 29/30 s: grid frames 0..48, 19 of them repeats of the previous tick's sample
    assert row["length"] == 49
    assert row["xrtk/repeated_frames"] == 49 - 30


def test_writer_fills_dropped_frames_and_counts_them(tmp_path):
    """Frames that never reached the writer are repeats of the previous one: no holes, counted as dropped."""
    from xrtk.plugins.lerobot import check, features, layout
    from xrtk.plugins.lerobot.writer import DatasetWriter

    f = {**features.robot_features(("a", "b")), **features.xr_features(False),
         "observation.images.cam": features.video_feature(16, 32, 50, "h264", {}),
         **{k: dict(v) for k, v in features.DEFAULT_FEATURES.items()}}
    w = DatasetWriter({"root": str(tmp_path), "fps": 50, "features": f, "cameras": ["observation.images.cam"],
                       "video": {"codec": "h264", "crf": 23, "gop": 2, "preset": "ultrafast"}})
    w.start("t")
    img = np.full((16, 32, 3), 100, np.uint8)
    for k in (0, 1, 4, 5):  # frames 2 and 3 lost on the way
        rowf = np.zeros(w.layout.nf)
        rowf[0] = k
        w.frame(k, 1, rowf, np.zeros(w.layout.ni, np.int64), [img])
    r = w.end({"frames": 8})  # and the last two (6, 7) too
    assert r["saved"] and r["length"] == 8 and r["dropped_frames"] == 4
    assert check.validate(tmp_path).ok
    d = check.Dataset(tmp_path).read_episode(check.Dataset(tmp_path).episodes[0])
    assert d["observation.state"][:, 0].tolist() == [0, 1, 1, 1, 4, 5, 5, 5]
    assert layout.read_episodes(tmp_path)[0]["xrtk/dropped_frames"] == 4
