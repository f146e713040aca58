"""`xrtk bench loop` runs end to end on tiny sizes and produces its rows (no timing is asserted).

The side-by-side with the XRoboToolkit sample runs here on a stand-in checkout written by the test
(a sample-shaped script and controller: an endless loop over the SDK's getters with a passive viewer),
so the harness is exercised without the sample's code: the scripted SDK, the headless viewer that
ends each round, the controller kept from the script's main(), a missing visual mesh replaced.
"""

from __future__ import annotations

import argparse
import sys
import textwrap

import pytest

from xrtk.plugins.ik.loopbench import ScriptedOperator, add_arguments, run
from xrtk.plugins.ik.sample_loop import ScriptedSDK

SCENE = """
<mujoco>
  <compiler meshdir="assets"/>
  <asset><mesh file="gone.obj"/></asset>
  <worldbody>
    <body name="arm">
      <inertial mass="1" pos="0 0 0" diaginertia="0.01 0.01 0.01"/>
      <joint name="j" axis="0 0 1"/>
      <geom type="mesh" mesh="gone" contype="0" conaffinity="0"/>
      <body name="left_tool0" pos="0.3 0 0"><inertial mass="0.1" pos="0 0 0" diaginertia="1e-4 1e-4 1e-4"/></body>
      <body name="right_tool0" pos="-0.3 0 0"><inertial mass="0.1" pos="0 0 0" diaginertia="1e-4 1e-4 1e-4"/></body>
    </body>
  </worldbody>
  <actuator><position joint="j" kp="10"/></actuator>
</mujoco>
"""

CONTROLLER = """
import types
import mujoco
import numpy as np
from mujoco import viewer as mj_viewer
import xrobotoolkit_sdk as xrt


class MujocoTeleopController:
    def __init__(self, xml_path, robot_urdf_path, end_effector_config, scale_factor=1.0, visualize_placo=False):
        assert not visualize_placo
        self.scale = scale_factor
        self.end_effector_config = end_effector_config
        self.mj_model = mujoco.MjModel.from_xml_path(xml_path)
        self.mj_data = mujoco.MjData(self.mj_model)
        self.placo_robot = types.SimpleNamespace(update_kinematics=lambda: None)
        self.init_ee_xyz = {name: None for name in end_effector_config}
        self.effector_task = {name: types.SimpleNamespace(T_world_frame=np.eye(4)) for name in end_effector_config}

    def run(self):
        with mj_viewer.launch_passive(self.mj_model, self.mj_data) as viewer:
            while True:
                for name, config in self.end_effector_config.items():
                    grip = getattr(xrt, "get_" + config["control_trigger"])()
                    pose = getattr(xrt, "get_" + config["pose_source"] + "_pose")()
                    if grip > 0.5:
                        self.init_ee_xyz[name] = self.mj_data.body(config["link_name"]).xpos.copy()
                        self.effector_task[name].T_world_frame[:3, 3] = np.array(pose[:3]) * self.scale
                mujoco.mj_step(self.mj_model, self.mj_data)
                viewer.sync()
"""

SCRIPT = """
import os
from xrobotoolkit_teleop.simulation.mujoco_teleop_controller import MujocoTeleopController

HERE = os.path.dirname(os.path.abspath(__file__))


def main():
    config = {
        side + "_hand": {"link_name": side + "_tool0", "pose_source": side + "_controller", "control_trigger": side + "_grip"}
        for side in ("left", "right")
    }
    c = MujocoTeleopController(
        os.path.join(HERE, "..", "..", "assets", "ur5e", "scene_dual_arm.xml"), "", config, scale_factor=1.5, visualize_placo=True
    )
    c.run()
"""


@pytest.fixture
def sample_checkout(tmp_path):
    root = tmp_path / "sample"
    files = {
        "scripts/simulation/teleop_dual_ur5e_mujoco.py": SCRIPT,
        "xrobotoolkit_teleop/__init__.py": "",
        "xrobotoolkit_teleop/simulation/__init__.py": "",
        "xrobotoolkit_teleop/simulation/mujoco_teleop_controller.py": CONTROLLER,
        "assets/ur5e/scene_dual_arm.xml": '<mujoco><include file="dual_ur5e.xml"/></mujoco>',
        "assets/ur5e/dual_ur5e.xml": SCENE,
        "assets/ur5e/assets/README": "gone.obj is not here",
    }
    for rel, text in files.items():
        (root / rel).parent.mkdir(parents=True, exist_ok=True)
        (root / rel).write_text(textwrap.dedent(text))
    yield root
    assert "xrobotoolkit_sdk" not in sys.modules and not any(
        m.startswith("xrobotoolkit_teleop") for m in sys.modules
    )


def _args(*extra: str) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    return parser.parse_args(["--ticks", "12", "--rounds", "2", "--warm", "5", *extra])


def test_bench_loop_rows_and_targets(sample_checkout):
    result = run(_args("--sample", str(sample_checkout)))
    rows = {r["case"].strip(): r for r in result["rows"]}
    for case in (
        "xrtk tick (default, 90 Hz)",
        "minimal loop tick (baseline)",
        "xrtk mode:arms",
        "xrtk safety",
        "xrtk robot_write",
        "minimal placo solve (raw solve)",
        "minimal physics",
        "xrtk tick, default at 500 Hz (1 solve + 1 x 2 ms step)",
        "the sample's loop iteration (baseline)",
    ):
        assert case in rows, (case, list(rows))
        assert rows[case]["median_us"] > 0 and rows[case]["p99_us"] >= rows[case]["median_us"]
    for case in ("xrtk tick (default, 90 Hz)", "xrtk mode:arms", "xrtk safety"):
        assert rows[case]["target"].endswith(("met", "MISSED"))
    assert rows["xrtk tick (default, 90 Hz)"]["error"].endswith("deg")  # the arms were engaged
    assert rows["the sample's loop iteration (baseline)"]["error"].endswith("deg")
    assert any("gone.obj" in n and "placeholder" in n for n in result["notes"])
    assert sum(n.startswith("target ") for n in result["notes"]) == 4
    assert result["columns"][:4] == ["case", "median_us", "p99_us", "vs_baseline"]


def test_a_path_without_the_sample_is_a_note_not_a_failure(tmp_path):
    result = run(_args("--sample", str(tmp_path), "--rounds", "1"))
    assert not any("sample" in r["case"] for r in result["rows"])
    assert any(
        n.startswith("sample: not measured:") and "teleop_dual_ur5e_mujoco.py" in n for n in result["notes"]
    )


def test_scripted_sdk_plays_the_operator():
    frames = ScriptedOperator(90.0).next_frames(3)
    sdk = ScriptedSDK()
    sdk.play(frames)
    assert sdk.get_right_controller_pose() == frames[0].right.pose.to_array().tolist()
    assert sdk.get_left_grip() == frames[0].left.grip and sdk.get_right_trigger() == frames[0].right.trigger
    assert sdk.advance() and sdk.get_left_controller_pose() == frames[1].left.pose.to_array().tolist()
    assert sdk.advance() and not sdk.advance()
    assert isinstance(sdk.get_A_button(), bool) and isinstance(sdk.get_time_stamp_ns(), int)


def test_a_pipeline_without_arms_is_a_one_line_error():
    from xrtk.errors import ConfigError

    with pytest.raises(
        ConfigError, match="allegro_hand: the minimal loop does what a mujoco robot with an arm-ik"
    ):
        run(_args("--pipeline", "allegro_hand", "--rounds", "1"))
