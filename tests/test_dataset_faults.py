"""A failure anywhere in the recorder ends at most the episode in progress, never an earlier one, never the loop.

Faults are injected into each stage: XR frames the packer cannot store, an exception in ``add()``,
in the packer thread, in the writer client (the recorder's side of the pipe), in the writer
process, the packer thread dying and the writer process being killed. Everything runs on a
simulated clock (``Feed``); waits are on observable conditions.
"""

from __future__ import annotations

import os
import signal
import sys
import threading
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))

from dataset_helpers import WAIT_S, Feed, build, pattern_images, wait_for


@pytest.fixture
def rec(tmp_path):
    """A connected recorder (one 64x48 camera, manual episodes) into tmp_path/ds; closed at the end."""
    r = build(tmp_path / "ds", episode_s=0, cameras=1, auto_start=False).recorder
    r.connect()
    yield r
    r.close()


IMAGES = pattern_images(["cam0"])


def _episode(rec, feed: Feed, seconds: float = 1.0, frame_for=None) -> None:
    rec.start_episode()
    feed.run(seconds, frame_for, IMAGES)
    rec.end_episode()


def _close_within(rec, timeout: float = WAIT_S) -> None:
    t = threading.Thread(target=rec.close)
    t.start()
    t.join(timeout)
    assert not t.is_alive(), "close() hung"


def _rows(rec) -> list[dict]:
    from xrtk.plugins.lerobot import layout

    return layout.read_episodes(rec.root)


def _valid(root: Path) -> None:
    from xrtk.plugins.lerobot import check

    rep = check.validate(root)
    assert rep.ok and not rep.warnings, (rep.errors, rep.warnings)


def _is_frame(args: tuple) -> bool:
    """Whether a call is about one frame: a queue item, a writer message or the sample of one."""
    from xrtk.interfaces import RecordSample
    from xrtk.plugins.lerobot import messages
    from xrtk.plugins.lerobot.clock import GridFrames

    return not args or isinstance(
        args[0], (GridFrames, messages.Frame, messages.FrameWithoutImages, RecordSample)
    )


def _fail_at(calls: int, gen: int, rec, exc: BaseException):
    """A wrapper raising ``exc`` at frame call number ``calls`` (0-based) made while the packer feeds episode ``gen``."""
    seen = {"n": 0}

    def wrap(fn):
        def f(*a, **kw):
            if rec.packer.episode.gen == gen and _is_frame(a):
                seen["n"] += 1
                if seen["n"] == calls + 1:
                    raise exc
            return fn(*a, **kw)

        return f

    return wrap


# -- XR frame content ---------------------------------------------------------------------------------------


class _Raises:
    @property
    def pose(self):
        raise RuntimeError("a property that raises")


def _weird_frames():
    from xrtk.devices.synthetic import SyntheticOperator, SyntheticSettings

    op = SyntheticOperator(SyntheticSettings())
    cases = {}
    for stamp in (-(2**63) - 1, 2**64, 1e30, float("nan"), float("inf"), "soon", None, [1, 2]):
        f = op.frame_at(0.3)
        f.device_stamp_ns = stamp
        cases[f"device_stamp_ns={stamp!r}"] = (f, "xr.time")
    f = op.frame_at(0.3)
    f.right.pose.position = np.array([np.nan, 0.0, 0.0])
    cases["NaN position"] = (f, "right")
    f = op.frame_at(0.3)
    f.left.pose.quaternion = np.array([0.0, 0.0, 1e39, 1.0])
    cases["beyond float32"] = (f, "left")
    f = op.frame_at(0.3)
    f.head = _Raises()
    cases["raising property"] = (f, "head")
    f = op.frame_at(0.3)
    f.left_hand.poses = np.zeros((25, 7))
    cases["wrong hand shape"] = (f, "left_hand")
    f = op.frame_at(0.3)
    f.right_hand.flags = np.full(26, 2**63 + 5, dtype=np.uint64)
    cases["huge hand flags"] = (f, "right_hand")
    f = op.frame_at(0.3)
    f.right.grip = "half"
    cases["string grip"] = (f, "right")
    f = op.frame_at(0.3)
    f.body.poses = {"not": "an array"}
    cases["dict body"] = (f, "body")
    f = op.frame_at(0.3)
    f.seq, f.input_mode, f.recv_ns = 2**70, float("nan"), "now"
    cases["scalars"] = (f, "xr.status")
    return cases


@pytest.mark.parametrize("case", list(_weird_frames()))
def test_pack_xr_stores_any_frame_content(case):
    from xrtk.plugins.lerobot import features

    frame, section = _weird_frames()[case]
    problems: list[str] = []
    out = features.pack_xr(frame, 10**12, True, problems)
    spec = features.xr_features(True)
    assert set(out) == set(spec)
    for key, f in spec.items():
        a = np.asarray(out[key])
        assert a.shape == tuple(f["shape"]), key
        assert a.dtype == (np.int64 if f["dtype"] == "int64" else np.float64), key
        assert np.isfinite(a).all() and (np.abs(a) <= np.finfo(np.float32).max).all(), key
    assert problems, "the unusable value is reported"
    names = features.XR_STATUS
    if section in names:  # a section that cannot be stored is stored as absent
        assert out["xr.status"][names.index(section)] == 0
        others = [n for n in ("head", "left", "right", "left_hand", "right_hand", "body") if n != section]
        assert all(out["xr.status"][names.index(n)] == 1 for n in others)
    if section == "xr.time":
        assert out["xr.time"][0] == 0  # unknown


def test_out_of_range_timestamps_lose_nothing(rec):
    """Fault 1: a timeStampNs beyond int64 killed the packer: no episode saved, close() hung ~30 s."""
    bad = {10: -(2**63) - 1, 11: 2**64, 12: 1e30, 13: float("nan"), 14: "soon"}

    def stamp(i, frame):
        frame.device_stamp_ns = bad.get(i, frame.device_stamp_ns)
        return frame

    feed = Feed(rec)
    _episode(rec, feed)
    _episode(rec, feed, frame_for=stamp)
    _episode(rec, feed)
    _close_within(rec)
    rows = _rows(rec)
    assert [r["length"] for r in rows] == [50, 50, 50] and not any(r["xrtk/interrupted"] for r in rows)
    assert "error" not in rec.health()
    from xrtk.plugins.lerobot import check

    ds = check.Dataset(rec.root)
    stamps = ds.read_episode(ds.episodes[1])["xr.time"][:, 0]
    invalid = int((stamps == 0).sum())
    assert invalid > 0 and (stamps[stamps != 0] > 10**18).all()  # the others are the headset's Unix ns
    assert rows[1]["xrtk/invalid_xr_frames"] == invalid and rows[0]["xrtk/invalid_xr_frames"] == 0
    _valid(rec.root)


# -- each stage fails -----------------------------------------------------------------------------------------


def _assert_only_episode_1_interrupted(rec, length_1: int = 20) -> None:
    rows = _rows(rec)
    assert [r["length"] for r in rows] == [50, length_1, 50]
    assert [r["xrtk/interrupted"] for r in rows] == [False, True, False]
    h = rec.health()
    assert "error" not in h and h["episodes_saved"] == 3 and h["episodes_interrupted"] == 1
    _valid(rec.root)


def test_an_exception_in_the_packer_ends_only_its_episode(rec, monkeypatch, caplog):
    feed = Feed(rec)
    _episode(rec, feed)
    packer = rec.packer
    monkeypatch.setattr(packer, "values", _fail_at(20, 2, rec, RuntimeError("injected"))(packer.values))
    rec.start_episode()
    feed.run(1.0, None, IMAGES)
    wait_for(lambda: not rec.recording, "the failure to end the episode")
    _episode(rec, feed)
    _close_within(rec)
    _assert_only_episode_1_interrupted(rec)
    assert len([r for r in caplog.records if "packing failed" in r.getMessage()]) == 1


def test_an_exception_in_the_writer_client_ends_only_its_episode(rec, monkeypatch):
    feed = Feed(rec)
    _episode(rec, feed)
    client = rec.packer.client
    monkeypatch.setattr(client, "send", _fail_at(20, 2, rec, TypeError("cannot pickle"))(client.send))
    rec.start_episode()
    feed.run(1.0, None, IMAGES)
    wait_for(lambda: not rec.recording, "the failure to end the episode")
    _episode(rec, feed)
    _close_within(rec)
    _assert_only_episode_1_interrupted(rec)


def test_an_exception_in_add_ends_only_its_episode(rec, monkeypatch, caplog):
    from xrtk.plugins.lerobot.clock import GridFrames

    feed = Feed(rec)
    _episode(rec, feed)
    put = rec.inbox.put

    def failing_put(item):  # add() hands grid frame 20 of episode 1 (gen 2) to the packer: it fails
        if isinstance(item, GridFrames) and item.gen == 2 and item.k == 20:
            raise RuntimeError("injected")
        put(item)

    monkeypatch.setattr(rec.inbox, "put", failing_put)
    rec.start_episode()
    feed.run(1.0, None, IMAGES)
    assert not rec.recording
    _episode(rec, feed)
    _close_within(rec)
    _assert_only_episode_1_interrupted(
        rec, length_1=21
    )  # the failing tick's grid point repeats the last frame
    assert len([r for r in caplog.records if "add() failed: RuntimeError: injected" in r.getMessage()]) == 1


def test_a_dead_packer_thread_does_not_hang_close(rec, monkeypatch):
    feed = Feed(rec)
    _episode(rec, feed)
    wait_for(lambda: rec.totals["episodes_saved"] == 1, "episode 0 saved")
    packer = rec.packer
    monkeypatch.setattr(packer, "handle", _fail_at(20, 2, rec, SystemExit("packer gone"))(packer.handle))
    rec.start_episode()
    feed.run(1.0, None, IMAGES)
    wait_for(lambda: not rec.packer.thread.is_alive(), "the packer to die")
    assert "packer thread stopped" in rec.health()["error"]
    _close_within(rec)  # the writer gets EOF and commits what it received
    rows = _rows(rec)
    assert [r["length"] for r in rows] == [50, 20] and [r["xrtk/interrupted"] for r in rows] == [False, True]
    assert rec.health()["episodes_saved"] == 2
    _valid(rec.root)


def test_a_killed_writer_process_loses_only_its_episode(rec, caplog):
    feed = Feed(rec)
    _episode(rec, feed)
    rec.start_episode()
    feed.run(0.5, None, IMAGES)
    # episode 0 commits while episode 1 records: a writer killed before that commit's journal loses it too
    wait_for(lambda: rec.totals["episodes_saved"] == 1, "episode 0 committed")
    wait_for(
        lambda: rec.writer_episode == 1 and rec.pending_frames == 0, "the writer to hold episode 1's frames"
    )
    os.kill(rec.packer.client.proc.pid, signal.SIGKILL)
    wait_for(lambda: not rec.recording, "the recorder to notice")
    _episode(rec, feed)  # a new writer process records the next episode
    _close_within(rec)
    rows = _rows(rec)
    assert [r["length"] for r in rows] == [50, 50] and not any(r["xrtk/interrupted"] for r in rows)
    h = rec.health()
    assert "error" not in h and h["episodes_saved"] == 2
    died = [r.getMessage() for r in caplog.records if "writer process died" in r.getMessage()]
    assert len(died) == 1 and "killed by SIGKILL" in died[0] and "episode it was writing is lost" in died[0]
    _valid(rec.root)  # the lost episode's partial files were removed


def test_a_writer_that_keeps_dying_stops_recording(rec):
    feed = Feed(rec)
    for _ in range(3):
        rec.start_episode()
        feed.run(0.2, None, IMAGES)
        wait_for(lambda: rec.writer_episode is not None and rec.pending_frames == 0, "the writer to start")
        os.kill(rec.packer.client.proc.pid, signal.SIGKILL)
        wait_for(lambda: not rec.recording, "the recorder to notice")
    assert "3 episodes in a row ended by failures" in rec.health()["error"]
    rec.start_episode()
    assert not rec.recording
    _close_within(rec)
    assert _rows(rec) == []


# -- the writer process ----------------------------------------------------------------------------------------


class _Replies:
    def __init__(self):
        self.msgs: list = []

    def send(self, msg):
        self.msgs.append(msg)


def test_an_exception_in_the_writer_process_ends_only_its_episode(tmp_path, monkeypatch):
    """WriterServer (the writer process's loop) in-process, fed through a real ring."""
    from xrtk.plugins.lerobot import features, layout, messages, writer

    f = {
        **features.robot_features(("a", "b")),
        **features.xr_features(False),
        "observation.images.cam": features.video_feature(16, 32, 50, "h264", {}),
        **{k: dict(v) for k, v in features.DEFAULT_FEATURES.items()},
    }
    lay = writer.RowLayout(f)
    ring = writer.Ring(str(tmp_path / "ring"), 4, lay.nf, lay.ni, [(16, 32)], create=True)
    out = _Replies()
    root = tmp_path / "ds"
    server = writer.WriterServer(
        out,
        {
            "root": str(root),
            "fps": 50,
            "min_frames": 5,
            "video": {"codec": "h264", "crf": 23, "gop": 2, "preset": "ultrafast"},
        },
    )
    server.handle(messages.Configure(f, ["observation.images.cam"], {}, ring.spec()))
    frame = writer.DatasetWriter.frame

    def failing(self, k, n, *a):
        if self.ep.gen == 2 and k == 20:
            raise RuntimeError("injected")
        return frame(self, k, n, *a)

    monkeypatch.setattr(writer.DatasetWriter, "frame", failing)
    slot = 0
    for gen in (1, 2, 3):
        assert server.handle(messages.Start("t", gen))
        for k in range(30):
            ring.image(slot, 0)[:] = (k * 8) % 256
            ring.image(slot, 0)[0, 0] = 255  # never a flat colour
            assert server.handle(messages.Frame(k, 1, slot, 0))
            slot += 1
        assert server.handle(messages.End({"frames": 30}, 5))
        server.committer.drain()  # its commit runs on the committer thread: its reply comes next
    kinds = [type(m).__name__ for m in out.msgs]
    assert kinds == ["Started", "Saved", "Started", "Interrupted", "Started", "Saved"], kinds
    r = out.msgs[3].result
    assert isinstance(r, messages.Saved) and r.length == 20 and r.interrupted and r.gen == 2
    assert out.msgs[3].why == "RuntimeError: injected"
    rows = layout.read_episodes(root)
    assert [x["length"] for x in rows] == [30, 20, 30]
    assert [x["xrtk/interrupted"] for x in rows] == [False, True, False]
    _valid(root)


def test_the_writer_dispatches_on_the_message_type(tmp_path):
    """Every message is one typed kind: anything else (an old positional tuple) is reported, never served."""
    from xrtk.plugins.lerobot import messages, writer

    out = _Replies()
    server = writer.WriterServer(out, {"root": str(tmp_path), "fps": 50})
    assert server.handle(("frame", 0, 1, 0, 0))  # the old tuple protocol
    assert server.handle(messages.Start("t", 1))  # before Configure
    assert [type(m) for m in out.msgs] == [messages.Interrupted, messages.Interrupted]
    assert out.msgs[0].why == "RuntimeError: writer got an unknown message tuple"
    assert out.msgs[1].why == "RuntimeError: writer got Start before it was configured"
    assert out.msgs[0].result == messages.Discarded("no episode in progress")
    assert not server.handle(messages.Close()) and out.msgs[-1] == messages.Closed()
