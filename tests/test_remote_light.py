"""The robot side stays light: `xrtk serve` of a robot without simulation imports neither MuJoCo nor
placo nor PyAV (every plugin is discovered, none of those is loaded); `xrtk list-plugins` shows the
remote pieces."""

from __future__ import annotations

import json
import subprocess
import sys

PROBE = """
import json, sys
from xrtk.registry import default_registry
from xrtk.plugins.remote.serve import RobotServer, load_serve_pipeline
pipe = load_serve_pipeline(sys.argv[1], [], default_registry())
server = RobotServer(pipe)
server.connect()
try:
    print(json.dumps({"endpoints": server.endpoints, "modules": sorted(m for m in sys.modules if "." not in m)}))
finally:
    server.close()
"""


def test_serving_a_robot_without_simulation_loads_no_mujoco_placo_or_pyav(tmp_path):
    path = tmp_path / "light.yaml"
    path.write_text("name: light\nrobot: {type: kinematic}\nzenoh: {listen: [tcp/127.0.0.1:0]}\n")
    out = subprocess.run(
        [sys.executable, "-c", PROBE, str(path)], capture_output=True, text=True, timeout=120, check=True
    )
    report = json.loads(out.stdout.strip().splitlines()[-1])
    assert report["endpoints"] and report["endpoints"][0].startswith("tcp/127.0.0.1:")
    assert {"mujoco", "placo", "av"}.isdisjoint(report["modules"]), report["modules"]
    assert "zenoh" in report["modules"]  # the probe did serve


def test_list_plugins_shows_the_remote_robot_serve_and_the_xr_sources():
    from xrtk.hookspecs import Kind
    from xrtk.registry import default_registry

    reg = default_registry()
    assert "remote" in reg.names(Kind.ROBOT) and "none" in reg.names(Kind.XR_SOURCE)
    assert "serve" in reg.commands
    out = subprocess.run(
        [sys.executable, "-c", "import sys; from xrtk.cli import main; sys.exit(main())", "list-plugins"],
        capture_output=True,
        text=True,
        timeout=120,
        check=True,
    )
    rows = [line.split() for line in out.stdout.splitlines() if line.strip()]
    assert ["remote", "robot"] in [r[:2] for r in rows]
