"""Crash safety (kill -9 mid-episode), an unwritable folder and a full disk."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))

from dataset_helpers import record_run

HERE = Path(__file__).resolve().parent

RECORD = """
import sys
sys.path.insert(0, {here!r})
from dataset_helpers import record_run
record_run({root!r}, duration=60, episode_s=1.0, cameras=1)
"""


def _start(root: Path) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-c", RECORD.format(here=str(HERE), root=str(root))],
                            start_new_session=True, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)


def _wait_episodes(root: Path, n: int, proc: subprocess.Popen, timeout: float = 30.0) -> list[dict]:
    from xrtk.plugins.lerobot import layout

    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        assert proc.poll() is None, proc.stderr.read().decode() if proc.stderr else ""
        try:
            eps = layout.read_episodes(root)
        except OSError:
            eps = []
        if len(eps) >= n:
            return eps
        time.sleep(0.05)
    raise AssertionError(f"no {n} episodes after {timeout} s")


def _wait_gone(pids: list[int], timeout: float = 20.0) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        alive = []
        for p in pids:
            try:
                os.kill(p, 0)
                with open(f"/proc/{p}/stat") as fh:
                    if fh.read().split(")")[-1].split()[0] != "Z":
                        alive.append(p)
            except (ProcessLookupError, FileNotFoundError):
                pass
        if not alive:
            return
        time.sleep(0.05)
    raise AssertionError(f"processes {pids} still running")


def _writer_pids(parent: int) -> list[int]:
    out = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                stat = (d / "stat").read_text()
            except OSError:
                continue
            if int(stat.split(")")[-1].split()[1]) == parent:
                out.append(int(d.name))
    return out


def test_kill_9_of_everything_drops_the_partial_episode(tmp_path):
    from xrtk.plugins.lerobot import check

    root = tmp_path / "ds"
    proc = _start(root)
    try:
        before = _wait_episodes(root, 2, proc)
        time.sleep(0.5)  # mid-way through the third episode
        writers = _writer_pids(proc.pid)
        os.killpg(proc.pid, signal.SIGKILL)  # the recording process and its writer: like a power cut
        proc.wait(10)
        _wait_gone(writers)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
        proc.stderr.close()
    rep = check.validate(root)
    assert rep.ok, rep.errors  # every committed episode is intact and valid
    committed = check.Dataset(root).episodes
    assert len(committed) >= 2
    assert [e.length for e in committed[:2]] == [b["length"] for b in before[:2]]
    leftovers = [p for p in root.rglob("*") if ".xrtk-tmp" in p.name]
    assert leftovers, "the kill should have left the partial episode's files"
    # the next recording into the folder removes them and appends after the committed episodes
    record_run(root, duration=0.5, episode_s=1.0, cameras=1)
    assert not [p for p in root.rglob("*") if ".xrtk-tmp" in p.name]
    rep = check.validate(root)
    assert rep.ok and not rep.warnings, (rep.errors, rep.warnings)
    after = check.Dataset(root).episodes
    assert len(after) == len(committed) + 1
    assert [e.length for e in after[:len(committed)]] == [e.length for e in committed]


def test_kill_9_of_the_recording_process_recovers_the_partial_episode(tmp_path):
    from xrtk.plugins.lerobot import check, layout

    root = tmp_path / "ds"
    proc = _start(root)
    try:
        _wait_episodes(root, 1, proc)
        time.sleep(0.6)
        writers = _writer_pids(proc.pid)
        assert writers
        os.kill(proc.pid, signal.SIGKILL)  # only xrtk itself: its writer keeps what it received
        proc.wait(10)
        _wait_gone(writers)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
        proc.stderr.close()
    rows = layout.read_episodes(root)
    assert rows[-1]["xrtk/interrupted"] is True
    assert 0 < rows[-1]["length"] < 50
    rep = check.validate(root)
    assert rep.ok and not rep.warnings, (rep.errors, rep.warnings)


def test_unwritable_folder_is_a_clear_error_before_anything_moves(tmp_path):
    from xrtk.errors import DeviceError

    blocker = tmp_path / "a-file"
    blocker.write_text("not a folder")
    with pytest.raises(DeviceError, match=r"recorder: cannot write the dataset folder .*a-file/ds"):
        record_run(blocker / "ds", duration=0.5)


def test_full_disk_stops_recording_and_the_loop_runs_on(tmp_path):
    """The episode's video file is a link to /dev/full: every write fails with ENOSPC."""
    from dataset_helpers import pipeline_text, registry
    from xrtk.loop import ControlLoop
    from xrtk.pipeline import build_pipeline, load_pipeline
    from xrtk.plugins.lerobot import layout

    root = tmp_path / "ds"
    text = pipeline_text(root, episode_s=0, cameras=1).replace("auto_start: true", "auto_start: false")
    pipe = build_pipeline(load_pipeline("t.yaml", registry=registry(), text=text))
    rec = pipe.recorder

    def on_tick(loop):
        if loop.ticks == 2:
            video = layout.video_path(root, "observation.images.cam0", 0)
            video.parent.mkdir(parents=True, exist_ok=True)
            layout_tmp = video.with_name(f"{video.name}{layout.TMP_MARK}{rec._proc.pid}")
            os.symlink("/dev/full", layout_tmp)
            rec.start_episode()

    summary = ControlLoop(pipe, on_tick=on_tick).run(1.5, install_signals=False)
    h = summary["recorder"]
    assert "No space left on device" in h["error"], h
    assert "recording stopped" not in h["error"] and h["episodes_saved"] == 0
    assert not rec.recording
    # the robot loop was unaffected: it ran the whole time at its rate
    assert summary["stop_reason"] == "duration reached"
    assert summary["ticks"] >= 0.9 * 1.5 * 90
    assert pipe.robot.writes >= summary["ticks"]  # every tick wrote its command (plus the hold at the end)
    assert layout.read_episodes(root) == []


def test_recording_into_an_incompatible_dataset_is_refused(tmp_path):
    from xrtk.errors import DeviceError

    root = tmp_path / "ds"
    record_run(root, duration=0.4, episode_s=0, cameras=1)
    with pytest.raises(DeviceError, match=r"is a dataset with feature observation.state differs .*record into another root"):
        record_run(root, duration=0.4, episode_s=0, cameras=1, joints=6)
    with pytest.raises(DeviceError, match=r"cameras observation.images.cam0 \(this pipeline: observation.images.cam0, "
                                          r"observation.images.cam1\)"):
        record_run(root, duration=0.4, episode_s=0, cameras=2)
