"""The xrtk teleoperator inside LeRobot: ``lerobot-teleoperate`` and ``lerobot-record`` with
``--teleop.type=xrtk`` drive a fake LeRobot robot (tests/lerobot_robot_xrtkfake: an SO-101
follower's features, every action recorded) from an emulated headset, headless, offline, loopback.

They run LeRobot's scripts in an environment that has lerobot and xrtk: ``XRTK_LEROBOT_PYTHON=
/path/to/python`` (lerobot 0.4.4 pins av and torch versions this one may not share), else this
interpreter when it has lerobot; skipped otherwise. The recorded actions are read back here and
checked against the SO-101 as LeRobot reads it (degrees -> ``np.deg2rad``, pinocchio on the
example-robot-data URDF): while the operator holds the grip, the end effector follows the
operator's controller, as tests/test_lerobot_teleop.py checks step by step.
"""

from __future__ import annotations

import functools
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from lerobot_teleop_helpers import SO101_FEATURES, so101_ee

from xrtk.devices.synthetic import SyntheticOperator, SyntheticSettings
from xrtk.pipeline import load_pipeline

TESTS = Path(__file__).resolve().parent
#: the synthetic operator, scaled to an SO-101's reach (the same in every process), slow and engaged
#: for 110 s, so a loop starved to a few Hz on a loaded machine still tracks it in one engagement
OPERATOR = {
    "engage_at_s": 0.5,
    "amplitude": [0.04, 0.03, 0.04],
    "frequency_hz": [0.05, 0.07, 0.04],
    "rotation_deg": 5.0,
    "cycle_s": 120.0,
    "engaged_s": 110.0,
}
#: the runs end after this many actions (the fake robot's Ctrl-C), not after a time
ACTIONS = 120
#: the arm starts mid-workspace; a loaded machine's stall of under 1 s does not unclutch
OVERRIDES = [
    "robot.home={shoulder_lift: -1.0, elbow_flex: 1.0, wrist_flex: 0.8}",
    "safety.max_xr_age_s=1.0",
]
TIMEOUT_S = 600


#: set to 1 (as CI does where it built the lerobot environment) and these tests fail instead of skipping
REQUIRE_ENV = "XRTK_REQUIRE_LEROBOT"


def _missing(why: str):
    if os.environ.get(REQUIRE_ENV) == "1":
        pytest.fail(f"{why} ({REQUIRE_ENV}=1)", pytrace=False)
    pytest.skip(why)


@functools.cache
def _lacks(python: str) -> str:
    """What ``python`` cannot find of lerobot and xrtk ('' when it finds both)."""
    code = "import importlib.util as u; print(' '.join(m for m in ('lerobot', 'xrtk') if u.find_spec(m) is None))"
    out = subprocess.run([python, "-c", code], capture_output=True, text=True, timeout=120, check=False)
    return out.stdout.strip() if out.returncode == 0 else f"a working interpreter ({out.stderr[-300:]})"


def lerobot_python() -> str:
    """The interpreter of an environment with lerobot and xrtk (XRTK_LEROBOT_PYTHON, else this one)."""
    python = os.environ.get("XRTK_LEROBOT_PYTHON") or sys.executable
    if not Path(python).exists():
        _missing(f"XRTK_LEROBOT_PYTHON={python} does not exist")
    lacks = _lacks(python)
    if lacks:
        _missing(
            f"{python} lacks {lacks}: set XRTK_LEROBOT_PYTHON to an environment's python with lerobot and xrtk"
        )
    return python


def run_lerobot(args: list[str], tmp_path: Path) -> subprocess.CompletedProcess:
    """``python ARGS`` in the lerobot environment: offline, headless, its caches in ``tmp_path``,
    the fake robot's package importable, not run from the checkout (whose build leftovers would shadow
    the installed xrtk's entry points)."""
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY", "PYTHONPATH")}
    env.update(
        HF_HUB_OFFLINE="1",
        HF_DATASETS_OFFLINE="1",
        HF_LEROBOT_HOME=str(tmp_path / "hf_lerobot"),
        HF_HOME=str(tmp_path / "hf"),
        PYTHONPATH=str(TESTS),
    )
    out = subprocess.run(
        [lerobot_python(), *args],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=TIMEOUT_S,
        check=False,
    )
    assert out.returncode == 0, (out.stdout[-2000:], out.stderr[-6000:])
    return out


def teleop_args(actions: Path) -> list[str]:
    operator = [f"xr.{k}={json.dumps(v)}" for k, v in OPERATOR.items()]
    return [
        "--robot.type=xrtkfake",
        "--robot.discover_packages_path=lerobot_robot_xrtkfake",
        f"--robot.actions_file={actions}",
        "--teleop.type=xrtk",
        "--teleop.discover_packages_path=lerobot_teleoperator_xrtk",
        "--teleop.xr=synthetic",
        f"--teleop.overrides={json.dumps([*operator, *OVERRIDES])}",
    ]


def recorded(actions: Path) -> tuple[np.ndarray, list[dict[str, float]]]:
    """(monotonic ns, action) of every action the fake robot received."""
    lines = [json.loads(x) for x in actions.read_text(encoding="utf-8").splitlines()]
    return np.array([x["t_ns"] for x in lines]), [x["action"] for x in lines]


def follow_errors_mm(t_s: np.ndarray, acts: list[dict[str, float]], offsets: np.ndarray) -> np.ndarray:
    """Per engaged action: |end-effector displacement - the operator's mapped controller displacement|
    since 0.4 s after the grip closed (mm), the operator's time being ``t_s + offset`` for the
    offset (of ``offsets``, s) that fits best (the time between the operator's t = 0 and the
    action's is known to a tick or is the start-up time)."""
    ee_of = so101_ee()
    ee = [ee_of(a) for a in acts]
    ee_arr = np.array(ee)
    op = SyntheticOperator(SyntheticSettings(**OPERATOR))
    mapping = load_pipeline("so101_lerobot").mapping
    best = None
    for offset in offsets:
        t = t_s + offset
        engaged = np.array([op.grip(x) >= 1.0 for x in t])
        idx = np.flatnonzero(engaged & (t > OPERATOR["engage_at_s"] + 0.1 + 0.4))
        if len(idx) < 30:
            continue
        i0 = idx[0]
        ref = op.controller_pose(t[i0], "right")[:3, 3]
        err = [
            np.linalg.norm(
                ee_arr[i] - ee_arr[i0] - mapping.vector(op.controller_pose(t[i], "right")[:3, 3] - ref)
            )
            for i in idx
        ]
        err_mm = np.array(err) * 1e3
        if best is None or np.median(err_mm) < np.median(best):
            best = err_mm
    assert best is not None, "no engaged stretch in the recorded actions"
    return best


def check_actions(acts: list[dict[str, float]]) -> None:
    """Every action is the SO-101 follower's features, finite, inside the joints' limits (degrees;
    the gripper 0..100)."""
    limits_deg = {
        "shoulder_pan.pos": 110.0,
        "shoulder_lift.pos": 100.0,
        "elbow_flex.pos": 96.83,
        "wrist_flex.pos": 95.0,
    }
    for a in acts:
        assert list(a) == SO101_FEATURES
        assert all(np.isfinite(v) for v in a.values())
        assert all(abs(a[f]) <= lim + 1e-6 for f, lim in limits_deg.items())
        assert 0.0 <= a["gripper.pos"] <= 100.0


def test_lerobot_teleoperate_drives_the_robot_from_the_headset(tmp_path):
    actions = tmp_path / "actions.jsonl"
    args = [
        "-m",
        "lerobot.scripts.lerobot_teleoperate",
        *teleop_args(actions),
        f"--robot.max_actions={ACTIONS}",
        "--fps=30",
        "--teleop_time_s=600",
    ]
    out = run_lerobot(args, tmp_path)
    assert "xrtk teleoperator: pipeline so101_lerobot" in out.stderr
    t_ns, acts = recorded(actions)
    assert len(acts) == ACTIONS
    check_actions(acts)
    # the operator's t = 0 is the synthetic source's start, shortly before LeRobot's first action
    err = follow_errors_mm((t_ns - t_ns[0]) / 1e9, acts, np.arange(0.0, 1.5, 0.005))
    assert np.median(err) < 6.0 and np.percentile(err, 90) < 12.0, (np.median(err), np.percentile(err, 90))


def test_lerobot_teleop_loop_with_a_pico_headset_on_loopback(tmp_path):
    """LeRobot's teleop loop with the xrtk teleoperator's pico source, an emulated headset app
    streaming on 127.0.0.1 (the wire protocol end to end)."""
    actions = tmp_path / "actions.jsonl"
    script = str(TESTS / "lerobot_teleop_pico.py")
    # the robot stands mid-workspace, not at the pipeline's home (the SO-101's rest): told so by
    # send_feedback before the loop, the teleoperator holds it there until the operator engages
    initial = {"shoulder_lift.pos": -57.29578, "elbow_flex.pos": 57.29578, "wrist_flex.pos": 45.83662}
    args = [json.dumps(OPERATOR), json.dumps(["safety.max_xr_age_s=1.0"]), json.dumps(initial)]
    out = run_lerobot([script, str(actions), str(ACTIONS), *args], tmp_path)
    (line,) = [x for x in out.stdout.split("\n") if "XRTK-RESULT " in x]
    result = json.loads(line.split("XRTK-RESULT ", 1)[1])
    assert result["frames_sent"] > 0 and result["xr"].get("ever_connected") is True
    t_ns, acts = recorded(actions)
    assert len(acts) == ACTIONS
    check_actions(acts)
    first = acts[0]
    for f in SO101_FEATURES[:5]:
        assert first[f] == pytest.approx(initial.get(f, 0.0), abs=1e-4), f
    # the operator's t = 0 is known in the robot's clock; the offsets cover the link and a tick
    err = follow_errors_mm((t_ns - result["t0_ns"]) / 1e9, acts, np.arange(-0.2, 0.2, 0.005))
    assert np.median(err) < 6.0 and np.percentile(err, 90) < 12.0, (np.median(err), np.percentile(err, 90))


def test_lerobot_record_writes_the_teleoperated_actions(tmp_path):
    import pyarrow.parquet as pq

    actions = tmp_path / "actions.jsonl"
    root = tmp_path / "dataset"
    args = [
        "-m",
        "lerobot.scripts.lerobot_record",
        *teleop_args(actions),
        "--dataset.repo_id=local/xrtk_teleop",
        f"--dataset.root={root}",
        "--dataset.single_task=follow the headset",
        "--dataset.num_episodes=1",
        "--dataset.episode_time_s=4",
        "--dataset.reset_time_s=0",
        "--dataset.fps=30",
        "--dataset.video=false",
        "--dataset.push_to_hub=false",
        "--play_sounds=false",
    ]
    run_lerobot(args, tmp_path)
    _, acts = recorded(actions)
    info = json.loads((root / "meta/info.json").read_text(encoding="utf-8"))
    assert info["total_episodes"] == 1 and info["fps"] == 30 and info["robot_type"] == "xrtkfake"
    assert info["features"]["action"]["names"] == SO101_FEATURES
    table = pq.read_table(sorted((root / "data").rglob("*.parquet"))[0])
    rows = np.array(table.column("action").to_pylist())
    state = np.array(table.column("observation.state").to_pylist())
    assert info["total_frames"] == len(rows) == len(acts) > 1  # 4 s: 120 frames, fewer on a loaded machine
    sent = np.array([[a[f] for f in SO101_FEATURES] for a in acts], dtype=np.float32)
    np.testing.assert_array_equal(rows.astype(np.float32), sent)  # the dataset holds what the robot got
    np.testing.assert_array_equal(state[1:].astype(np.float32), sent[:-1])  # the robot followed each one
    assert table.column("task_index").to_pylist() == [0] * len(rows)
    check_actions(acts)
    assert np.ptp(sent[:, :5], axis=0).max() > 1.0  # degrees: the operator moved the arm
