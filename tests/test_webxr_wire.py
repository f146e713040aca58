"""The page's binary tracking message decoded into XRFrames in the pico source's conventions (no browser)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from xrtk.devices.webxr import wire
from xrtk.plausibility import KINDS as IMPLAUSIBLE_KINDS
from xrtk.plausibility import KindCounter, PlausibilityLimits
from xrtk.types import HAND_JOINT_NAMES, INPUT_CONTROLLERS, INPUT_HANDS, INPUT_HEAD

Q45Y = (0.0, math.sin(math.pi / 8), 0.0, math.cos(math.pi / 8))  # 45 degrees about +Y


def decoder(**kw) -> wire.TrackingDecoder:
    clock = iter(range(10**9, 10**12, 10**7))  # 10 ms apart: the speed check never trips
    return wire.TrackingDecoder(
        wire.bad_input(),
        KindCounter(IMPLAUSIBLE_KINDS),
        PlausibilityLimits(),
        clock=lambda: next(clock),
        **kw,
    )


def hand25(offset=(0.0, 0.0, 0.0)) -> tuple[np.ndarray, np.ndarray, int]:
    poses = np.zeros((25, 7))
    poses[:, 0] = np.arange(25) * 0.01 + offset[0]
    poses[:, 1] = 1.0 + offset[1]
    poses[:, 2] = -0.3 - np.arange(25) * 0.002 + offset[2]
    poses[:, 3:] = Q45Y
    radii = 0.005 + np.arange(25) * 0.0001
    return poses, radii, (1 << 25) - 1


def test_head_and_controllers_pass_in_the_pico_frame_and_conventions():
    d = decoder()
    msg = wire.encode(
        7,
        1.7e12,
        1234.5,
        head=(0.01, -0.02, 0.03, *Q45Y),
        controllers={
            "left": {
                "pose": (-0.2, -0.3, -0.4, 0, 0, 0, 1),
                "trigger": 0.25,
                "squeeze": 0.75,
                "axes": (0, 0, 0.5, -0.8),
                "pressed": 1 << wire.B_PRIMARY | 1 << wire.B_THUMBSTICK,
            },
            "right": {"pose": (0.2, -0.3, -0.4, *Q45Y), "pressed": 1 << wire.B_SECONDARY},
        },
    )
    f = d.decode(msg)
    assert f is not None and f.source == "webxr" and f.seq == 7
    np.testing.assert_allclose(f.head.pose.position, (0.01, -0.02, 0.03), atol=1e-6)
    np.testing.assert_allclose(f.head.pose.quaternion, Q45Y, atol=1e-6)
    assert f.head.status == 3
    left, right = f.left, f.right
    np.testing.assert_allclose(left.pose.position, (-0.2, -0.3, -0.4), atol=1e-6)
    assert left.trigger == pytest.approx(0.25) and left.grip == pytest.approx(0.75)
    # WebXR's thumbstick y is + when pulled back; the app's (and xrtk's) + when pushed forward
    np.testing.assert_allclose(left.axis, (0.5, 0.8), atol=1e-6)
    assert left.primary and left.axis_click and not left.secondary and not left.menu
    assert right.secondary and not right.primary
    assert f.input_mode == INPUT_CONTROLLERS and f.app_focus
    assert f.device_stamp_ns == 1_700_000_000_000_000_000
    assert f.predict_time_us == pytest.approx(1234.5e3)
    with pytest.raises(ValueError):
        left.pose.position[0] = 1.0  # published frames are read-only


def test_hands_become_26_openxr_joints_with_a_derived_palm_and_radii():
    d = decoder()
    poses, radii, mask = hand25()
    f = d.decode(wire.encode(1, 1.0, hands={"right": (poses, radii, mask)}))
    assert f is not None and f.right_hand is not None and f.left_hand is None
    h = f.right_hand
    assert f.input_mode == INPUT_HANDS and h.active and h.fresh
    assert HAND_JOINT_NAMES[1] == "wrist" and wire.WEBXR_JOINT_NAMES[0] == "wrist"
    np.testing.assert_allclose(h.poses[1:], poses, atol=1e-6)
    mc, px = wire.MIDDLE_METACARPAL, wire.MIDDLE_PROXIMAL
    np.testing.assert_allclose(h.poses[0, :3], (poses[mc, :3] + poses[px, :3]) / 2, atol=1e-6)
    np.testing.assert_allclose(h.poses[0, 3:], poses[mc, 3:], atol=1e-6)
    np.testing.assert_allclose(h.radii[1:], radii, atol=1e-7)
    assert h.radii[0] == pytest.approx(radii[mc])
    assert (h.flags == wire.TRACKED).all()
    # the same sample again is stale, like the app path's repeated hand
    again = d.decode(wire.encode(2, 2.0, hands={"right": (poses, radii, mask)}))
    assert again.right_hand.fresh is False and again.right_hand.updated_ns == h.updated_ns
    np.testing.assert_allclose(wire.webxr_hand_to_openxr(poses), h.poses, atol=1e-6)


def test_a_joint_the_page_did_not_get_has_no_flags_and_the_identity():
    d = decoder()
    poses, radii, mask = hand25()
    poses[4, 3:] = 0.0  # the page writes zeros where it got no pose
    f = d.decode(wire.encode(1, 1.0, hands={"left": (poses, radii, mask & ~(1 << 4))}))
    h = f.left_hand
    assert h.flags[5] == 0 and h.radii[5] == 0.0
    np.testing.assert_allclose(h.poses[5], (0, 0, 0, 0, 0, 0, 1))
    assert h.flags[4] == wire.TRACKED


def test_head_only():
    f = decoder().decode(wire.encode(1, 1.0, head=(0, 0, 0, 0, 0, 0, 1), extra_flags=wire.EMULATED))
    assert f.input_mode == INPUT_HEAD and f.head.status == 1 and not f.app_focus


def test_bad_messages_are_dropped_and_counted_by_kind():
    d = decoder(max_bytes=4096)
    good = wire.encode(5, 1.0, head=(0, 0, 0, 0, 0, 0, 1))
    assert d.decode(good) is not None
    assert d.decode(b"WX") is None  # shorter than the header
    assert d.decode(b"XX" + good[2:]) is None  # magic
    assert d.decode(good[:2] + b"\x09" + good[3:]) is None  # version
    assert d.decode(good + b"\0") is None  # size does not match the flags
    assert d.decode(b"\0" * 5000) is None  # oversize
    assert d.decode(wire.encode(5, 2.0, head=(0, 0, 0, 0, 0, 0, 1))) is None  # seq not increasing
    assert d.decode(wire.encode(4, 2.0, head=(0, 0, 0, 0, 0, 0, 1))) is None
    f = d.decode(wire.encode(6, 2.0, head=(math.nan, 0, 0, 0, 0, 0, 1)))
    assert f is not None and f.head is None  # the section goes, the frame stays
    f = d.decode(wire.encode(7, 3.0, head=(0, 0, 0, 0, 0, 0, 2)))
    assert f.head is None
    f = d.decode(wire.encode(8, 4.0, head=(0, 0, 0, 0, 0, 0, 0)))
    assert f.head is None
    f = d.decode(
        wire.encode(9, 5.0, controllers={"left": {"pose": (0, 0, 0, 0, 0, 0, 1), "trigger": math.inf}})
    )
    assert f.left is None
    assert d.decode(wire.encode(10, math.nan)) is None
    counts = d.bad.snapshot()
    assert counts == {
        "malformed": 4,
        "oversize": 1,
        "out_of_order": 2,
        "nonfinite": 3,
        "bad_quaternion": 1,
        "untracked": 1,
    }


def test_the_app_paths_plausibility_limits_apply():
    d = decoder()
    f = d.decode(wire.encode(1, 1.0, head=(50.0, 0, 0, 0, 0, 0, 1)))  # beyond max_radius_m (10 m)
    assert f.head is None
    f = d.decode(wire.encode(2, 2.0, controllers={"right": {"pose": (0, 0, 0, 0, 0, 0, 1), "trigger": 3.0}}))
    assert f.right is None
    poses, radii, mask = hand25()
    radii[3] = 0.5  # beyond max_joint_radius_m
    f = d.decode(wire.encode(3, 3.0, hands={"left": (poses, radii, mask)}))
    assert f.left_hand is None
    assert d.checker.counts.snapshot() == {"grip": 1, "hand": 1, "position": 1}


def test_a_menu_button_counts_only_where_the_profile_exposes_one():
    d = decoder()
    msg = wire.encode(1, 1.0, controllers={"left": {"pose": (0, 0, 0, 0, 0, 0, 1), "pressed": 1 << 6}})
    assert d.decode(msg).left.menu is False
    d.menu_button = 6
    msg = wire.encode(2, 1.0, controllers={"left": {"pose": (0, 0, 0, 0, 0, 0, 1), "pressed": 1 << 6}})
    assert d.decode(msg).left.menu is True


def test_the_largest_message_is_what_the_page_allocates():
    poses, radii, mask = hand25()
    c = {"pose": (0, 0, 0, 0, 0, 0, 1)}
    msg = wire.encode(
        1, 1.0, head=(0, 0, 0, 0, 0, 0, 1), controllers={"left": c, "right": c},
        hands={"left": (poses, radii, mask), "right": (poses, radii, mask)},
    )  # fmt: skip
    assert len(msg) == wire.MAX_MESSAGE == 1776


def test_the_same_operator_decodes_alike_through_the_app_path_and_the_page():
    """A pipeline switches from type: pico to type: webxr by one line: the scripted operator's frames,
    sent the app's way and the page's way, decode to the same poses, analog values and buttons."""
    from xrtk.devices.synthetic import SyntheticOperator, SyntheticSettings
    from xrtk.devices.xrobotoolkit.decode import TrackingDecoder as AppDecoder
    from xrtk.devices.xrobotoolkit.encode import tracking_payload

    op = SyntheticOperator(SyntheticSettings(engage_at_s=0.1, cycle_s=1.0, engaged_s=0.5))
    app, page = AppDecoder(), decoder()
    for k in range(40):
        f = op.frame_at(0.05 * k)
        a = app.decode_payload(tracking_payload(f, exact=False)).frame
        b = page.decode(wire.encode_xrframe(f, k + 1, 1.7e12 + k))
        assert b is not None
        for side in ("left", "right"):
            ca, cb = a.controller(side), b.controller(side)
            np.testing.assert_allclose(cb.pose.position, ca.pose.position, atol=1e-6)
            np.testing.assert_allclose(cb.pose.quaternion, ca.pose.quaternion, atol=1e-6)
            np.testing.assert_allclose(cb.axis, ca.axis, atol=1e-6)
            assert (cb.grip, cb.trigger) == pytest.approx((ca.grip, ca.trigger), abs=1e-6)
            assert (cb.primary, cb.secondary, cb.axis_click) == (ca.primary, ca.secondary, ca.axis_click)
        np.testing.assert_allclose(b.head.pose.position, a.head.pose.position, atol=1e-6)
