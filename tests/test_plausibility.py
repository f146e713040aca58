"""xrtk.plausibility: the limits every XR frame must satisfy, the speed check, the counters."""

from __future__ import annotations

import copy
import logging

import numpy as np
import pytest

from xrtk.devices.xrobotoolkit import emulator
from xrtk.errors import ConfigError
from xrtk.plausibility import (
    KINDS,
    KindCounter,
    PlausibilityChecker,
    PlausibilityLimits,
    problems,
    reference_points,
)
from xrtk.settings import from_dict

MS = 1_000_000
LIMITS = PlausibilityLimits()


def full_frame(t: float = 1.234):
    """The emulator's full frame as a writable copy, to be made implausible in place (the checker
    runs on frames being built; a published frame is read-only)."""
    return copy.deepcopy(emulator.full_frame(t))


def frame_at(t_ms: float, dx: float = 0.0, recv_ms: float | None = None, stamp_ms: float | None = None):
    """The full frame with everything moved ``dx`` m along x, received ``recv_ms`` (default ``t_ms``)
    after an arbitrary origin (1 s: never 0, which means "no receive time")."""
    f = full_frame(1.0)
    for pose in [f.head.pose, f.left.pose, f.right.pose] + [t.pose for t in f.trackers.values()]:
        pose.position[0] += dx
    for a in (f.left_hand.poses, f.right_hand.poses, f.body.poses):
        a[:, 0] += dx
    f.recv_ns = int((1000.0 + (t_ms if recv_ms is None else recv_ms)) * MS)
    f.device_stamp_ns = 0 if stamp_ms is None else int(10**18 + stamp_ms * MS)
    return f


def test_defaults_and_settings_validation():
    assert LIMITS.max_radius_m == 10.0 and LIMITS.max_speed_m_s == 20.0
    lim = from_dict(PlausibilityLimits, {"max_radius_m": 3.0, "max_speed_m_s": 5})
    assert lim.max_radius_m == 3.0 and lim.max_speed_m_s == 5.0
    with pytest.raises(ConfigError, match=r"max_radius_m: must be >= 0.1"):
        from_dict(PlausibilityLimits, {"max_radius_m": -1.0})
    with pytest.raises(ConfigError, match="unknown field 'max_speed'"):
        from_dict(PlausibilityLimits, {"max_speed": 5})


def test_limits_are_a_section_of_the_pico_settings():
    from xrtk.devices.xrobotoolkit.server import ServerSettings

    s = from_dict(ServerSettings, {"limits": {"max_radius_m": 4.0}})
    assert s.limits.max_radius_m == 4.0 and s.limits.max_speed_m_s == 20.0
    with pytest.raises(ConfigError, match=r"limits\.max_speed_m_s: must be <= 10000"):
        from_dict(ServerSettings, {"limits": {"max_speed_m_s": 1e9}})


def test_a_plausible_frame_has_no_problems():
    assert problems(full_frame(2.0), LIMITS) == []


@pytest.mark.parametrize(
    "change,expected",
    [
        (lambda f: setattr(f.left, "grip", 1e300), [("left", "grip")]),
        (lambda f: setattr(f.right, "trigger", float("nan")), [("right", "grip")]),
        (lambda f: f.left.axis.__setitem__(1, -1.5), [("left", "axis")]),
        (lambda f: f.head.pose.position.__setitem__(2, 1e300), [("head", "position")]),
        (lambda f: f.right.pose.position.__setitem__(0, float("nan")), [("right", "position")]),
        (lambda f: f.left_hand.poses.__setitem__((20, 1), 11.0), [("left_hand", "position")]),
        (lambda f: setattr(f.right_hand, "scale", 50.0), [("right_hand", "hand")]),
        (lambda f: f.left_hand.radii.__setitem__(3, -0.01), [("left_hand", "hand")]),
        (lambda f: f.body.poses.__setitem__((23, 0), -10.5), [("body", "position")]),
        (lambda f: f.body.angular_acceleration.__setitem__((4, 2), 1e7), [("body", "velocity")]),
        (lambda f: setattr(f, "device_stamp_ns", 2**63), [("frame", "timestamp")]),
        (lambda f: setattr(f, "predict_time_us", -1e17), [("frame", "timestamp")]),
    ],
)
def test_each_range(change, expected):
    f = full_frame(2.0)
    change(f)
    assert problems(f, LIMITS) == expected


def test_tracker_ranges_name_the_tracker():
    f = full_frame(2.0)
    sn = next(iter(f.trackers))
    f.trackers[sn].velocity[4] = -2e6
    assert problems(f, LIMITS) == [(f"tracker {sn}", "velocity")]
    f.trackers[sn].pose.position[:] = 20.0
    assert problems(f, LIMITS) == [(f"tracker {sn}", "position")]


def test_checker_removes_sections_counts_and_clips():
    checker = PlausibilityChecker()
    f = full_frame(2.0)
    f.left.grip, f.right.trigger, f.right.axis[0] = 7.0, 1.0004, -1.0009
    sn = next(iter(f.trackers))
    f.trackers[sn].pose.position[1] = 1e300
    out = checker.check(f)
    assert out is f and f.left is None and sn not in f.trackers and len(f.trackers) == 2
    assert f.right.trigger == 1.0 and f.right.axis[0] == -1.0  # within analog_tolerance: clipped in
    assert checker.counts.snapshot() == {"grip": 1, "position": 1}
    f = full_frame(2.0)
    f.device_stamp_ns = -(2**63) - 1
    assert checker.check(f) is None and checker.counts.get("timestamp") == 1


def test_every_kind_is_documented_and_logged_once(caplog):
    counts = KindCounter(KINDS, logging.getLogger("xrtk.test"), "test")
    with caplog.at_level(logging.WARNING, "xrtk.test"):
        for _ in range(3):
            counts.add("speed", "left")
        assert counts.add("position", "head") is True and counts.add("position") is False
    assert counts.snapshot() == {"position": 2, "speed": 3}
    assert [r.getMessage().split(":")[1].strip() for r in caplog.records] == [
        KINDS["speed"],
        KINDS["position"],
    ]


def test_a_first_occurrence_can_carry_its_traceback(caplog):
    counts = KindCounter({"boom": "exceptions"}, logging.getLogger("xrtk.test"), "test")
    with caplog.at_level(logging.WARNING, "xrtk.test"):
        try:
            raise ValueError("x")
        except ValueError as exc:
            counts.add("boom", "detail", exc_info=exc)
            counts.add("boom", "detail", exc_info=exc)
    (rec,) = caplog.records
    assert rec.exc_info is not None and rec.exc_info[0] is ValueError


# ---- the speed check --------------------------------------------------------------------------


def test_speed_is_checked_against_the_last_accepted_sample():
    c = PlausibilityChecker()
    assert c.check(frame_at(0)).left is not None
    assert c.check(frame_at(11, 0.05)).left is not None  # 4.5 m/s
    jump = c.check(frame_at(22, 4.05))  # 4 m in 11 ms
    assert jump.head is None and jump.left is None and jump.right is None and jump.body is None
    assert jump.left_hand is None and jump.trackers == {}
    assert c.counts.get("speed") == 6 + 3  # head, 2 controllers, 2 wrists, pelvis, 3 trackers
    back = c.check(frame_at(33, 0.06))  # compared with the sample at 11 ms, not the jump
    assert back.left is not None and back.head is not None and back.trackers
    later = c.check(frame_at(33 + 250, 4.5))  # 4.44 m in 250 ms: 17.8 m/s, reachable again
    assert later.left is not None and c.counts.get("speed") == 9


def test_frames_bunched_by_the_network_are_timed_by_the_headset_stamps():
    c = PlausibilityChecker()
    c.check(frame_at(0, 0.0, recv_ms=100.0, stamp_ms=0.0))
    # 0.4 m since the last, received 1 ms later, stamped 30 ms later by the headset: 13 m/s
    f = c.check(frame_at(0, 0.4, recv_ms=101.0, stamp_ms=30.0))
    assert f.left is not None and c.counts.snapshot() == {}
    # the headset's stamps may only explain up to CLOCK_SLACK_S: a stamp 5 s later does not excuse 4 m
    f = c.check(frame_at(0, 4.4, recv_ms=102.0, stamp_ms=5030.0))
    assert f.left is None and c.counts.get("speed") > 0


def test_samples_closer_than_the_minimum_dt_may_move_a_little():
    c = PlausibilityChecker()
    c.check(frame_at(100.0))
    assert c.check(frame_at(100.001, 0.19)).left is not None  # 0.19 m < 20 m/s * 10 ms
    assert c.check(frame_at(100.002, 0.6)).left is None


def test_frames_without_a_receive_time_are_not_speed_checked():
    c = PlausibilityChecker()
    f, g = frame_at(0), frame_at(11, 4.0)
    f.recv_ns = g.recv_ns = 0  # a file or a test
    c.check(f)
    assert c.check(g).left is not None


def test_a_wrist_without_valid_position_is_not_a_speed_reference():
    f = full_frame(1.0)
    assert "left_hand" in reference_points(f)
    f.left_hand.flags[1] = 0
    assert "left_hand" not in reference_points(f)
    c = PlausibilityChecker()
    c.check(frame_at(0))
    g = frame_at(11, 3.0)
    g.left_hand.flags[1] = 0  # the wrist position is not valid: nothing to compare
    assert c.check(g).left_hand is not None


def test_reset_forgets_the_references():
    c = PlausibilityChecker()
    c.check(frame_at(0))
    c.reset()
    assert c.check(frame_at(11, 4.0)).left is not None


def test_limits_are_configurable():
    c = PlausibilityChecker(PlausibilityLimits(max_radius_m=1.0, max_speed_m_s=1.0))
    f = frame_at(0)
    f.head.pose.position[:] = [0.0, 1.5, 0.0]
    assert c.check(f).head is None
    assert c.check(frame_at(100, 0.2)).left is None  # 2 m/s > 1 m/s
    assert np.isfinite(LIMITS.max_rate)
