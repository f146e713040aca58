"""kill -9 at each step of a packed episode's commit never corrupts a finished episode.

A real recording process (the control loop, 1 s episodes, one camera) spawns its real writer
process; a ``sitecustomize`` on the writer's ``PYTHONPATH`` (written by the test, so nothing in
xrtk knows about it) makes the writer stop itself (SIGSTOP) at one step of episode 2's commit.
Once /proc shows it stopped, the test SIGKILLs the recording process and its writer together (a
power cut), checks what ``xrtk dataset validate`` says of the folder as the crash left it, runs
``xrtk dataset recover`` (what the next recording does first) and reads every finished episode
back: its rows, and its frames through its offsets into the packed video file.

The steps (docs/datasets.md, "Crash safety"): ``begin`` (the episode's video is encoded and
closed, nothing packed yet), ``packed`` (every new file version written, no journal), ``journal``
(the journal written: the commit point, no file renamed yet), ``renaming`` (two of the renames
done), ``renamed`` (all done, the journal not yet removed). Before the journal the episode is
lost and the dataset is as before it; from the journal on it is kept.
"""

from __future__ import annotations

import os
import select
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))

from dataset_helpers import (
    WAIT_S,
    Feed,
    build,
    child_pids,
    decoded_frames,
    pattern_images,
    process_state,
    wait_for,
    wait_gone,
)

HERE = Path(__file__).resolve().parent
STOP_EPISODE = 2

#: run by the writer process at start-up: stop the process at step $XRTK_TEST_STOP_AT of the commit of
#: episode $XRTK_TEST_STOP_EPISODE (layout's functions are module globals, looked up at each call)
SITECUSTOMIZE = """
import os, signal

STEP = os.environ.get("XRTK_TEST_STOP_AT")
if STEP:
    from xrtk.plugins.lerobot import layout

    EPISODE = int(os.environ["XRTK_TEST_STOP_EPISODE"])
    state = {"commits": 0, "renames": 0, "armed": False, "total": 0}

    def stop(step):
        if state["armed"] and step == STEP:
            os.kill(os.getpid(), signal.SIGSTOP)

    init, commit, write_json_atomic, replace = (
        layout.Commit.__init__, layout.Commit.commit, layout.write_json_atomic, layout.replace
    )

    def init_(self, root):
        init(self, root)
        state["armed"] = state["commits"] == EPISODE
        state["commits"] += 1
        stop("begin")

    def commit_(self):
        state["total"] = len(self.renames)
        stop("packed")
        commit(self)

    def write_json_atomic_(path, obj):
        write_json_atomic(path, obj)
        if path.name == layout.JOURNAL:
            stop("journal")

    def replace_(src, dst):
        replace(src, dst)
        if state["armed"]:
            state["renames"] += 1
            if state["renames"] == 2:
                stop("renaming")
            if state["renames"] == state["total"]:
                stop("renamed")

    layout.Commit.__init__, layout.Commit.commit = init_, commit_
    layout.write_json_atomic, layout.replace = write_json_atomic_, replace_

SLOW = float(os.environ.get("XRTK_TEST_SLOW_S", "0"))
if SLOW:  # each big step of a commit takes SLOW s longer (a big file on a slow disk)
    import time
    from xrtk.plugins.lerobot import layout, packing

    def slowed(fn):
        def f(*a, **kw):
            time.sleep(SLOW)
            return fn(*a, **kw)
        return f

    packing.write_data, packing.concat_videos = slowed(packing.write_data), slowed(packing.concat_videos)
    layout.Commit.commit = slowed(layout.Commit.commit)
"""

RECORD = """
import sys
sys.path.insert(0, {here!r})
from dataset_helpers import build
from xrtk.loop import ControlLoop

def on_tick(loop):
    if loop.ticks == 1:
        print("recording", flush=True)

ControlLoop(build({root!r}, episode_s=1.0, cameras=1), on_tick=on_tick).run(600, install_signals=False)
"""


def _hooked_env(tmp: Path, **variables: str) -> dict[str, str]:
    """The environment of a process that runs SITECUSTOMIZE with ``variables`` set."""
    hooks = tmp / "hooks"
    hooks.mkdir(exist_ok=True)
    (hooks / "sitecustomize.py").write_text(SITECUSTOMIZE)
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(hooks), *filter(None, [env.get("PYTHONPATH")])])
    env.update(variables)
    return env


def _record_until_the_writer_stops(root: Path, step: str, tmp: Path) -> None:
    """Record until the writer stopped itself at ``step`` of episode 2's commit; then kill -9 both processes."""
    env = _hooked_env(tmp, XRTK_TEST_STOP_AT=step, XRTK_TEST_STOP_EPISODE=str(STOP_EPISODE))
    with open(tmp / "log", "wb") as err:
        proc = subprocess.Popen(
            [sys.executable, "-c", RECORD.format(here=str(HERE), root=str(root))],
            start_new_session=True,
            stdout=subprocess.PIPE,
            stderr=err,
            env=env,
        )
    try:
        ready, _, _ = select.select([proc.stdout], [], [], WAIT_S)
        assert ready and proc.stdout.readline().strip() == b"recording", (tmp / "log").read_text()[-3000:]
        writers = wait_for(lambda: child_pids(proc.pid), "the writer process")
        wait_for(lambda: process_state(writers[0]) == "T", f"the writer to stop at {step!r}")
    finally:
        os.killpg(proc.pid, signal.SIGKILL)  # the recording process and its writer: a power cut
        proc.wait(10)
        proc.stdout.close()
    wait_gone(writers)


def _cli(*args: str) -> tuple[int, str]:
    out = subprocess.run(
        [sys.executable, "-m", "xrtk.cli", "dataset", *args], capture_output=True, text=True, timeout=300
    )
    return out.returncode, out.stdout + out.stderr


@pytest.mark.parametrize("step", ["begin", "packed", "journal", "renaming", "renamed"])
def test_kill_9_at_each_commit_step_keeps_every_finished_episode(tmp_path, step):
    from xrtk.plugins.lerobot import check, layout

    root = tmp_path / "ds"
    _record_until_the_writer_stops(root, step, tmp_path)
    kept = step in ("journal", "renaming", "renamed")
    code, out = _cli("validate", str(root))
    if kept:  # committed, its renames not (all) done: validate says so, and what completes it
        assert code == 1 and f"`xrtk dataset recover {root}`" in out, out
    else:  # the dataset is exactly as before the episode; its leftovers are only warnings
        assert code == 0 and ": ok (2 episodes" in out, out
    code, out = _cli("recover", str(root))
    assert code == 0, out
    assert ("completed the interrupted commit" in out) == kept, out
    assert not layout.pending_commit(root) and not list(root.rglob(f"*{layout.TMP_MARK}*"))
    code, out = _cli("validate", str(root))
    assert code == 0 and "warning" not in out, out
    ds = check.Dataset(root)
    assert [e.length for e in ds.episodes] == [50] * (STOP_EPISODE + kept)
    files = {p.relative_to(root) for p in root.rglob("*") if p.is_file() and p.suffix in (".parquet", ".mp4")}
    assert files == {  # still packed: one file of each kind
        Path("data/chunk-000/file-000.parquet"),
        Path("meta/episodes/chunk-000/file-000.parquet"),
        Path("meta/tasks.parquet"),
        Path("videos/observation.images.cam0/chunk-000/file-000.mp4"),
    }
    for ep in ds.episodes:  # every finished episode reads back whole
        d = ds.read_episode(ep)
        assert np.array_equal(d["frame_index"], np.arange(50)) and np.array_equal(
            d["index"], ep.from_index + np.arange(50)
        )
        assert len(decoded_frames(*ep.videos["observation.images.cam0"])) == 50
    assert len(decoded_frames(ds.episodes[0].videos["observation.images.cam0"][0])) == 50 * len(ds.episodes)


def test_close_waits_for_a_long_commit_that_makes_progress(tmp_path, monkeypatch, caplog):
    """close() stops a writer that makes no progress for STALL_S; the steps of a commit are progress.

    Each big step of the second episode's commit (the data file, the video concatenation, the commit
    itself) takes 4 s longer than usual, 12 s in all, with STALL_S at 6 s: the episode is saved.
    """
    from xrtk.plugins.lerobot import check, packer

    images = pattern_images(["cam0"])
    root = tmp_path / "ds"
    for slow in ("0", "4"):
        for name in ("PYTHONPATH", "XRTK_TEST_SLOW_S"):  # for the writer process the recorder starts
            monkeypatch.setenv(name, _hooked_env(tmp_path, XRTK_TEST_SLOW_S=slow)[name])
        monkeypatch.setattr(packer, "STALL_S", 6.0)
        rec = build(root, episode_s=0, cameras=1, auto_start=False).recorder
        rec.connect()
        rec.start_episode()
        Feed(rec).run(0.5, None, images)
        rec.end_episode()
        rec.close()
        assert rec.health()["episodes_saved"] == 1, rec.health()
    assert not [
        r for r in caplog.records if "did not finish" in r.getMessage() or "no progress" in r.getMessage()
    ]
    assert [e.length for e in check.Dataset(root).episodes] == [25, 25]
    assert check.validate(root).ok
