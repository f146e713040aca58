"""arm-ik on a dual UR5 (example-robot-data): tracking accuracy, limits, clutch continuity, grippers,
position/orientation-only, workspace, motion scale, watchdog reset, no oscillation out of reach."""

from __future__ import annotations

import math

import numpy as np
import pytest
from test_ik_support import BACKENDS, DT, KinematicRobot, context, dual_ur5, frame, make, step, ur5_home

from xrtk.devices.synthetic import SyntheticOperator, SyntheticSettings
from xrtk.kinematics import KinematicModel, pose_error
from xrtk.plugins.ik.mode import ArmIKMode, ArmIKSettings, ArmSettings
from xrtk.settings import from_dict


@pytest.fixture(scope="module")
def desc(tmp_path_factory):
    return dual_ur5(tmp_path_factory.mktemp("dual_ur5"))


@pytest.mark.parametrize("kw", BACKENDS, ids=lambda k: "-".join(k.values()))
def test_tracks_the_synthetic_operator_within_limits(desc, kw):
    mode, robot = make(desc, **kw)
    op = SyntheticOperator(SyntheticSettings())
    prev = robot.q.copy()
    vmax = desc.velocity_limit * DT * 1.0001
    for k in range(int(13.5 * 90)):  # one full grip cycle and the start of the next
        cmd = step(mode, robot, op.frame_at(k * DT))
        q = robot.q
        assert np.all(q >= desc.lower - 1e-9) and np.all(q <= desc.upper + 1e-9), "joint limit exceeded"
        owned = ~np.isnan(cmd.position)
        owned[[desc.index("left_finger"), desc.index("right_finger")]] = (
            False  # grippers step (safety rate-limits)
        )
        assert np.all(np.abs(q - prev)[owned] <= vmax[owned]), "velocity limit exceeded"
        prev = q.copy()
    rep = mode.report()
    for side in ("left", "right"):
        r = rep[side]
        assert r["engagements"] == 2 and r["engaged_s"] > 9.0
        # the measured state lags the target by one tick (~1.1 mm at the operator's speed)
        assert r["position_error_mm_mean"] < 2.0, r
        assert r["position_error_mm_max"] < 4.0, r
        assert r["orientation_error_deg_mean"] < 0.3, r
        assert r["ik_failures"] == 0


@pytest.mark.parametrize("kw", BACKENDS[:2], ids=lambda k: "-".join(k.values()))
def test_static_target_reached_in_mm_and_degrees(desc, kw):
    mode, robot = make(desc, **kw)
    fk = KinematicModel.of(desc)
    step(mode, robot, frame([0, 0, 0], [0, 0, 0]))
    target_l = mode.backend.targets["left"].copy()
    # move the controllers 10 cm (headset +X = robot -Y) and 20 deg (about headset +Y = robot +Z)
    for _ in range(150):
        step(mode, robot, frame(([0.1, 0, 0], ((0, 1, 0), math.radians(20))), ([0, 0.05, -0.05], None)))
    fk.set_configuration(robot.q)
    tl = mode.backend.targets["left"]
    np.testing.assert_allclose(tl[:3, 3], target_l[:3, 3] + [0, -0.1, 0], atol=1e-9)
    for side, tgt in (("left", tl), ("right", mode.backend.targets["right"])):
        dp, do = pose_error(tgt, fk.frame(fk.frame_id(f"{side}_tool0")))
        assert dp < 1e-4 and math.degrees(do) < 0.01, (side, dp, do)
    ang = math.degrees(math.acos(np.clip((np.trace(tl[:3, :3] @ target_l[:3, :3].T) - 1) / 2, -1, 1)))
    assert abs(ang - 20) < 1e-6


@pytest.mark.parametrize("kw", BACKENDS[:2], ids=lambda k: "-".join(k.values()))
def test_release_freezes_and_reengage_does_not_jump(desc, kw):
    mode, robot = make(desc, **kw)
    for k in range(60):
        step(mode, robot, frame([0.002 * k, 0, 0], [0, 0.002 * k, 0]))
    q_release = robot.q.copy()
    for _k in range(30):  # released: the controllers wander, the arms stay
        cmd = step(mode, robot, frame([0.5, 0.5, 0.5], [-0.5, 0.2, 0.1], grip=0.0))
        assert np.isnan(cmd.position[desc.indices(desc.arms["left"].joints)]).all()
    np.testing.assert_array_equal(robot.q, q_release)
    # re-engage far from where the grip was pressed first: the first command is (nearly) where the arm is
    cmd = step(mode, robot, frame([0.5, 0.5, 0.5], [-0.5, 0.2, 0.1]))
    idx = desc.indices(desc.arms["left"].joints + desc.arms["right"].joints)
    assert np.abs(cmd.position[idx] - q_release[idx]).max() < 5e-3  # only the posture task's nudge
    assert mode.report()["left"]["engagements"] == 2


def test_watchdog_reset_needs_a_fresh_clutch(desc):
    mode, robot = make(desc, backend="placo")
    for k in range(10):
        step(mode, robot, frame([0.01 * k, 0, 0], None))
    mode.reset()
    q = robot.q.copy()
    for _k in range(10):  # grip still held after the stop: nothing moves
        cmd = step(mode, robot, frame([0.2, 0, 0], None))
    np.testing.assert_array_equal(robot.q[:12], q[:12])
    step(mode, robot, frame([0.2, 0, 0], None, grip=0.0))
    step(mode, robot, frame([0.2, 0, 0], None, grip=1.0))
    assert mode.report()["left"]["engagements"] == 2
    assert cmd is not None


def test_gripper_follows_the_trigger(desc):
    mode, robot = make(desc)
    gi = desc.index("left_finger")
    for trig, expect in ((0.0, 0.04), (1.0, 0.0), (0.25, 0.03)):
        cmd = step(mode, robot, frame([0, 0, 0], [0, 0, 0], trigger=trig))
        assert cmd.position[gi] == pytest.approx(expect)
    assert "left_finger" in mode.owned_joints and "right_finger" in mode.owned_joints


@pytest.mark.parametrize("tracking", ["position", "orientation"])
@pytest.mark.parametrize("backend", ["placo", "qp"])
def test_position_only_and_orientation_only(desc, tracking, backend):
    mode, robot = make(desc, backend=backend, tracking=tracking)
    fk = KinematicModel.of(desc)
    fk.set_configuration(robot.q)
    start = fk.frame(fk.frame_id("right_tool0")).copy()
    step(mode, robot, frame(None, [0, 0, 0]))
    for _ in range(150):
        step(mode, robot, frame(None, ([0.05, 0.05, 0], ((1, 0, 0), 0.4))))
    fk.set_configuration(robot.q)
    now = fk.frame(fk.frame_id("right_tool0"))
    tgt = mode.backend.targets["right"]
    dp, do = pose_error(tgt, now)
    moved_p, moved_o = pose_error(start, now)
    if tracking == "position":
        assert dp < 1e-4 and moved_p > 0.06
    else:
        assert math.degrees(do) < 0.01 and moved_o > 0.39


def test_motion_scale_and_workspace_box(desc):
    fk = KinematicModel.of(desc)
    fk.set_configuration(ur5_home(desc))
    z0 = fk.frame(fk.frame_id("left_tool0"))[2, 3]
    mode, robot = make(desc, motion_scale=0.5, arms={"left": {"workspace_max": [10.0, 10.0, z0 + 0.1]}})
    step(mode, robot, frame([0, 0, 0], [0, 0, 0]))
    r0 = mode.backend.targets["right"][:3, 3].copy()
    step(mode, robot, frame([0, 0.4, 0], [0, 0.4, 0]))  # headset +Y = robot +Z
    np.testing.assert_allclose(mode.backend.targets["right"][:3, 3], r0 + [0, 0, 0.2], atol=1e-12)
    assert mode.backend.targets["left"][2, 3] == pytest.approx(z0 + 0.1)


@pytest.mark.parametrize("backend", ["placo", "qp"])
@pytest.mark.parametrize("direction", [[0, 0, -1.5], [0, 1.5, 0], [1.5, 0, 0]])
def test_no_oscillation_out_of_reach(desc, backend, direction):
    """The target runs 1.5 m away and stays there: the joints settle (no two-tick elbow flip)."""

    fk = KinematicModel.of(desc)

    def run(**extra):
        mode, robot = make(desc, backend=backend, **extra)
        qs, errs = [], []
        for k in range(300):
            p = np.array(direction) * min(k / 90, 1.0)
            step(mode, robot, frame(p, p))
            qs.append(robot.q.copy())
            fk.set_configuration(robot.q)
            errs.append(
                np.linalg.norm(
                    fk.frame(fk.frame_id("left_tool0"))[:3, 3] - mode.backend.targets["left"][:3, 3]
                )
            )
        d = np.diff(np.array(qs[-60:]), axis=0)
        return np.abs(d).max(), min(errs[-60:]), errs[-1]

    settled, _, final_err = run()
    assert settled < 1e-4, settled
    flip, best_err, _ = run(error_damping=0.0)
    assert flip > 0.02, "without error damping the baseline oscillation should appear (test sanity)"
    # and the damped arm still reaches as far as it can: within 5 mm of the undamped best stretch
    assert final_err < best_err + 0.005, (final_err, best_err)


def test_settings_defaults_come_from_the_description(desc):
    mode, _ = make(desc)
    assert set(mode.arms) == {"left", "right"}
    assert mode.owned_joints[:6] == desc.arms["left"].joints
    with pytest.raises(ValueError, match="no arm 'middle'"):
        ArmIKMode(ArmIKSettings(sides=["middle"]), context(desc))
    with pytest.raises(Exception, match="choose one of"):
        from_dict(ArmIKSettings, {"backend": "qp", "solver": "nosuchsolver"})
    one, _ = make(desc, sides=["right"], arms={"right": {"gripper": False}})
    assert one.owned_joints == desc.arms["right"].joints
    assert isinstance(one.arms["right"].cfg, ArmSettings)


@pytest.mark.parametrize("source", ["hand", "body"])
def test_hand_wrist_and_body_joint_sources(desc, source):
    """Targets from the tracked hand's wrist or the body's wrist joints (clutch: engaged while tracked)."""
    mode, robot = make(desc, arms={s: {"source": source} for s in ("left", "right")})
    op = SyntheticOperator(SyntheticSettings())
    for k in range(4 * 90):
        f = op.frame_at(k * DT)
        f.left.grip = f.right.grip = 0.0  # no grip at all: the clutch follows tracking, not the button
        step(mode, robot, f)
    rep = mode.report()
    for side in ("left", "right"):
        assert rep[side]["engagements"] == 1 and rep[side]["engaged_s"] > 3.9
        assert rep[side]["position_error_mm_mean"] < 2.0, rep[side]
    # tracking lost: the arm releases and holds, then re-engages without a jump
    f = op.frame_at(4.0)
    if source == "hand":
        f.left_hand.active = False
    else:
        f.body = None
    cmd = step(mode, robot, f)
    assert np.isnan(cmd.position[desc.indices(desc.arms["left"].joints)]).all()
    cmd = step(mode, robot, op.frame_at(4.0 + DT))
    assert mode.report()["left"]["engagements"] == 2


@pytest.mark.parametrize("backend", ["placo", "qp"])
def test_measured_joints_outside_their_limits_do_not_stall_the_ik(desc, backend):
    import dataclasses

    q0 = ur5_home(desc)
    i = desc.index("right_wrist_3_joint")
    upper = desc.upper.copy()
    upper[i] = q0[i]  # the wrist's upper limit where it stands ...
    desc = dataclasses.replace(desc, upper=upper)
    q0[i] += 1e-3  # ... and a simulator lets it overshoot a little
    # position only: with the wrist roll pinned at its limit the orientation could not be held
    mode = ArmIKMode(from_dict(ArmIKSettings, {"backend": backend, "tracking": "position"}), context(desc))
    robot = KinematicRobot(desc, q0)
    mode.start(robot.read())
    for k in range(60):
        step(mode, robot, frame(None, [0.002 * k, 0, 0]))
    assert mode.report()["right"]["ik_failures"] == 0
    assert mode.report()["right"]["position_error_mm_mean"] < 3.0


@pytest.mark.parametrize("backend", ["placo", "qp"])
def test_one_arm_alone_tracks_as_well(desc, backend):
    """The arm that never engaged must not weigh on the other (its task error feeds no damping)."""
    mode, robot = make(desc, backend=backend)
    for k in range(90):
        step(mode, robot, frame(None, ([0.001 * k, 0.0005 * k, 0], ((0, 1, 0), 0.003 * k))))
    rep = mode.report()
    assert rep["left"]["engagements"] == 0
    assert rep["right"]["position_error_mm_mean"] < 1.5 and rep["right"]["ik_position_error_mm_mean"] < 0.5, (
        rep["right"]
    )


def test_no_samples_are_reported_as_none(desc):
    """Grip never held (e.g. no headset): the error fields have no samples, so they are None, not 0.0."""
    mode, robot = make(desc)
    for _ in range(5):
        step(mode, robot, frame([0, 0, 0], [0, 0, 0], grip=0.0))
    rep = mode.report()
    for side in ("left", "right"):
        r = rep[side]
        assert r["engagements"] == 0 and r["engaged_s"] == 0.0
        for key in (
            "position_error_mm_mean",
            "position_error_mm_max",
            "orientation_error_deg_mean",
            "orientation_error_deg_max",
            "ik_position_error_mm_mean",
        ):
            assert r[key] is None, (key, r)
    for _ in range(3):
        step(mode, robot, frame([0, 0, 0], None))  # the left arm engages: its fields are numbers
    assert isinstance(mode.report()["left"]["position_error_mm_max"], float)
    assert mode.report()["right"]["position_error_mm_max"] is None


@pytest.mark.parametrize("hz, every", [(0.0, 1), (30.0, 3), (45.0, 2), (200.0, 1)])
def test_error_samples_at_error_sample_hz(desc, hz, every):
    """The tracking error is sampled every round(rate / error_sample_hz) ticks (0: every tick); the IK's
    own error (target vs its solution) is the distance placo's kinematics give at the solution."""
    mode, robot = make(desc, error_sample_hz=hz)
    op = SyntheticOperator(SyntheticSettings(engage_at_s=0.0, engaged_s=100.0))
    fk = KinematicModel.of(desc)
    ik_err = []
    for k in range(60):
        step(mode, robot, op.frame_at(k * DT))
        be = mode.backend
        if be.targets["left"] is not None and mode.ticks % every == 0:
            fk.set_configuration(be.q)
            ik_err.append(
                pose_error(be.targets["left"], fk.frame(fk.frame_id(desc.arms["left"].ee_frame)))[0]
            )
    arm = mode.arms["left"]
    assert arm.n_err == len(ik_err) > 0
    assert arm.sum_ik_p == pytest.approx(sum(ik_err), rel=1e-9, abs=1e-12)


def test_resync_when_the_measured_joints_drift_and_never_on_a_non_finite_one(desc):
    mode, robot = make(desc)
    op = SyntheticOperator(SyntheticSettings(engage_at_s=0.0, engaged_s=100.0))
    for k in range(30):
        step(mode, robot, op.frame_at(k * DT))
    assert mode.resyncs == 0 and mode.arms["left"].clutch.engaged
    li, ri = desc.indices(desc.arms["left"].joints), desc.indices(desc.arms["right"].joints)
    robot.q[li[0]] += 0.5  # the arm was pushed (or a limit held it back): 0.5 rad from the IK's solution
    pushed = robot.q.copy()
    step(mode, robot, op.frame_at(30 * DT))
    assert mode.resyncs == 1  # the left arm only: the IK restarted from where it is
    assert abs(mode.backend.q[li[0]] - pushed[li[0]]) <= desc.velocity_limit[li[0]] * DT * 1.001
    robot.q[ri[0]] += 0.5
    robot.q[ri[1]] = np.nan  # ... but one of its joints is not finite: no resync from it
    step(mode, robot, op.frame_at(31 * DT))
    assert mode.resyncs == 1 and np.isfinite(mode.backend.q).all()
