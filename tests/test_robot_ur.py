"""The ``ur`` adapter against a fake ur_rtde (rtde_control / rtde_receive) and a loopback Robotiq URCap."""

from __future__ import annotations

import sys
import threading
import time

import fake_sdks
import numpy as np
import pytest

from xrtk.errors import DeviceError, MissingDependencyError
from xrtk.interfaces import BuildContext
from xrtk.robots.hardware import ServoStream
from xrtk.robots.models.parts import UR5E_JOINTS
from xrtk.robots.ur import URArmSettings, URBackend, URSettings, gripper_to_counts
from xrtk.types import RobotCommand


@pytest.fixture
def gripper():
    g = fake_sdks.FakeRobotiq()
    yield g
    g.close()


def make(monkeypatch, gripper, clock=None, **kw):
    fake_sdks.install(monkeypatch, fake_sdks.ur_modules())
    arms = {
        "left": URArmSettings(host="127.0.0.1", gripper_port=gripper.port, mount_xyz=(0, 0.3, 0.8)),
        "right": URArmSettings(host="127.0.0.2", gripper=False, mount_xyz=(0, -0.3, 0.8)),
    }
    timing = {"clock": clock.clock, "sleep": clock.sleep} if clock is not None else {}
    return URBackend(URSettings(arms=arms, **kw), BuildContext(rate_hz=100.0), **timing)


def test_missing_sdk_names_the_extra(monkeypatch):
    monkeypatch.setitem(sys.modules, "rtde_control", None)  # import fails
    r = URBackend(URSettings(), BuildContext())
    assert r.description.arms["right"].ee_frame == "right_ee"  # description needs no SDK
    with pytest.raises(MissingDependencyError, match=r'pip install "xrtk\[ur\]"'):
        r.connect()


def test_dual_arm_two_rtde_instances_servoj_units_and_gripper(monkeypatch, gripper):
    r = make(monkeypatch, gripper, speed=0.4, acceleration=0.6, lookahead_time=0.05, gain=500.0)
    d = r.description
    assert d.joint_names[:7] == (*(f"left_{j}" for j in UR5E_JOINTS), "left_gripper")
    assert (
        " ".join(UR5E_JOINTS)
        == "shoulder_pan_joint shoulder_lift_joint elbow_joint wrist_1_joint wrist_2_joint wrist_3_joint"
    )
    r.connect()
    ctl = {c.host: c for c in fake_sdks.FakeRTDEControl.instances}
    assert set(ctl) == {"127.0.0.1", "127.0.0.2"} and ctl["127.0.0.1"].frequency == 500.0
    assert gripper.lines[:2] == ["SET ACT 1", "SET GTO 1"] and "SET SPE 255 FOR 100" in gripper.lines
    s = r.read()
    target = s.position.copy()
    target[d.index("left_elbow_joint")] += 0.005
    target[d.index("left_gripper")] = 0.0425  # closed
    r.write(RobotCommand(d.joint_names, target))
    name, q, speed, acc, dt, look, gain = ctl["127.0.0.1"].calls[-1]
    assert name == "servoJ" and (speed, acc, dt, look, gain) == (0.4, 0.6, 0.01, 0.05, 500.0)
    np.testing.assert_allclose(q, target[d.indices(d.arms["left"].joints)])
    assert ctl["127.0.0.2"].calls[-1][0] == "servoJ"
    assert "SET POS 255" in gripper.lines
    r.write(RobotCommand(d.joint_names, target))
    assert gripper.lines.count("SET POS 255") == 1  # unchanged gripper target: not resent
    assert r.read().position[d.index("left_gripper")] == pytest.approx(0.0425)  # GET POS read back
    r.close()
    assert ctl["127.0.0.1"].names()[-3:] == ["servoStop", "stopScript", "disconnect"]
    r.close()  # twice is fine


def test_step_limit_under_the_safety_layer(monkeypatch, gripper):
    r = make(monkeypatch, gripper, max_joint_speed=0.5)
    d = r.description
    r.connect()
    s = r.read()
    target = s.position.copy()
    i = d.index("right_shoulder_pan_joint")
    target[i] += 1.0  # a jump
    r.write(RobotCommand(d.joint_names, target))
    ctl = {c.host: c for c in fake_sdks.FakeRTDEControl.instances}["127.0.0.2"]
    q = ctl.calls[-1][1]
    assert q[0] - s.position[i] == pytest.approx(0.5 * 0.01)  # 0.5 rad/s at 100 Hz
    assert r.health()["step_clamps"] == 1
    r.close()


def test_hold_stops_servoing_and_resumes_from_measured(monkeypatch, gripper):
    r = make(monkeypatch, gripper)
    d = r.description
    r.connect()
    s = r.read()
    r.write(RobotCommand(d.joint_names, s.position.copy(), hold=True))
    ctl = {c.host: c for c in fake_sdks.FakeRTDEControl.instances}["127.0.0.1"]
    assert ctl.calls[-1] == ("servoStop", 10.0)
    ctl.receive.q = ctl.receive.q + 0.2  # someone moved the arm while it held
    r.write(RobotCommand(d.joint_names, r.read().position))
    np.testing.assert_allclose(ctl.calls[-1][1], ctl.receive.q)  # no jump back to the old target
    r.close()


def test_settings_bounds_follow_ur_rtde_ranges():
    from xrtk.settings import field_docs

    docs = {name: doc for name, _, _, doc in field_docs(URSettings)}
    assert "look-ahead" in docs["lookahead_time"]
    import dataclasses

    meta = {f.name: f.metadata for f in dataclasses.fields(URSettings)}
    assert (meta["lookahead_time"]["min"], meta["lookahead_time"]["max"]) == (0.03, 0.2)
    assert (meta["gain"]["min"], meta["gain"]["max"]) == (100.0, 2000.0)
    assert (
        gripper_to_counts(-1.0) == 0 and gripper_to_counts(1.0) == 255 and gripper_to_counts(0.02125) == 128
    )


def test_hostile_targets_never_reach_servoj(monkeypatch, gripper):
    """NaN ("no new target") and +-inf (garbage) keep each joint's previous target; servoJ gets finite values."""
    r = make(monkeypatch, gripper)
    d = r.description
    r.connect()
    s = r.read()
    r.write(RobotCommand(d.joint_names, s.position.copy()))
    bad = s.position.copy()
    bad[d.index("left_elbow_joint")] = np.inf
    bad[d.index("right_elbow_joint")] = np.nan
    bad[d.index("left_gripper")] = -np.inf
    r.write(RobotCommand(d.joint_names, bad))
    ctl = {c.host: c for c in fake_sdks.FakeRTDEControl.instances}
    np.testing.assert_allclose(ctl["127.0.0.1"].calls[-1][1], s.position[d.indices(d.arms["left"].joints)])
    np.testing.assert_allclose(ctl["127.0.0.2"].calls[-1][1], s.position[d.indices(d.arms["right"].joints)])
    assert r.health()["non_finite_commands"] == 1
    r.close()


# -- servo streaming at the controller's rate --------------------------------------------------------
class ThreadTime:
    """Time that moves only when the servo thread sleeps (no wall clock): each sleep(s) advances it by s."""

    def __init__(self):
        self.now = 0.0

    def clock(self):
        return self.now

    def sleep(self, s):
        self.now += s


class Recorder:
    """The stream's two callbacks, recording (time, point) per send and the time of each stop."""

    def __init__(self, t):
        self.t, self.sent, self.stops = t, [], []

    def send(self, q):
        self.sent.append((self.t[0], np.array(q)))

    def stop(self):
        self.stops.append(self.t[0])


def stream(t, max_speed=100.0, timeout=0.05):
    rec = Recorder(t)
    st = ServoStream("ur", rec.send, rec.stop, 500.0, 0.01, max_speed, timeout, clock=lambda: t[0])
    return st, rec


def run(st, t, until):
    """Servo slots every 2 ms up to ``until`` (what the thread does, driven by hand)."""
    while t[0] < until - 1e-12:
        t[0] = round(t[0] + 0.002, 9)
        with st.lock:
            st.step(t[0])


def test_stream_interpolates_one_control_period_and_stays_at_the_newest_target():
    t = [0.0]
    st, rec = stream(t)
    a, b = np.zeros(2), np.array([0.1, -0.2])
    st.target(a)
    run(st, t, 0.01)
    st.target(b)  # at t = 0.01: reached one control period (10 ms) later
    run(st, t, 0.03)
    times = [round(x, 3) for x, _ in rec.sent]
    points = dict(zip(times, (p for _, p in rec.sent)))
    np.testing.assert_allclose(points[0.012], a + 0.2 * (b - a), atol=1e-12)
    np.testing.assert_allclose(points[0.016], a + 0.6 * (b - a), atol=1e-12)
    np.testing.assert_array_equal(points[0.02], b)  # exactly the target, not a rounding beyond it
    assert all(np.array_equal(points[x], b) for x in times if x >= 0.02)  # and there it stays
    assert times == [round(0.002 * k, 3) for k in range(1, 16)]  # one servo call per 2 ms slot


def test_stream_never_passes_the_newest_target_and_keeps_the_speed_limit():
    """Random targets at random times: each point lies between the previous point and the newest target."""
    rng = np.random.default_rng(7)
    t = [0.0]
    st, rec = stream(t, max_speed=2.0, timeout=1.0)
    goal = rng.uniform(-1, 1, 6)
    st.target(goal)
    prev = goal
    for _ in range(400):
        if rng.random() < 0.2:
            goal = np.clip(prev + rng.uniform(-0.05, 0.05, 6), -1, 1)
            st.target(goal)
        n = len(rec.sent)
        run(st, t, t[0] + 0.002)
        if len(rec.sent) > n:
            p = rec.sent[-1][1]
            lo, hi = np.minimum(prev, goal), np.maximum(prev, goal)
            assert np.all(p >= lo - 1e-12) and np.all(p <= hi + 1e-12)
            assert np.abs(p - prev).max() <= 2.0 * 0.002 + 1e-12
            prev = p


def test_the_segment_follows_the_loops_actual_interval():
    """A loop ticking every 20 ms (synchronised to a 50 Hz source) is streamed over ~20 ms, not 10."""
    t = [0.0]
    st, rec = stream(t, timeout=0.1)
    for k in range(13):
        st.target(np.array([0.001 * k]))
        run(st, t, 0.02 * (k + 1))
    assert st.period_s == pytest.approx(0.02 - 0.01 * 0.75**12)  # smoothed from one control period
    st.target(np.array([0.1]))
    start = rec.sent[-1][1][0]  # where the stream stood: the previous target
    run(st, t, t[0] + 0.01)
    frac = (rec.sent[-1][1][0] - start) / (0.1 - start)
    assert 0.45 < frac < 0.55  # half way after half the interval


def test_a_stale_target_stops_the_stream_and_the_next_one_resumes_from_there():
    t = [0.0]
    st, rec = stream(t, timeout=0.05)
    st.target(np.array([0.3]))
    run(st, t, 0.2)
    assert rec.stops == [pytest.approx(0.052)] and st.stale_stops == 1  # the first slot past 50 ms
    assert max(x for x, _ in rec.sent) <= 0.05 + 1e-9  # nothing sent once stale
    n = len(rec.sent)
    st.target(np.array([0.4]))
    run(st, t, t[0] + 0.004)
    assert len(rec.sent) == n + 2 and 0.3 < rec.sent[-1][1][0] < 0.4  # from where it stopped, toward 0.4


def test_a_hold_stops_the_stream_and_an_error_surfaces_once_asked():
    t = [0.0]
    st, rec = stream(t)
    st.target(np.array([0.1]))
    run(st, t, 0.004)
    st.stop()
    n = len(rec.sent)
    run(st, t, 0.05)
    assert len(rec.sent) == n and rec.stops == []  # the caller stops the robot itself on a hold

    def broken(q):
        raise RuntimeError("RTDE control script is not running")

    st2 = ServoStream("ur", broken, rec.stop, 500.0, 0.01, 1.0, 0.05, clock=lambda: t[0])
    st2.target(np.array([0.1]))
    run(st2, t, t[0] + 0.002)
    assert rec.stops == [t[0]]  # the robot is stopped at once
    with pytest.raises(DeviceError, match="ur: the servo stream failed: RTDE control script is not running"):
        st2.check()


def wait_until(pred, what, timeout=10.0):
    """Wait for the servo thread (which runs on ThreadTime, not on the wall clock) to reach a state."""
    end = time.monotonic() + timeout
    while not pred():
        assert time.monotonic() < end, f"timed out waiting for {what}"
        time.sleep(0.001)


def test_ur_streams_servoj_at_500_hz_from_its_thread(monkeypatch, gripper):
    """servo_rate_hz 500 at a 100 Hz loop: servoJ(time=0.002) every 2 ms, reaching the target in 10 ms."""
    clock = ThreadTime()
    r = make(monkeypatch, gripper, clock=clock, servo_rate_hz=500.0, speed=0.4, gain=500.0)
    d = r.description
    r.connect()
    ctl = {c.host: c for c in fake_sdks.FakeRTDEControl.instances}["127.0.0.2"]
    stamps: list[float] = []
    servo = ctl.servoJ
    ctl.servoJ = lambda *a: (stamps.append(clock.now), servo(*a))[1]
    start = r.read().position
    target = start.copy()
    i = d.index("right_shoulder_pan_joint")
    target[i] += 0.005  # within the 1 rad/s x 10 ms step limit
    r.write(RobotCommand(d.joint_names, target))
    wait_until(lambda: "servoStop" in ctl.names(), "the stale stop (no second target came)")
    streamed = [c for c in ctl.calls if c[0] == "servoJ"]
    assert {c[2:] for c in streamed} == {(0.4, 0.5, 0.002, 0.1, 500.0)}
    np.testing.assert_allclose(np.diff(stamps), 0.002, atol=1e-12)  # one call per 2 ms slot
    assert streamed[0][1][0] == pytest.approx(start[i])  # the segment starts where the arm is
    assert streamed[5][1][0] == pytest.approx(target[i]) == streamed[-1][1][0]  # reached after 10 ms, kept
    assert stamps[-1] - stamps[0] <= 0.1 + 1e-9  # servoStop once the loop was silent for servo_timeout_s
    assert r.health()["servo_stale_stops"] == 1 and r.health()["servo_rate_hz"] == 500.0
    r.write(RobotCommand(d.joint_names, target, hold=True))
    assert ctl.calls[-1] == ("servoStop", 10.0)
    thread = r.stream._thread
    r.close()
    assert not thread.is_alive() and ctl.names()[-3:] == ["servoStop", "stopScript", "disconnect"]


def test_ur_stream_error_surfaces_on_the_next_write(monkeypatch, gripper):
    clock = ThreadTime()
    r = make(monkeypatch, gripper, clock=clock, servo_rate_hz=500.0)
    d = r.description
    r.connect()
    ctl = {c.host: c for c in fake_sdks.FakeRTDEControl.instances}["127.0.0.1"]
    failed = threading.Event()

    def servo_j(*a):
        failed.set()
        raise RuntimeError("RTDE connection lost")

    ctl.servoJ = servo_j
    r.write(RobotCommand(d.joint_names, r.read().position))
    assert failed.wait(10.0)
    wait_until(lambda: r.stream.error is not None and "servoStop" in ctl.names(), "the stream to stop")
    with pytest.raises(DeviceError, match="ur: the servo stream failed: RTDE connection lost"):
        r.write(RobotCommand(d.joint_names, r.read().position))
    assert "RTDE connection lost" in r.health()["servo_error"]
    r.close()
    assert ctl.names()[-3:] == ["servoStop", "stopScript", "disconnect"]


def test_servo_rate_above_the_rtde_frequency_is_refused():
    with pytest.raises(ValueError, match="servo_rate_hz 500 is above rtde_frequency 125"):
        URSettings(rtde_frequency=125.0, servo_rate_hz=500.0)
