"""Episode control from the controller (B starts/stops, right stick click discards), grid sampling, loss counters."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))

from dataset_helpers import Feed, build, tiny_writer

from xrtk.plugins.lerobot.layout import COUNTERS


def test_buttons_start_stop_and_discard(tmp_path):
    from xrtk.plugins.lerobot import check, layout

    root = tmp_path / "ds"
    rec = build(root, episode_s=0, cameras=0, auto_start=False).recorder
    rec.connect()
    try:

        def press_at(ticks, attr):
            def f(i, frame):
                setattr(frame.right, attr, i in ticks)
                return frame

            return f

        feed = Feed(rec)
        feed.run(1.0, press_at({5}, "secondary"))  # B at tick 5: start
        assert rec.recording
        feed.run(1.0, press_at({40}, "secondary"))  # B again: stop -> saved
        assert not rec.recording
        feed.run(0.5, press_at({3}, "secondary"))  # start another
        feed.run(0.5, press_at({10}, "axis_click"))  # stick click: discard
        assert not rec.recording
        # an episode with tracking loss: XR missing for 30 ticks
        rec.start_episode("stack the cups")
        feed.run(1.0, lambda i, f: None if 20 <= i < 50 else f)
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
    from xrtk.plugins.lerobot import check, layout

    root = tmp_path / "ds"
    rec = build(root, episode_s=0, cameras=0).recorder
    rec.connect()
    try:
        Feed(rec, rate_hz=30.0).run(1.0)  # a 30 Hz loop under a 50 fps dataset
    finally:
        rec.close()
    assert check.validate(root).ok
    row = layout.read_episodes(root)[0]
    # 30 ticks span 29/30 s: grid frames 0..48, 19 of them repeats of the previous tick's sample
    assert row["length"] == 49
    assert row["xrtk/repeated_frames"] == 49 - 30


def test_writer_fills_dropped_frames_and_counts_them(tmp_path):
    """Frames that never reached the writer are repeats of the previous one: no holes, counted as dropped."""
    from xrtk.plugins.lerobot import check, layout

    w = tiny_writer(tmp_path, ("a", "b"))
    w.start("t")
    img = np.full((16, 32, 3), 100, np.uint8)
    for k in (0, 1, 4, 5):  # frames 2 and 3 lost on the way
        rowf = np.zeros(w.layout.nf)
        rowf[0] = k
        w.frame(k, 1, rowf, np.zeros(w.layout.ni, np.int64), [img])
    r = w.end({"frames": 8})  # and the last two (6, 7) too
    assert r.length == 8 and r.counters["dropped_frames"] == 4
    assert check.validate(tmp_path).ok
    d = check.Dataset(tmp_path).read_episode(check.Dataset(tmp_path).episodes[0])
    assert d["observation.state"][:, 0].tolist() == [0, 1, 1, 1, 4, 5, 5, 5]
    assert layout.read_episodes(tmp_path)[0]["xrtk/dropped_frames"] == 4


def test_run_summary_counters_equal_the_episode_rows(tmp_path):
    """Fault 7: the run summary (health()) had repeated_frames and tracking_lost_frames always 0."""
    from dataset_helpers import pattern_images

    from xrtk.plugins.lerobot import layout

    root = tmp_path / "ds"
    rec = build(root, episode_s=0, cameras=1, auto_start=False).recorder
    pictures = pattern_images(["cam0"])
    rec.connect()
    try:
        feed = Feed(rec, rate_hz=30.0)  # slower than the dataset: repeated frames
        for _ in range(2):
            rec.start_episode()
            feed.run(
                1.0,
                lambda i, f: None if 5 <= i < 12 else f,  # tracking lost
                lambda i: {} if 20 <= i < 23 else pictures(i),
            )  # the camera missing
            rec.end_episode()
    finally:
        rec.close()
    rows = layout.read_episodes(root)
    h = rec.health()
    assert h["episodes_saved"] == len(rows) == 2
    assert {"repeated_frames", "tracking_lost_frames"} <= set(COUNTERS)  # the two that read 0
    for name in COUNTERS:
        assert h.get(name) == sum(r.get(f"xrtk/{name}", 0) for r in rows), name
    assert h["repeated_frames"] == 2 * 19 and h["tracking_lost_frames"] > 0 and h["missing_camera_frames"] > 0


def test_the_episode_buttons_are_claimed_like_every_other_button(tmp_path):
    from xrtk.errors import ConfigError

    text = "safety: {estop_button: right.secondary}\n"
    with pytest.raises(
        ConfigError,
        match=r"dataset-test.yaml:8:24 safety.estop_button: button right.secondary is claimed by "
        r"safety.estop_button and recorder.start_stop_button",
    ):
        build(tmp_path / "ds", cameras=0, extra="", prefix=text)
    rec = build(tmp_path / "ds", cameras=0, extra=", discard_button: null").recorder
    assert [(str(c.button), c.owner) for c in rec.claimed_buttons()] == [
        ("right.secondary", "start_stop_button")
    ]


@pytest.mark.parametrize(
    "value, hint",
    [
        ('""', "write null for no button"),  # the old spelling of "none"
        ("right.trigger", r"\(or null for none\)"),  # analog: the IK clutch's / gripper's, not a button
        ("right_secondary", "write right.secondary"),
    ],
)
def test_an_episode_button_is_one_spelling_and_digital(tmp_path, value, hint):
    from xrtk.errors import ConfigError

    with pytest.raises(
        ConfigError,
        match=rf"dataset-test.yaml:7:\d+ recorder.discard_button: .* is not a button; choose one of: "
        rf"left.primary, .*right.axis_click.*{hint}",
    ):
        build(tmp_path / "ds", cameras=0, extra=f", discard_button: {value}")


def test_the_recorder_acts_on_the_gates_press_events_not_on_the_frame(tmp_path):
    """Buttons come from RecordSample.pressed (the operator gate's edges): a held B in the frame is no press."""
    from xrtk.buttons import Button
    from xrtk.interfaces import RecordSample
    from xrtk.types import RobotCommand, RobotState

    rec = build(tmp_path / "ds", episode_s=0, cameras=0, auto_start=False).recorder
    feed = Feed(rec)
    names, q = feed.names, np.zeros(len(feed.names))

    def tick(pressed=frozenset(), hold_b=False):
        frame = feed.op.frame_at(0.1)
        frame.recv_ns = feed.stamp
        frame.right.secondary = hold_b
        rec.add(
            RecordSample(
                feed.stamp, RobotState(names, q, q, feed.stamp), RobotCommand(names, q), frame, {}, pressed
            )
        )
        feed.stamp += feed.period

    rec.connect()
    try:
        for _ in range(60):  # B held in every frame, the gate reports no press
            tick(hold_b=True)
        assert not rec.recording
        tick(frozenset({Button("right", "secondary")}))  # the gate's press, the frame shows B up
        assert rec.recording
        tick(frozenset({Button("right", "axis_click")}))  # within 0.3 s of the last press: ignored
        assert rec.recording
        for _ in range(30):
            tick()
        tick(frozenset({Button("right", "axis_click")}))
        assert not rec.recording
    finally:
        rec.close()
    assert rec.totals["episodes_discarded"] == 1 and rec.totals["episodes_saved"] == 0


def test_the_episode_clock_puts_ticks_on_the_grid():
    """The clock alone (no writer): 90 Hz ticks onto a 50 fps grid, cameras awaited, episode_s and auto_start."""
    from xrtk.interfaces import RecordSample, VideoFrame
    from xrtk.plugins.lerobot.clock import Begin, EndEpisode, EpisodeClock, GridFrames
    from xrtk.plugins.lerobot.packer import PolledQueue

    out = PolledQueue(int(1e9 / 90))
    clock = EpisodeClock(50, ("cam",), out, task="t", episode_s=1.0, auto_start=True)
    img = {"cam": VideoFrame(np.zeros((2, 2, 3), np.uint8), 0, 0)}
    clock.start()
    for i in range(150):  # the camera delivers from tick 10 on
        clock.tick(RecordSample(i * 10**9 // 90, None, None, None, img if i >= 10 else {}))
    items = [out.get(0) for _ in range(out.qsize())]
    begins = [x for x in items if isinstance(x, Begin)]
    ends = [x for x in items if isinstance(x, EndEpisode)]
    frames = [x for x in items if isinstance(x, GridFrames)]
    assert [(b.gen, b.sample.stamp_ns) for b in begins] == [(1, 10 * 10**9 // 90), (2, 100 * 10**9 // 90)]
    assert [(e.gen, e.frames) for e in ends] == [(1, 50)]
    ep1 = [f for f in frames if f.gen == 1]
    assert [f.k for f in ep1] == list(range(50)) and all(f.n == 1 for f in ep1)  # 90 Hz: no repeats
    assert clock.recording and clock.episode_frames == 28  # episode 2: ticks 100..149, 49/90 s of 50 fps
