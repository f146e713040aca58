"""A real cable cut: the served robot in its own network namespace, joined to the operator (this test
process) by a veth pair; the link goes down and up. Root only, and only inside a namespace of its own
(CI runs the tests as root inside ``unshare -n``): it never touches the host's interfaces.

The robot holds, the operator side reports the loss, and after the link is back the operator's
old-epoch commands move nothing until it engages afresh."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import threading

import numpy as np
import pytest
from remote_helpers import WAIT_S, operator, step_toward, wait_until

OPERATOR_IP, ROBOT_IP = "10.213.7.1", "10.213.7.2"

SERVE = """
import json, sys
from xrtk.plugins.remote.serve import RobotServer, load_serve_pipeline
from xrtk.registry import default_registry
sys.stdin.readline()  # go: the veth end is configured
server = RobotServer(load_serve_pipeline(sys.argv[1], [], default_registry()),
                     on_ready=lambda s: print("ENDPOINT " + s.endpoints[0], flush=True))
import threading
threading.Thread(target=lambda: (sys.stdin.readline(), server.stop("told")), daemon=True).start()
summary = server.run(install_signals=False)
print("SUMMARY " + json.dumps(summary, default=str), flush=True)
"""


def _own_namespace() -> bool:
    """True when this process's network namespace has no interface but lo (an ``unshare -n``)."""
    try:  # /proc/net/dev is per network namespace (/sys/class/net is the mount's)
        with open("/proc/net/dev", encoding="ascii") as f:
            names = [line.split(":", 1)[0].strip() for line in f.read().splitlines()[2:]]
    except OSError:
        return False
    return names == ["lo"]


needs_root_namespace = pytest.mark.skipif(
    not (
        hasattr(os, "geteuid")
        and os.geteuid() == 0
        and _own_namespace()
        and shutil.which("ip")
        and shutil.which("nsenter")
    ),
    reason="needs root inside a network namespace of its own (unshare -n) with ip and nsenter",
)


def _ip(*args: str, pid: int | None = None) -> None:
    cmd = ["ip", *args] if pid is None else ["nsenter", "-t", str(pid), "-n", "ip", *args]
    subprocess.run(cmd, check=True, capture_output=True, timeout=30)


def _lines(proc: subprocess.Popen) -> dict[str, str]:
    """Reads the child's ENDPOINT and SUMMARY lines as they come (events set for each)."""
    got: dict[str, str] = {}
    events = {"ENDPOINT": threading.Event(), "SUMMARY": threading.Event()}

    def read() -> None:
        for line in proc.stdout:  # type: ignore[union-attr]
            tag, _, rest = line.strip().partition(" ")
            if tag in events:
                got[tag] = rest
                events[tag].set()
        for e in events.values():
            e.set()

    threading.Thread(target=read, daemon=True).start()
    got["_events"] = events  # type: ignore[assignment]
    return got


@needs_root_namespace
def test_veth_down_holds_the_robot_and_up_needs_a_fresh_clutch(tmp_path):
    (tmp_path / "served.yaml").write_text(
        "name: served\nrate_hz: 100\nrobot: {type: kinematic}\n"
        f"zenoh: {{listen: [tcp/{ROBOT_IP}:0], lease_s: 0.5}}\nserve: {{key: arm, hold_after_s: 0.1}}\n"
    )
    child = subprocess.Popen(
        ["unshare", "-n", sys.executable, "-c", SERVE, str(tmp_path / "served.yaml")],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
        text=True,
    )
    out = _lines(child)
    events = out["_events"]  # type: ignore[index]
    op_if, robot_if = f"xo{os.getpid() % 100000}", f"xr{os.getpid() % 100000}"
    robot = None
    try:
        _ip("link", "add", op_if, "type", "veth", "peer", "name", robot_if)
        wait_until(lambda: _in_own_namespace(child.pid), what="the child in its namespace")
        _ip("link", "set", robot_if, "netns", str(child.pid))
        _ip("addr", "add", f"{OPERATOR_IP}/24", "dev", op_if)
        _ip("link", "set", op_if, "up")
        for args in (
            ("link", "set", "lo", "up"),
            ("addr", "add", f"{ROBOT_IP}/24", "dev", robot_if),
            ("link", "set", robot_if, "up"),
        ):
            _ip(*args, pid=child.pid)
        child.stdin.write("go\n")  # type: ignore[union-attr]
        child.stdin.flush()  # type: ignore[union-attr]
        assert events["ENDPOINT"].wait(60) and "ENDPOINT" in out, "the served robot never listened"
        robot = operator(out["ENDPOINT"], lease_s=0.5).robot
        robot.connect()
        home = robot.read().position
        g1, g2 = home + 0.01, home + 0.03

        def toward(goal, clutch=False):
            return lambda: step_toward(robot, goal, clutch)

        wait_until(toward(g1, clutch=True), what="the robot at the first goal")
        _ip("link", "set", op_if, "down")
        wait_until(lambda: not toward(g2)() and robot.health()["link"] == "lost", what="the loss reported")
        _ip("link", "set", op_if, "up")
        wait_until(lambda: not toward(g2)() and robot.health()["link"] == "ok", what="the link back")
        for _ in range(20):  # old-epoch commands over the restored link: refused, nothing moves
            seen = robot.health()["states_received"]
            toward(g2)()
            wait_until(lambda seen=seen: robot.health()["states_received"] > seen, what="a state")
        state = robot._latest()
        assert state is not None and state.holding and state.epoch > robot.epoch  # it asks for a fresh clutch
        held = robot.read().position
        assert np.allclose(
            held, g1, atol=1e-9
        )  # the commands toward g2 during and after the cut moved nothing
        assert robot.take_interruption()
        wait_until(toward(g2, clutch=True), what="the robot at the second goal after the fresh clutch")
    finally:
        if robot is not None:
            robot.close()
        if child.poll() is None:
            child.stdin.write("stop\n")  # type: ignore[union-attr]
            child.stdin.flush()  # type: ignore[union-attr]
        events["SUMMARY"].wait(WAIT_S)
        if child.poll() is None:
            try:
                child.wait(WAIT_S)
            except subprocess.TimeoutExpired:
                child.kill()
                child.wait(WAIT_S)
        child.stdin.close()  # type: ignore[union-attr]
        child.stdout.close()  # type: ignore[union-attr]
        subprocess.run(
            ["ip", "link", "del", op_if], capture_output=True, timeout=30
        )  # gone with the child's namespace too
    s = json.loads(out["SUMMARY"])
    first = s["holds"][0]
    assert first["reason"] in ("timeout", "link") and first["after_last_command_s"] <= 0.15, s["holds"]
    assert s["stale_epoch"] >= 1


def _in_own_namespace(pid: int) -> bool:
    try:
        return os.readlink(f"/proc/{pid}/ns/net") != os.readlink("/proc/self/ns/net")
    except OSError:
        return False
