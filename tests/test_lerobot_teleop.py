"""The LeRobot teleoperator's xrtk side (no lerobot needed): the so101_lerobot pipeline stepped once
per action, in lockstep with the synthetic operator on the test's clock.

The actions are checked against the SO-101 as LeRobot reads it (``np.deg2rad`` of the degrees, the
example-robot-data URDF, pinocchio's forward kinematics), not against the teleoperator's own
conversion; the clutch, the watchdog, bad input, feedback from the robot, the units, the overrides
and a robot with a hand (the Allegro, retargeted) as well. tests/test_lerobot_teleop_lerobot.py runs
the LeRobot classes and scripts in a lerobot environment.
"""

from __future__ import annotations

import dataclasses
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))

from fakes import FakeClock
from lerobot_teleop_helpers import SO101_FEATURES, SO101_URDF, so101_ee
from scene_run import controller_displacement

from lerobot_teleoperator_xrtk.driver import TeleopDriver, pipeline_overrides
from lerobot_teleoperator_xrtk.robot import FeatureMap, FeatureSettings
from xrtk.errors import ConfigError, DeviceError
from xrtk.interfaces import XRSource
from xrtk.types import ControllerState, Pose

RATE = 30.0
#: a pose in the middle of the arm's workspace (rad), the engaged operator's start
MID = "{shoulder_lift: -1.0, elbow_flex: 1.0, wrist_flex: 0.8}"
#: the synthetic operator scaled to an SO-101's reach, engaging early
OPERATOR = ["xr.engage_at_s=0.3", "xr.amplitude=[0.04,0.03,0.04]", "xr.rotation_deg=5"]


class StepOperator(XRSource):
    """The synthetic operator's frame of tick ``k`` (the test sets it), received now on the test's
    clock; ``edit(frame)`` may change it; with ``frozen`` the last frame stays (it ages)."""

    live = False

    def __init__(self, operator, clock, rate_hz: float):
        self.operator, self.clock, self.rate_hz = operator, clock, rate_hz
        self.k = 0
        self.edit = None
        self.frozen = False
        self.frame = None

    def latest(self):
        if not self.frozen:
            f = self.operator.frame_at(self.k / self.rate_hz)
            f.seq, f.recv_ns = self.k, self.clock()
            self.frame = self.edit(f) if self.edit else f
        return self.frame


class Run:
    """A connected driver of ``so101_lerobot`` (synthetic operator, ``overrides``) on a fake clock."""

    def __init__(self, overrides=(), pipeline="so101_lerobot", operator=OPERATOR):
        self.clock = FakeClock()
        ov = pipeline_overrides(pipeline, xr="synthetic", overrides=[*operator, *overrides])
        self.driver = TeleopDriver(pipeline, ov, clock=self.clock)
        self.xr = StepOperator(self.driver.pipe.xr.operator, self.clock, RATE)
        self.driver.pipe.xr = self.xr  # the synthetic source's thread never starts
        self.driver.connect()
        self.actions: list[dict[str, float]] = []
        self.t: list[float] = []

    def step(self, n: int = 1) -> dict[str, float]:
        for _ in range(n):
            self.t.append(self.xr.k / RATE)
            self.actions.append(self.driver.action())
            self.xr.k += 1
            self.clock.advance(1.0 / RATE)
        return self.actions[-1]

    def arm(self, i: int | slice = slice(None)) -> np.ndarray:
        """The arm's five values (degrees) of the actions ``i``."""
        return np.array([[a[f] for f in SO101_FEATURES[:5]] for a in self.actions])[i]

    @property
    def operator(self):
        return self.xr.operator

    def close(self):
        return self.driver.close()


@pytest.fixture(scope="module")
def so101_fk():
    """End-effector position (m) of an SO-101 action, read as LeRobot reads it (degrees -> rad)."""
    return so101_ee()


def test_actions_are_the_so101_followers_features_in_its_units():
    run = Run([f"robot.home={MID}"])
    try:
        a = run.step()
        assert list(a) == SO101_FEATURES and all(type(v) is float for v in a.values())
        assert list(run.driver.action_features) == SO101_FEATURES
        assert run.driver.feedback_features == dict.fromkeys(SO101_FEATURES, float)
        # before the grip: the home pose, in degrees; the gripper (home 0 rad, the safety layer's smooth
        # start toward the trigger's target) on 0..100 over the URDF joint's -0.174533..1.74533 rad
        assert a["shoulder_lift.pos"] == pytest.approx(math.degrees(-1.0), abs=1e-6)
        assert a["elbow_flex.pos"] == pytest.approx(math.degrees(1.0), abs=1e-6)
        assert a["shoulder_pan.pos"] == a["wrist_roll.pos"] == 0.0
        assert a["gripper.pos"] == pytest.approx(100 * 0.174533 / (1.74533 + 0.174533), abs=0.5)
    finally:
        run.close()


def test_engaged_end_effector_follows_the_operator_as_the_ik_says(so101_fk):
    run = Run([f"robot.home={MID}"])
    try:
        run.step(round(9.0 * RATE))
        summary = run.close()
    except BaseException:
        run.close()
        raise
    op = run.operator
    ee = np.array([so101_fk(a) for a in run.actions])
    grip = np.array([op.grip(t) for t in run.t])
    on = np.flatnonzero(grip >= 1.0)
    i0, i1 = on[0] + 12, on[-1]  # 0.4 s after the grip closed: engaged and settled
    err = [
        np.linalg.norm(
            ee[i] - ee[i0] - controller_displacement(run.driver.pipe, "right", run.t[i0], run.t[i])
        )
        for i in range(i0, i1)
    ]
    err_mm = np.array(err) * 1e3
    span = np.ptp(ee[i0:i1], axis=0)
    assert span.min() > 0.05  # the operator's 8 x 8 x 6 cm path, reproduced on every axis
    assert err_mm.mean() < 4.0 and err_mm.max() < 8.0, (err_mm.mean(), err_mm.max())
    arm = summary["control_modes"]["arm"]["right"]
    assert arm["engagements"] == 1 and summary["robot"]["non_finite_commands"] == 0
    # the gripper follows the trigger (open 1.2 rad, closed -0.17 rad, on 0..100 over the URDF range)
    lo, hi = -0.174533, 1.74533
    want = [100 * (1.2 + op.frame_at(t).right.trigger * (-0.17 - 1.2) - lo) / (hi - lo) for t in run.t]
    got = [a["gripper.pos"] for a in run.actions]
    late = round(1.5 * RATE)  # past the safety layer's 1 s smooth start
    assert np.max(np.abs(np.array(got[late:]) - want[late:])) < 2.0
    assert min(got) < 5.0 and max(got) > 65.0


def test_clutch_release_holds_and_reengaging_does_not_jump():
    run = Run([f"robot.home={MID}"], operator=[*OPERATOR, "xr.cycle_s=4", "xr.engaged_s=2"])
    try:
        run.step(round(6.5 * RATE))
    finally:
        run.close()
    op, arm, t = run.operator, run.arm(), np.array(run.t)
    released = (t > 2.3 + 0.2 + 0.3) & (t < 4.3)  # the grip let go at 2.3 s (0.1 s ramp), settled
    assert released.sum() > 30
    assert np.ptp(arm[released], axis=0).max() < 0.01  # degrees: the arm stays where it was let go
    engaged = np.array([op.grip(x) >= 1.0 for x in t])
    assert np.ptp(arm[engaged & (t > 4.3)], axis=0).max() > 2.0  # and moves again once re-engaged
    step = np.abs(np.diff(arm, axis=0)).max(axis=1)
    assert step.max() < 2.0  # degrees per 1/30 s tick: no jump, at engage and re-engage alike


def test_bad_input_holds_and_the_next_good_frame_tracks():
    run = Run([f"robot.home={MID}"])
    try:
        run.step(round(2.0 * RATE))
        held = run.arm(-1)

        def corrupt(f):
            right = ControllerState(Pose(np.full(3, np.nan), np.array([0.0, 0.0, 0.0, 1.0])), grip=1.0)
            return dataclasses.replace(f, right=right)

        run.xr.edit = corrupt
        run.step(10)
        bad = run.arm(slice(-10, None))
        assert np.abs(bad - held).max() < 1.0  # degrees: the arm stops (the safety layer decelerates) ...
        assert np.ptp(bad[3:], axis=0).max() < 1e-6  # ... and holds
        run.xr.edit = None
        run.step(round(1.0 * RATE))  # the next good frame re-engages from where the arm stopped
        after = run.arm(slice(-31, None))
        assert np.abs(after[0] - bad[-1]).max() < 2.0 and np.ptp(after, axis=0).max() > 2.0
        assert np.abs(np.diff(after, axis=0)).max() < 2.0  # no jump
        assert run.driver.pipe.modes[0].report()["right"]["rejected_targets"] >= 10
        # the tracking goes stale (no new frame): the watchdog holds, and with the grip still held
        # the arm waits for a fresh press when the frames come back
        run.xr.frozen = True
        run.step(10)
        assert run.driver.loop.gate.report()["stale_ticks"] >= 1
        run.xr.frozen = False
        run.step(10)
        assert np.ptp(run.arm(slice(-12, None)), axis=0).max() < 1e-6
        assert all(math.isfinite(v) for a in run.actions for v in a.values())
    finally:
        run.close()


def test_feedback_seeds_the_state_and_asks_for_a_fresh_clutch():
    run = Run([f"robot.home={MID}"])
    try:
        run.step(round(1.5 * RATE))  # engaged, moving
        observed = {
            "shoulder_pan.pos": 20.0,
            "shoulder_lift.pos": -30.0,
            "elbow_flex.pos": 40.0,
            "wrist_flex.pos": 30.0,
            "wrist_roll.pos": 10.0,
            "gripper.pos": 50.0,
            "front": np.zeros((4, 4, 3), np.uint8),  # a camera: not a joint feature, ignored
        }
        run.driver.feedback(observed)
        a = run.step()
        for f in SO101_FEATURES[:5]:  # the robot holds where it was seen (safety re-seeded from it)
            assert a[f] == pytest.approx(observed[f], abs=1e-6), f
        run.step(round(1.0 * RATE))  # grip still held: the clutch waits for a fresh press
        assert np.abs(run.arm(-1) - run.arm(-31)).max() < 1e-6
        robot = run.driver.robot
        assert robot.reseeds == 1 and robot.observations == 1
        # a robot that follows (within observed_jump_rad): its state is taken, no re-seed
        run.driver.feedback({f: run.actions[-1][f] + 1.0 for f in SO101_FEATURES})
        run.driver.feedback({"shoulder_pan.pos": float("nan"), "elbow_flex.pos": "x"})  # refused
        assert robot.reseeds == 1 and robot.observations == 2 and robot.rejected_values == 2
    finally:
        run.close()
    with pytest.raises(DeviceError, match="not connected"):
        run.driver.action()


def test_first_observation_reseeds_the_hold():
    run = Run([f"robot.home={MID}"], operator=[*OPERATOR, "xr.engage_at_s=5"])
    try:
        run.step(3)
        run.driver.feedback({"shoulder_lift.pos": -50.0})  # near home, but the first word of the robot
        a = run.step()
        assert a["shoulder_lift.pos"] == pytest.approx(-50.0, abs=1e-6)
        assert a["elbow_flex.pos"] == pytest.approx(math.degrees(1.0), abs=1e-6)  # not observed: kept
        assert run.driver.robot.reseeds == 1
    finally:
        run.close()


@pytest.mark.parametrize(
    "unit,invert,lo_value,hi_value",
    [
        ("degrees", False, math.degrees(-0.5), math.degrees(1.5)),
        ("degrees", True, -math.degrees(-0.5), -math.degrees(1.5)),
        ("radians", False, -0.5, 1.5),
        ("range_0_100", False, 0.0, 100.0),
        ("range_0_100", True, 100.0, 0.0),
        ("range_m100_100", False, -100.0, 100.0),
        ("range_m100_100", True, 100.0, -100.0),
    ],
)
def test_units(unit, invert, lo_value, hi_value):
    from xrtk.types import RobotDescription

    desc = RobotDescription("r", ("j",), np.array([-0.5]), np.array([1.5]), np.array([1.0]))
    fm = FeatureMap.build({"j.pos": FeatureSettings("j", unit, None, invert, 3.0)}, desc)
    assert fm.to_lerobot(np.array([-0.5]))["j.pos"] == pytest.approx(lo_value + 3.0)
    assert fm.to_lerobot(np.array([1.5]))["j.pos"] == pytest.approx(hi_value + 3.0)
    q, bad = fm.from_lerobot(fm.to_lerobot(np.array([0.25])))
    assert q[0] == pytest.approx(0.25) and bad == []
    ranged = FeatureMap.build({"j.pos": FeatureSettings("j", unit, (0.0, 1.0), invert)}, desc)
    if unit.startswith("range"):
        assert ranged.to_lerobot(np.array([1.0]))["j.pos"] == pytest.approx(hi_value)


def test_overrides_xr_urdf_joints():
    ov = pipeline_overrides(
        "so101_lerobot", xr="synthetic", urdf=f"example-robot-data:{SO101_URDF}", overrides=["rate_hz=60"]
    )
    assert ov == ["xr={type: synthetic}", f'robot.urdf="example-robot-data:{SO101_URDF}"', "rate_hz=60"]
    d = TeleopDriver("so101_lerobot", ov)
    assert d.pipe.spec.xr.type == "synthetic" and d.pipe.spec.rate_hz == 60
    assert d.pipe.spec.xr.settings.engage_at_s == 1.0  # the source's own defaults
    # joints: a feature's joint renamed keeps its unit; a new feature is in degrees
    swap = {"wrist_roll.pos": "gripper", "gripper.pos": "wrist_roll"}
    d = TeleopDriver("so101_lerobot", pipeline_overrides(xr="synthetic", joints=swap))
    fm, lim = d.robot.features, d.robot.description
    assert fm.names == tuple(SO101_FEATURES)
    wrist_roll = lim.index("wrist_roll")
    assert d.robot.description.joint_names[5] == "wrist_roll"
    assert fm.to_lerobot(lim.upper)["gripper.pos"] == pytest.approx(100.0)  # range_0_100, now of wrist_roll
    assert lim.upper[5] == lim.upper[wrist_roll]
    with pytest.raises(ConfigError, match="commanded by two features"):
        TeleopDriver("so101_lerobot", pipeline_overrides(joints={"gripper.pos": "wrist_roll"}))
    with pytest.raises(ConfigError, match="no_such_joint"):
        TeleopDriver("so101_lerobot", pipeline_overrides(joints={"shoulder_pan.pos": "no_such_joint"}))
    with pytest.raises(ConfigError, match="expected the name of an XR source"):
        pipeline_overrides(xr="pico, quest")


def test_a_pipeline_that_is_not_a_teleoperator_pipeline_is_a_located_error():
    with pytest.raises(ConfigError) as exc:
        TeleopDriver("default")
    (line,) = str(exc.value).splitlines()
    assert "default.yaml:" in line and "robot.type: the xrtk teleoperator drives" in line
    assert "'lerobot-teleop'" in line and "not 'mujoco'" in line


def test_a_robot_with_a_hand_is_retargeted(tmp_path):
    """The Allegro hand as the LeRobot robot (16 joints in radians): the hand mode retargets the
    operator's closing hand onto it."""
    joints = [f"joint_{i}.0" for i in range(16)]
    features = "\n".join(f"    j{i}.pos: {{joint: {j}, unit: radians}}" for i, j in enumerate(joints))
    tips = ["link_3.0_tip", "link_7.0_tip", "link_11.0_tip", "link_15.0_tip"]
    path = tmp_path / "hand.yaml"
    path.write_text(
        f"""rate_hz: 30
xr: {{type: synthetic}}
robot:
  type: lerobot-teleop
  urdf: example-robot-data:allegro_hand_description/urdf/allegro_right_hand.urdf
  features:
{features}
control:
  - type: hand
    hands:
      right:
        joints: {joints}
        wrist_frame: palm_link
        wrist_offset: [0.0, 0.0, -0.095]
        fingertips: {tips}
        fingers: [index, middle, ring, thumb]
""",
        encoding="utf-8",
    )
    run = Run(pipeline=str(path), operator=[])
    try:
        run.step(round(4.0 * RATE))
    finally:
        run.close()
    curl = np.array([0.5 - 0.5 * math.cos(2 * math.pi * 0.25 * t) for t in run.t])  # the synthetic hand
    flex = np.array([np.mean([a[f"j{i}.pos"] for i in (1, 2, 5, 6, 9, 10)]) for a in run.actions])
    assert np.corrcoef(curl[5:], flex[5:])[0, 1] > 0.9
    assert np.ptp(flex) > 0.5  # rad: the fingers close and open


def test_package_imports_without_lerobot():
    """xrtk's plugin discovery imports the package for its robot; lerobot stays out of the process."""
    code = (
        "import sys, lerobot_teleoperator_xrtk.robot, lerobot_teleoperator_xrtk.driver; "
        "print('lerobot' in sys.modules)"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True
    )
    assert out.stdout.strip() == "False"


def test_urdf_from_a_file_beside_the_pipeline(tmp_path):
    """``urdf:`` relative to the pipeline file; its relative mesh paths are made absolute in the model
    the pipeline uses; a missing file is a located one-line error."""
    from xrtk.pipeline import resolve_pipeline_path
    from xrtk.robots.models.erd import robot_data_urdf

    text = Path(robot_data_urdf(SO101_URDF)).read_text(encoding="utf-8")
    (tmp_path / "robot").mkdir()
    (tmp_path / "robot/so101.urdf").write_text(
        text.replace("package://example-robot-data/robots/so_arm_description/", "../"), encoding="utf-8"
    )
    pipeline = resolve_pipeline_path("so101_lerobot")
    mine = tmp_path / "mine.yaml"
    mine.write_text(
        pipeline.read_text(encoding="utf-8").replace(f"example-robot-data:{SO101_URDF}", "robot/so101.urdf"),
        encoding="utf-8",
    )
    d = TeleopDriver(str(mine), pipeline_overrides(str(mine), xr="synthetic"))
    model = Path(d.robot.description.urdf).read_text(encoding="utf-8")
    assert f'filename="{(tmp_path / "meshes/so101/base_so101_v2.stl").resolve()}"' in model
    assert d.robot.features.names == tuple(SO101_FEATURES)
    with pytest.raises(ConfigError) as exc:
        TeleopDriver(str(mine), pipeline_overrides(str(mine), xr="synthetic", urdf="robot/none.urdf"))
    (line,) = str(exc.value).splitlines()
    assert "robot: urdf: cannot read" in line and "none.urdf" in line
