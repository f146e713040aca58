"""hand: retargeting error on OpenXR-shaped hands (Allegro), target sets, mimic coupling, stale holds,
and the dex-retargeting backend on the same settings (skipped when the optional extra is missing)."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

from xrtk.devices.synthetic import synthetic_hand
from xrtk.interfaces import BuildContext
from xrtk.kinematics import mimic_joints
from xrtk.plugins.hand.keypoints import hand_keypoints
from xrtk.plugins.hand.mode import HandMode, HandSettings
from xrtk.plugins.hand.retarget import FastRetargeter, RetargetSpec, box_qp
from xrtk.robots.models.erd import robot_data_urdf
from xrtk.settings import from_dict
from xrtk.types import (
    HAND_JOINT_COUNT,
    HandDescription,
    HandState,
    MimicJoint,
    RobotCommand,
    RobotDescription,
    RobotState,
    XRFrame,
    axis_angle_matrix,
)

JOINTS = tuple(f"joint_{i}.0" for i in range(16))
TIPS = ("link_15.0_tip", "link_3.0_tip", "link_7.0_tip", "link_11.0_tip")  # thumb, index, middle, ring
ALLEGRO = HandDescription(JOINTS, TIPS, "palm_link", wrist_offset=(0.0, 0.0, -0.095))


def allegro_urdf() -> str:
    return robot_data_urdf("allegro_hand_description/urdf/allegro_right_hand.urdf")


def coupled_allegro(tmp_path: Path) -> str:
    """The Allegro hand with each finger's last joint coupled to the one before (q3 = 0.8 q2 + 0.05),
    like the INSPIRE hand's linkage-driven distal joints."""
    text = Path(allegro_urdf()).read_text()
    for finger in (0, 4, 8):
        src, dst = f"joint_{finger + 2}.0", f"joint_{finger + 3}.0"
        text = re.sub(
            rf'(<joint name="{re.escape(dst)}"[^>]*>)',
            rf'\1<mimic joint="{src}" multiplier="0.8" offset="0.05"/>',
            text,
        )
    p = tmp_path / "allegro_coupled.urdf"
    p.write_text(text)
    return str(p)


def description(urdf: str) -> RobotDescription:
    n = len(JOINTS)
    return RobotDescription(
        "allegro",
        JOINTS,
        np.full(n, -1.0),
        np.full(n, 2.0),
        np.full(n, 5.0),
        urdf=urdf,
        hands={"right": ALLEGRO},
    )


def hand_frame(curl: float, seq: int, active=True, fresh=True, flags=15) -> XRFrame:
    wrist = np.eye(4)
    wrist[:3, :3] = axis_angle_matrix((0, 1, 0), 0.4) @ axis_angle_matrix((1, 0, 0), -0.3)  # any wrist pose
    wrist[:3, 3] = [0.2, -0.3, -0.4]
    hs = HandState(
        poses=synthetic_hand(wrist, curl, "right"),
        flags=np.full(HAND_JOINT_COUNT, flags),
        active=active,
        fresh=fresh,
        updated_ns=seq,
    )
    return XRFrame(right_hand=hs, seq=seq)


def run_mode(desc, settings: dict, curls) -> tuple[HandMode, list[np.ndarray]]:
    mode = HandMode(from_dict(HandSettings, settings), BuildContext(description=desc))
    state = RobotState(desc.joint_names, np.zeros(16), np.zeros(16))
    out = []
    for k, c in enumerate(curls):
        cmd = RobotCommand.empty(desc.joint_names)
        mode.update(hand_frame(c, k + 1), state, cmd, 1 / 90)
        out.append(cmd.position.copy())
    return mode, out


def fingertip_errors(mode: HandMode, curls) -> np.ndarray:
    sd = mode.sides["right"]
    errs = []
    for k, c in enumerate(curls):
        cmd = RobotCommand.empty(mode.sides["right"].names)
        mode.update(hand_frame(c, 1000 + k), None, cmd, 1 / 90)
        kp = hand_keypoints(hand_frame(c, 0).right_hand.poses, sd.rotation)
        errs.append(sd.r.fingertip_error(kp))
    return np.array(errs)


CURLS = list(0.5 - 0.5 * np.cos(np.linspace(0, 2 * np.pi, 120)))  # open -> fist -> open


@pytest.mark.parametrize("target,tol_mm", [("vector", 10.0), ("position", 10.0), ("dexpilot", 15.0)])
def test_fingertip_error_on_openxr_hands(target, tol_mm):
    desc = description(allegro_urdf())
    mode, cmds = run_mode(desc, {"target": target}, CURLS[:5])
    err = fingertip_errors(mode, CURLS)
    assert 1e3 * err.mean() < tol_mm, (target, 1e3 * err.mean(axis=0))
    # the open hand is the worst case: Allegro's index and ring fingers sit 55 mm either side of the
    # middle one (a human's ~20 mm) and cannot adduct enough, so straight fingers miss by 3-6 cm
    assert 1e3 * err.max() < 70.0
    q = np.array(cmds)
    assert np.all(q >= mode.sides["right"].r.hand.lower - 1e-9) and np.all(
        q <= mode.sides["right"].r.hand.upper + 1e-9
    )


def test_fingers_curl_with_the_human_hand():
    desc = description(allegro_urdf())
    _, cmds = run_mode(desc, {}, [0.0] * 30 + [1.0] * 30)
    open_q, fist_q = cmds[29], cmds[-1]
    flex = [JOINTS.index(f"joint_{i}.0") for i in (1, 2, 5, 6, 9, 10)]  # proximal + middle flexion
    assert np.all(fist_q[flex] - open_q[flex] > 0.3), (open_q[flex], fist_q[flex])


def test_alpha_scales_the_human_hand():
    desc = description(allegro_urdf())
    m1, _ = run_mode(desc, {"alpha": 1.0}, [0.0] * 20)
    m2, _ = run_mode(desc, {"alpha": 1.3}, [0.0] * 20)
    kp = hand_keypoints(hand_frame(0.0, 0).right_hand.poses)
    v1 = m1.sides["right"].r.hand.vectors(m1.sides["right"].r.z)[0]
    v2 = m2.sides["right"].r.hand.vectors(m2.sides["right"].r.z)[0]
    # a longer human hand (alpha) asks the robot fingers to reach further from the wrist
    assert np.linalg.norm(v2, axis=1).mean() > np.linalg.norm(v1, axis=1).mean() + 0.005
    assert kp.shape == (21, 3)


def test_mimic_coupling_holds(tmp_path):
    urdf = coupled_allegro(tmp_path)
    assert mimic_joints(Path(urdf).read_text())["joint_3.0"] == MimicJoint("joint_2.0", 0.8, 0.05)
    desc = description(urdf)
    mode, cmds = run_mode(desc, {}, CURLS)
    r = mode.sides["right"].r
    assert "joint_3.0" not in r.hand.independent and len(r.hand.independent) == 13
    for q in cmds:
        for f in (0, 4, 8):
            assert q[f + 3] == pytest.approx(0.8 * q[f + 2] + 0.05, abs=1e-12)
        assert np.all(q[[3, 7, 11]] <= 1.618 + 1e-9)  # the coupled joints' own limits hold too
    err = fingertip_errors(mode, CURLS)
    assert 1e3 * err.mean() < 15.0


def test_stale_or_low_confidence_hand_holds():
    desc = description(allegro_urdf())
    mode = HandMode(from_dict(HandSettings, {}), BuildContext(description=desc))
    state = RobotState(desc.joint_names, np.zeros(16), np.zeros(16))
    cmd = RobotCommand.empty(desc.joint_names)
    mode.update(hand_frame(0.3, 1), state, cmd, 1 / 90)
    assert not np.isnan(cmd.position).any()
    for f in (
        hand_frame(0.9, 2, active=False),
        hand_frame(0.9, 3, fresh=False),
        hand_frame(0.9, 4, flags=0),
        None,
    ):
        cmd = RobotCommand.empty(desc.joint_names)
        mode.update(f, state, cmd, 1 / 90)
        assert np.isnan(cmd.position).all(), "a stale hand must hold (write nothing)"
    same = hand_frame(0.3, 1)
    cmd = RobotCommand.empty(desc.joint_names)
    mode.update(same, state, cmd, 1 / 90)  # the same sample again: no new solve
    assert np.isnan(cmd.position).all()
    assert mode.report()["right"]["retargets"] == 1 and mode.report()["right"]["held_ticks"] == 3


def test_box_qp_matches_a_reference_solver():
    qpsolvers = pytest.importorskip("qpsolvers")
    rng = np.random.default_rng(0)
    for _ in range(20):
        a = rng.normal(size=(10, 10))
        H = a @ a.T + 0.1 * np.eye(10)
        g = rng.normal(size=10) * 3
        lb, ub = -rng.uniform(0, 1, 10), rng.uniform(0, 1, 10)
        x, _ = box_qp(H, g, lb, ub)
        ref = qpsolvers.solve_qp(H, g, lb=lb, ub=ub, solver="daqp")
        np.testing.assert_allclose(x, ref, atol=1e-7)


def test_settings_errors():
    desc = RobotDescription("nohand", ("a",), np.zeros(1), np.ones(1), np.ones(1))
    with pytest.raises(ValueError, match="no hands"):
        HandMode(HandSettings(), BuildContext(description=desc))
    with pytest.raises(ValueError, match="fingertips"):
        HandMode(
            HandSettings(
                hands={
                    "right": from_dict(HandSettings, {"hands": {"right": {"urdf": allegro_urdf()}}}).hands[
                        "right"
                    ]
                }
            ),
            BuildContext(
                description=RobotDescription(
                    "x",
                    JOINTS,
                    np.zeros(16),
                    np.ones(16),
                    np.ones(16),
                    hands={"right": HandDescription(JOINTS)},
                )
            ),
        )


def test_dex_retargeting_backend_same_settings():
    pytest.importorskip("dex_retargeting", reason="optional extra xrtk[dex] not installed")
    desc = description(allegro_urdf())
    fast, _ = run_mode(desc, {"backend": "fast"}, CURLS[:5])
    dex, _ = run_mode(desc, {"backend": "dex-retargeting"}, CURLS[:5])
    e_fast = fingertip_errors(fast, CURLS[::4]).mean()
    e_dex = fingertip_errors(dex, CURLS[::4]).mean()
    assert e_dex < 0.015 and e_fast <= 1.2 * e_dex + 1e-3, (e_fast, e_dex)
    dex.close()


def test_spec_validation():
    with pytest.raises(ValueError, match="choose one of"):
        RetargetSpec(allegro_urdf(), JOINTS, "palm_link", TIPS, target="nope")
    with pytest.raises(ValueError, match="unknown finger"):
        RetargetSpec(allegro_urdf(), JOINTS, "palm_link", TIPS, fingers=("thumb", "index", "middle", "pinky"))
    assert isinstance(FastRetargeter(RetargetSpec(allegro_urdf(), JOINTS, "palm_link", TIPS)).z, np.ndarray)


def test_scene_hands_default_everything_from_the_description():
    """The mujoco scenes' hands (Allegro, and a Shadow-like hand whose distal joints are coupled):
    fingers, hand axes, wrist frame and couplings all come from the description and the URDF."""
    models = pytest.importorskip("xrtk.robots.models")
    for name, tol_mm in (("allegro_hand", 10.0), ("shadow_hand", 8.0)):
        try:
            desc = models.get_scene(name).description
        except KeyError:
            pytest.skip(f"no scene {name}")
        mode = HandMode(HandSettings(), BuildContext(description=desc))
        sd = mode.sides["right"]
        assert sd.spec.fingers[0 if name == "shadow_hand" else 3] == "thumb"
        state = RobotState(desc.joint_names, np.zeros(len(desc.joint_names)), np.zeros(len(desc.joint_names)))
        errs = []
        for k, c in enumerate(CURLS * 2):
            cmd = RobotCommand.empty(desc.joint_names)
            f = hand_frame(c, k + 1)
            mode.update(f, state, cmd, 1 / 90)
            if k >= len(CURLS):
                errs.append(sd.r.fingertip_error(hand_keypoints(f.right_hand.poses, sd.rotation)).mean())
            for f, m in sd.r.hand.mimic.items():
                qf, ql = sd.r.hand.joint_values(sd.r.z, (f, m.leader))
                assert qf == pytest.approx(m.multiplier * ql + m.offset, abs=1e-12)
        assert 1e3 * np.mean(errs) < tol_mm, (name, 1e3 * np.mean(errs))
        if name == "shadow_hand":
            assert sd.r.hand.mimic and set(sd.r.hand.above_wrist) == {"rh_WRJ2", "rh_WRJ1"}
            assert "rh_WRJ1" not in mode.owned_joints  # the wrist is not the hand mode's to move


def test_dex_backend_without_the_extra_is_a_clear_error(monkeypatch):
    import sys

    monkeypatch.setitem(sys.modules, "dex_retargeting", None)
    monkeypatch.setitem(sys.modules, "dex_retargeting.retargeting_config", None)
    with pytest.raises(ValueError, match=r"pip install 'xrtk\[dex\]'"):
        HandMode(
            from_dict(HandSettings, {"backend": "dex-retargeting"}),
            BuildContext(description=description(allegro_urdf())),
        )


def test_no_solves_report_none():
    """A hand that was never tracked has no solve time to report (None, not 0.0)."""
    desc = description(allegro_urdf())
    mode = HandMode(from_dict(HandSettings, {}), BuildContext(description=desc))
    state = RobotState(desc.joint_names, np.zeros(16), np.zeros(16))
    mode.update(hand_frame(0.3, 1, active=False), state, RobotCommand.empty(desc.joint_names), 1 / 90)
    assert mode.report()["right"]["solve_us_mean"] is None
    mode.update(hand_frame(0.3, 2), state, RobotCommand.empty(desc.joint_names), 1 / 90)
    assert mode.report()["right"]["solve_us_mean"] > 0


HAND_BACKENDS = ["fast", "dex-retargeting"]


def backend_mode(backend: str) -> HandMode:
    if backend == "dex-retargeting":
        pytest.importorskip("dex_retargeting", reason="optional extra xrtk[dex] not installed")
    return HandMode(
        from_dict(HandSettings, {"backend": backend}), BuildContext(description=description(allegro_urdf()))
    )


def corrupt(f: XRFrame, where: str, value: float) -> XRFrame:
    p = f.right_hand.poses
    if where == "tip":
        p[10, 0] = value  # a fingertip position
    elif where == "wrist":
        p[1, :3] = value  # the wrist position: every keypoint is relative to it
    else:
        p[1, 3:7] = value  # the wrist orientation
    return f


def update(mode: HandMode, f: XRFrame | None, q: np.ndarray | None = None) -> np.ndarray:
    state = RobotState(JOINTS, np.zeros(16) if q is None else q, np.zeros(16))
    cmd = RobotCommand.empty(JOINTS)
    mode.update(f, state, cmd, 1 / 90)
    return cmd.position


@pytest.mark.parametrize("backend", HAND_BACKENDS)
@pytest.mark.parametrize("where", ["tip", "wrist", "wrist quaternion"])
@pytest.mark.parametrize("value", [np.nan, np.inf, -1e300, 1e20, 5.0])
def test_corrupt_hand_sample_holds_and_the_next_one_retargets(backend, where, value):
    """A sample with a non-finite or impossible joint (a fingertip 5 m from the wrist, a quaternion
    of norm 5) is refused: the hand holds, and the next good sample retargets as if nothing happened."""
    mode = backend_mode(backend)
    hand = mode.sides["right"].r.hand
    open_q = update(mode, hand_frame(0.0, 1))
    assert np.isfinite(open_q).all()
    assert np.isnan(update(mode, corrupt(hand_frame(0.9, 2), where, value))).all()
    for k in range(10):
        fist_q = update(mode, hand_frame(1.0, 3 + k))
    assert np.isfinite(fist_q).all() and np.all(fist_q >= hand.lower.min() - 1e-9)
    flex = [JOINTS.index(f"joint_{i}.0") for i in (1, 2, 5, 6, 9, 10)]
    assert np.all(fist_q[flex] - open_q[flex] > 0.3)
    rep = mode.report()["right"]
    assert rep["rejected"] == 1 and rep["resets"] == 0 and rep["failures"] == 0, rep


@pytest.mark.parametrize("backend", HAND_BACKENDS)
def test_poisoned_retargeter_state_is_reset_from_the_measured_joints(backend):
    mode = backend_mode(backend)
    sd = mode.sides["right"]
    update(mode, hand_frame(0.5, 1))
    if backend == "fast":
        sd.r.z[:] = np.nan
    else:
        sd.r.retargeting.last_qpos[:] = np.nan
    measured = np.full(16, 0.2)
    q = update(mode, hand_frame(0.5, 2), measured)
    assert np.isfinite(q).all()
    rep = mode.report()["right"]
    assert rep["resets"] == 1, rep
    assert np.isfinite(update(mode, hand_frame(0.6, 3))).all()


def test_singular_solve_holds_instead_of_raising():
    """beta 0 and a finger that no target moves: a singular step must not stop the control loop."""
    desc = description(allegro_urdf())
    mode = HandMode(from_dict(HandSettings, {"beta": 0.0}), BuildContext(description=desc))
    for k in range(5):
        q = update(mode, hand_frame(0.3 + 0.1 * k, k + 1))
        assert np.isnan(q).all() or np.isfinite(q).all()
