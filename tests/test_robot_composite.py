"""The ``composite`` robot: several backends as one, each part built from its own section."""

from __future__ import annotations

import fake_sdks
import numpy as np
import pytest

from xrtk.errors import ConfigError, DeviceError
from xrtk.interfaces import BuildContext, RobotBackend
from xrtk.pipeline import build_pipeline, load_pipeline
from xrtk.robots.composite import CompositeBackend, CompositeSettings
from xrtk.robots.dynamixel_head import DynamixelHeadBackend, DynamixelHeadSettings
from xrtk.robots.ur import URArmSettings, URBackend, URSettings
from xrtk.types import RobotCommand, RobotDescription, RobotState

HEAD_AT_DUAL_UR5E = (-0.08, 0.0, 1.22)


@pytest.fixture
def grippers():
    left, right = fake_sdks.FakeRobotiq("127.0.0.1"), fake_sdks.FakeRobotiq("127.0.0.2")
    yield left, right
    left.close()
    right.close()


def paper_setup(monkeypatch, grippers) -> CompositeBackend:
    """Two UR5e at the dual_ur5e mounts and a Dynamixel head where that scene has its head."""
    fake_sdks.install(monkeypatch, fake_sdks.ur_modules())
    fake_sdks.install(monkeypatch, fake_sdks.dynamixel_modules([1, 2]))
    arms = {
        side: URArmSettings(host=g.host, gripper_port=g.port, mount_xyz=(0, y, 0.8), mount_rpy=(0, 0, np.pi))
        for side, y, g in (("left", 0.3, grippers[0]), ("right", -0.3, grippers[1]))
    }
    ctx = BuildContext(rate_hz=100.0)
    ur = URBackend(URSettings(arms=arms), ctx)
    head = DynamixelHeadBackend(
        DynamixelHeadSettings(yaw_limits=(-1.4, 1.4), pitch_limits=(-0.6, 1.2), mount_xyz=HEAD_AT_DUAL_UR5E),
        ctx,
    )
    return CompositeBackend(CompositeSettings(parts=[ur, head]), ctx)


def test_ur_arms_with_a_dynamixel_head_match_the_dual_ur5e_scene(monkeypatch, grippers):
    """The paper's real setup: same joints and kinematics as the simulated dual_ur5e, so its pipeline runs."""
    from xrtk.robots.models import get_scene
    from xrtk.safety import ForwardKinematics

    r = paper_setup(monkeypatch, grippers)
    sim = get_scene("dual_ur5e")
    d = r.description
    assert d.joint_names == sim.description.joint_names
    assert d.head == ("head_yaw", "head_pitch") and set(d.arms) == {"left", "right"}
    assert d.cameras == ("head_left", "head_right")
    np.testing.assert_array_equal(d.upper[d.indices(["head_yaw", "head_pitch"])], [1.4, 1.2])
    home = sim.home_vector()
    frames = ["left_ee", "right_ee", "head_left_camera", "head_right_camera"]
    np.testing.assert_allclose(
        ForwardKinematics(d, frames)(home), ForwardKinematics(sim.description, frames)(home), atol=1e-9
    )
    r.connect()
    target = r.read().position.copy()
    target[d.index("head_yaw")] = 0.5
    target[d.index("left_elbow_joint")] += 0.005
    r.write(RobotCommand(d.joint_names, target))
    assert fake_sdks.FakePortHandler.bus.table[1][116] == 2048 + round(0.5 * 4096 / (2 * np.pi))
    ctl = {c.host: c for c in fake_sdks.FakeRTDEControl.instances}
    np.testing.assert_allclose(ctl["127.0.0.1"].calls[-1][1], target[d.indices(d.arms["left"].joints)])
    assert r.read().position[d.index("head_yaw")] == pytest.approx(0.5, abs=2e-3)
    assert set(r.health()) == {"ur_arms", "dynamixel_head"}
    r.close()
    assert not fake_sdks.FakePortHandler.instances[0].opened
    assert ctl["127.0.0.1"].names()[-3:] == ["servoStop", "stopScript", "disconnect"]


PIPELINE = """\
xr: {type: synthetic}
robot:
  type: composite
  parts:
    - type: ur
      arms: {left: {host: 127.0.0.1}, right: {host: 127.0.0.2}}
    - type: dynamixel-head
      yaw_id: 1
control: []
"""


def test_each_part_is_validated_and_built_from_its_own_section():
    pipe = build_pipeline(load_pipeline("p.yaml", text=PIPELINE))
    assert isinstance(pipe.robot, CompositeBackend)
    assert [type(p) for p in pipe.robot.parts] == [URBackend, DynamixelHeadBackend]
    assert pipe.robot.parts[0].settings.arms["right"].host == "127.0.0.2"
    assert [s.type for s in pipe.spec.robot.walk()] == ["composite", "ur", "dynamixel-head"]
    with pytest.raises(ConfigError) as err:
        load_pipeline("p.yaml", text=PIPELINE.replace("yaw_id: 1", "yaw_id: 900\n      prot: x"))
    unknown, bound = err.value.issues
    assert unknown.startswith(
        "p.yaml:9:7 robot.parts[1].prot: unknown field 'prot'; choose one of: baudrate,"
    )
    assert bound == "p.yaml:8:15 robot.parts[1].yaw_id: must be <= 252, got 900"
    with pytest.raises(ConfigError, match=r"^p.yaml:5:13 robot.parts\[0\].type: unknown robot 'ur9'"):
        load_pipeline("p.yaml", text=PIPELINE.replace("type: ur\n", "type: ur9\n"))
    with pytest.raises(ConfigError, match=r"^p.yaml:2:8 robot: parts: give the robots to compose"):
        load_pipeline("p.yaml", text="xr: {type: synthetic}\nrobot: {type: composite}\ncontrol: []\n")


def test_a_joint_in_two_parts_is_one_located_line_per_clash():
    text = PIPELINE.replace(
        "    - type: ur\n      arms: {left: {host: 127.0.0.1}, right: {host: 127.0.0.2}}\n",
        "    - type: dynamixel-head\n",
    )
    with pytest.raises(ConfigError) as err:
        build_pipeline(load_pipeline("p.yaml", text=text))
    both = "is in parts[0] (dynamixel_head) and in parts[1] (dynamixel_head)"
    assert err.value.issues == [
        f"p.yaml:3:3 robot: joint 'head_yaw' {both}; each must belong to one part",
        f"p.yaml:3:3 robot: joint 'head_pitch' {both}; each must belong to one part",
        f"p.yaml:3:3 robot: a head {both}; one at most",
    ]


class Part(RobotBackend):
    """A recording robot part: joints ``names``; ``fail`` = the call that raises."""

    def __init__(self, tag: str, names: tuple[str, ...], log: list[str], fail: str = "", base: bool = False):
        n = len(names)
        self._desc = RobotDescription(tag, names, -np.ones(n), np.ones(n), np.ones(n), base=base)
        self.tag, self.log, self.fail = tag, log, fail
        self.q = np.arange(n, dtype=float) / 10
        self.last: RobotCommand | None = None

    @property
    def description(self):
        return self._desc

    def _call(self, what: str) -> None:
        self.log.append(f"{what} {self.tag}")
        if self.fail == what:
            raise DeviceError(f"{self.tag}: {what} failed")

    def connect(self):
        self._call("connect")

    def read(self):
        self._call("read")
        return RobotState(
            self._desc.joint_names,
            self.q.copy(),
            np.zeros(len(self.q)),
            stamp_ns=5,
            base_velocity=np.zeros(3) if self._desc.base else None,
        )

    def write(self, command):
        self._call("write")
        self.last = RobotCommand(command.joint_names, command.position.copy(), command.base_velocity)

    def hold(self):
        self._call("hold")

    def close(self):
        self._call("close")


def composite(log: list[str], fail: dict[str, str] | None = None) -> CompositeBackend:
    fail = fail or {}
    parts = [
        Part("a", ("a1", "a2"), log, fail.get("a", "")),
        Part("b", ("b1",), log, fail.get("b", ""), base=True),
        Part("c", ("c1", "c2"), log, fail.get("c", "")),
    ]
    return CompositeBackend(CompositeSettings(parts=parts))


def test_connects_in_order_routes_per_part_and_closes_in_reverse():
    log: list[str] = []
    r = composite(log)
    r.connect()
    assert log == ["connect a", "connect b", "connect c"]
    s = r.read()
    assert s.joint_names == ("a1", "a2", "b1", "c1", "c2")
    np.testing.assert_allclose(s.position, [0, 0.1, 0, 0, 0.1])
    assert s.base_velocity is not None  # from the part with the base
    r.write(RobotCommand(s.joint_names, np.array([1, 2, 3, 4, 5.0]), base_velocity=np.array([0.1, 0, 0])))
    a, b, c = r.parts
    np.testing.assert_allclose(a.last.position, [1, 2])
    np.testing.assert_allclose(c.last.position, [4, 5])
    assert a.last.joint_names == ("a1", "a2") and a.last.base_velocity is None
    np.testing.assert_allclose(b.last.base_velocity, [0.1, 0, 0])
    log.clear()
    r.write(RobotCommand(s.joint_names, np.zeros(5), hold=True))
    assert log == ["hold a", "hold b", "hold c"]
    log.clear()
    r.close()
    assert log == ["close c", "close b", "close a"]


def test_a_part_failing_to_connect_leaves_the_others_held_and_closed():
    log: list[str] = []
    r = composite(log, {"c": "connect"})
    with pytest.raises(DeviceError, match="c: connect failed"):
        r.connect()
    assert log == ["connect a", "connect b", "connect c", "hold a", "hold b", "close c", "close b", "close a"]


def test_a_part_failing_to_write_or_read_makes_every_part_hold():
    log: list[str] = []
    r = composite(log, {"b": "write"})
    r.connect()
    log.clear()
    with pytest.raises(DeviceError, match="b: write failed"):
        r.write(RobotCommand(r.description.joint_names, np.zeros(5)))
    assert log == ["write a", "write b", "hold a", "hold b", "hold c"]
    log.clear()
    r = composite(log, {"a": "read"})
    with pytest.raises(DeviceError, match="a: read failed"):
        r.read()
    assert log == ["read a", "hold a", "hold b", "hold c"]


def test_hold_and_close_reach_every_part_when_one_fails():
    log: list[str] = []
    r = composite(log, {"a": "hold", "c": "close"})
    with pytest.raises(DeviceError, match="a: hold failed"):
        r.hold()
    assert log == ["hold a", "hold b", "hold c"]
    log.clear()
    with pytest.raises(DeviceError, match="c: close failed"):
        r.close()
    assert log == ["close c", "close b", "close a"]


def test_parts_must_be_built_backends():
    with pytest.raises(TypeError, match=r"parts\[0\]: expected a built robot backend, got dict"):
        CompositeBackend(CompositeSettings(parts=[{"type": "ur"}]))
    log: list[str] = []
    with pytest.raises(ConfigError, match="a base is in parts"):
        CompositeBackend(
            CompositeSettings(parts=[Part("a", ("x",), log, base=True), Part("b", ("y",), log, base=True)])
        )


REAL_DUAL_UR5E = """\
robot:
  type: composite
  parts:
    - type: ur
      arms:
        left:  {host: 127.0.0.11, mount_xyz: [0, 0.3, 0.8], mount_rpy: [0, 0, 3.141592653589793]}
        right: {host: 127.0.0.12, mount_xyz: [0, -0.3, 0.8], mount_rpy: [0, 0, 3.141592653589793]}
    - type: dynamixel-head
      port: /dev/ttyUSB0
      yaw_limits: [-1.4, 1.4]
      pitch_limits: [-0.6, 1.2]
      mount_xyz: [-0.08, 0, 1.22]
"""


def test_the_dual_ur5e_pipeline_builds_unchanged_on_the_real_robot_section():
    """docs/robots.md's real-robot section in place of the simulated one: every control mode builds."""
    from xrtk.pipeline import resolve_pipeline_path

    text = resolve_pipeline_path("dual_ur5e").read_text(encoding="utf-8")
    sim = "robot:\n  type: mujoco\n  scene: dual_ur5e\n"
    assert sim in text
    pipe = build_pipeline(load_pipeline("real.yaml", text=text.replace(sim, REAL_DUAL_UR5E)))
    owned = {j for m in pipe.modes for j in m.owned_joints}
    assert owned == set(pipe.robot.description.joint_names)  # arms, grippers and the head: all driven
    assert [type(p) for p in pipe.robot.parts] == [URBackend, DynamixelHeadBackend]


def test_every_description_field_is_merged():
    """A field added to RobotDescription must be merged by the composite too: this fails until it is."""
    import dataclasses
    import inspect

    from xrtk.robots import composite as module

    fields = {f.name for f in dataclasses.fields(RobotDescription)}
    source = inspect.getsource(module.merge_descriptions)
    assert {f for f in fields if f"{f}=" not in source} == set()
