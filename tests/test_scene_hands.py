"""Scenes allegro_hand and shadow_hand through their shipped pipelines: fingers close when the operator's do.

The synthetic operator's hands open and close (curl 0 -> 1 -> 0 every 4 s); the robot fingers'
flexion must follow that curl. On the Shadow-like hand, each distal joint J1 must stay coupled to J2.

The loop is stepped in lockstep with the operator (``run_scene_lockstep``: tick k sees the operator
at k / rate_hz, and the simulation advances one period per tick), so the result does not depend on
how fast the machine is: with the real-time loop and the threaded synthetic source a loaded machine
skips ticks while the operator's clock runs on, and the simulated fingers fall behind the hand they
follow (it failed pinned to one busy core).
"""

from __future__ import annotations

import numpy as np
import pytest
from scene_run import have_plugin, run_scene_lockstep

from xrtk.types import MimicJoint

pytestmark = pytest.mark.skipif(
    not have_plugin("control-mode", "hand"), reason="control mode hand not installed"
)

CASES = {
    "allegro_hand": [f"joint_{i}.0" for i in (1, 2, 3, 5, 6, 7, 9, 10, 11)],
    "shadow_hand": [f"rh_{f}J{j}" for f in ("FF", "MF", "RF", "LF") for j in (3, 2)],
}


def curl(t):
    return 0.5 - 0.5 * np.cos(2 * np.pi * 0.25 * np.asarray(t))


@pytest.fixture(scope="module", params=sorted(CASES))
def run(request):
    return request.param, run_scene_lockstep(request.param, 2.6)


def test_finger_flexion_follows_the_operators_hand(run):
    scene, r = run
    flex = sum(r.joint(j) for j in CASES[scene])
    t = np.array(r.t)
    want = curl(t)
    n = len(CASES[scene])
    # retargeting is monotonic but not linear in the curl: compare ranks (Spearman), after the ramp
    late = t > 0.5
    rank = np.corrcoef(np.argsort(np.argsort(flex[late])), np.argsort(np.argsort(want[late])))[0, 1]
    assert rank > 0.8, rank
    open_i, peak_i = int(np.argmin(np.abs(t - 0.3))), int(np.argmax(want))
    assert flex[peak_i] - flex[open_i] > 0.5 * n  # the fist closes: > 0.5 rad per flexion joint on average
    assert flex[-1] < flex[peak_i] - 0.05 * n  # and opens again as the operator's hand opens
    assert r.summary["control_modes"]["hand"]["right"]["retargets"] > 0.9 * r.summary["ticks"]
    assert r.summary["robot"]["instabilities"] == 0


def test_coupled_joints(run):
    """The Shadow-like hand's distal J1 follow J2 (not commanded); the Allegro has no coupled joints."""
    scene, r = run
    robot = r.pipe.robot
    if scene == "allegro_hand":
        assert robot.description.mimic == {}
        return
    m, d = robot.model, robot.data
    for f in ("FF", "MF", "RF", "LF"):
        j1 = d.qpos[m.jnt_qposadr[m.joint(f"rh_{f}J1").id]]
        j2 = d.qpos[m.jnt_qposadr[m.joint(f"rh_{f}J2").id]]
        assert j1 == pytest.approx(j2, abs=0.02)
    assert "rh_FFJ1" not in robot.description.joint_names  # the follower is not commanded
    assert robot.description.mimic["rh_FFJ1"] == MimicJoint("rh_FFJ2", 1.0, 0.0)
