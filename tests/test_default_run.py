"""The main job: `xrtk run` of the shipped default pipeline, headless, exits 0 and the arms follow.

Tolerance (stated in docs/benchmarks.md and the README summary): while the grip is held, the end
effector measured in the simulator (forward kinematics of the measured joint state) stays within a
mean of 10 mm and a maximum of 30 mm of the clutched target, and within a mean of 3 degrees.
Nothing here depends on how fast the machine is: every deadline is either ticked or counted as
skipped, and a simulated operator never loses tracking (the loop starts once it streams).
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys


def test_default_pipeline_runs_and_tracks(tmp_path):
    summary_file = tmp_path / "summary.json"
    env = dict(os.environ, MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"))
    out = subprocess.run(
        [sys.executable, "-m", "xrtk.cli", "run", "--duration", "6", "--json-summary", str(summary_file)],
        capture_output=True,
        text=True,
        timeout=300,
        env=env,
        check=False,
    )
    assert out.returncode == 0, out.stderr[-3000:]
    assert "xrtk run: default" in out.stdout
    s = json.loads(summary_file.read_text())
    assert s["stop_reason"] == "duration reached"
    assert s["ticks"] > 0 and s["ticks"] + s["skipped_ticks"] >= math.ceil(6e9 / round(1e9 / 90))
    assert s["stale_xr_ticks"] == s["waiting_xr_ticks"] == s["safety"]["watchdog_holds"] == 0
    arms = s["control_modes"]["arms"]
    for side in ("left", "right"):
        a = arms[side]
        assert a["engagements"] >= 1 and a["engaged_s"] > 0, a
        assert a["position_error_mm_mean"] < 10.0, a
        assert a["position_error_mm_max"] < 30.0, a
        assert a["orientation_error_deg_mean"] < 3.0, a
