"""Crash safety (kill -9 mid-episode), an unwritable folder and a full disk.

The kill tests park the recording process's control loop at a known point (a number of frames into
an episode, after the writer process has received all of them) and kill it only then: what the
writer holds at the kill is fixed, whatever the machine's speed.
"""

from __future__ import annotations

import os
import select
import signal
import subprocess
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))

from dataset_helpers import WAIT_S, build, child_pids, record_until, wait_gone

HERE = Path(__file__).resolve().parent

RECORD = """
import sys, threading, time
sys.path.insert(0, {here!r})
from dataset_helpers import build
from xrtk.loop import ControlLoop

def on_tick(loop):
    rec = loop.p.recorder
    if rec.episodes_begun == {episode} + 1 and rec.episode_frames >= {frames}:
        # park the loop {frames} frames into episode {episode}, once the writer has started it and has every
        # frame, and has committed the episodes before it (a commit runs while the next episode records)
        while rec.pending_frames or rec.writer_episode != {episode} or rec.totals["episodes_saved"] < {episode}:
            time.sleep(0.005)
        print("parked", flush=True)
        threading.Event().wait()  # until the test kills this process

ControlLoop(build({root!r}, episode_s=1.0, cameras=1), on_tick=on_tick).run(600, install_signals=False)
"""


def _start_parked(root: Path, episode: int, frames: int, log: Path) -> subprocess.Popen:
    """A recording process (1 s episodes) parked ``frames`` frames into ``episode``; it printed "parked"."""
    with open(log, "wb") as err:
        proc = subprocess.Popen(
            [
                sys.executable,
                "-c",
                RECORD.format(here=str(HERE), root=str(root), episode=episode, frames=frames),
            ],
            start_new_session=True,
            stdout=subprocess.PIPE,
            stderr=err,
        )
    ready, _, _ = select.select([proc.stdout], [], [], WAIT_S)
    line = proc.stdout.readline() if ready else b""
    if line.strip() != b"parked":
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(10)
        proc.stdout.close()
        raise AssertionError(f"the recording process did not park: {log.read_text()[-3000:]}")
    return proc


def test_kill_9_of_everything_drops_the_partial_episode(tmp_path):
    from xrtk.plugins.lerobot import check

    root = tmp_path / "ds"
    proc = _start_parked(root, episode=2, frames=10, log=tmp_path / "log")
    try:
        writers = child_pids(proc.pid)
        assert writers
        os.killpg(proc.pid, signal.SIGKILL)  # the recording process and its writer: like a power cut
        proc.wait(10)
        wait_gone(writers)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
        proc.stdout.close()
    rep = check.validate(root)
    assert rep.ok, rep.errors  # every committed episode is intact and valid
    committed = check.Dataset(root).episodes
    assert [e.length for e in committed] == [50, 50]
    leftovers = [p for p in root.rglob("*") if ".xrtk-tmp" in p.name]
    assert leftovers, "the kill should have left the partial episode's files"
    # the next recording into the folder removes them and appends after the committed episodes
    record_until(root, episodes=1, frames=10, episode_s=1.0, cameras=1)
    assert not [p for p in root.rglob("*") if ".xrtk-tmp" in p.name]
    rep = check.validate(root)
    assert rep.ok and not rep.warnings, (rep.errors, rep.warnings)
    after = check.Dataset(root).episodes
    assert len(after) == 3 and [e.length for e in after[:2]] == [50, 50]


def test_kill_9_of_the_recording_process_recovers_the_partial_episode(tmp_path):
    from xrtk.plugins.lerobot import check, layout

    root = tmp_path / "ds"
    proc = _start_parked(root, episode=1, frames=20, log=tmp_path / "log")
    try:
        writers = child_pids(proc.pid)
        assert writers
        os.kill(proc.pid, signal.SIGKILL)  # only xrtk itself: its writer keeps what it received
        proc.wait(10)
        wait_gone(writers)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
        proc.stdout.close()
    rows = layout.read_episodes(root)
    assert [r["length"] for r in rows[:1]] == [50] and len(rows) == 2
    assert rows[-1]["xrtk/interrupted"] is True
    assert 20 <= rows[-1]["length"] < 50  # every frame the writer had received when the process died
    rep = check.validate(root)
    assert rep.ok and not rep.warnings, (rep.errors, rep.warnings)


def test_unwritable_folder_is_a_clear_error_before_anything_moves(tmp_path):
    from xrtk.errors import DeviceError

    blocker = tmp_path / "a-file"
    blocker.write_text("not a folder")
    with pytest.raises(DeviceError, match=r"recorder: cannot write the dataset folder .*a-file/ds"):
        record_until(blocker / "ds", episodes=1)


def test_full_disk_stops_recording_and_the_loop_runs_on(tmp_path):
    """The episode's video file is a link to /dev/full: every write fails with ENOSPC."""
    from xrtk.loop import ControlLoop
    from xrtk.plugins.lerobot import layout

    root = tmp_path / "ds"
    pipe = build(root, episode_s=0, cameras=1, auto_start=False)
    rec = pipe.recorder
    failed_at = []

    def on_tick(loop):
        if loop.ticks == 2:
            staged = layout.staging_video(
                root, "observation.images.cam0", 0
            )  # the recorder's pid in its name
            staged.parent.mkdir(parents=True, exist_ok=True)
            os.symlink(
                "/dev/full",
                staged.with_name(staged.name.replace(str(os.getpid()), str(rec.packer.client.proc.pid))),
            )
            rec.start_episode()
        if rec.failed and not failed_at:
            failed_at.append(loop.ticks)
        if failed_at and loop.ticks >= failed_at[0] + 50:
            loop.stop("ran on")

    summary = ControlLoop(pipe, on_tick=on_tick).run(WAIT_S, install_signals=False)
    h = summary["recorder"]
    assert "No space left on device" in h["error"], h
    assert "recording stopped" not in h["error"] and h["episodes_saved"] == 0
    assert not rec.recording
    # the robot loop was unaffected: it went on for 50 ticks after the failure, every tick wrote its command
    assert summary["stop_reason"] == "ran on"
    assert pipe.robot.writes >= summary["ticks"]
    assert layout.read_episodes(root) == []


def test_recording_into_an_incompatible_dataset_is_refused(tmp_path):
    from xrtk.errors import DeviceError

    root = tmp_path / "ds"
    record_until(root, episodes=1, frames=5, episode_s=0, cameras=1)
    with pytest.raises(
        DeviceError, match=r"is a dataset with feature observation.state differs .*record into another root"
    ):
        record_until(root, episodes=1, episode_s=0, cameras=1, joints=6)
    with pytest.raises(
        DeviceError,
        match=r"cameras observation.images.cam0 \(this pipeline: observation.images.cam0, "
        r"observation.images.cam1\)",
    ):
        record_until(root, episodes=1, episode_s=0, cameras=2)
