"""Faults between an operator and a served robot, each on loopback and bounded in time:

* the operator process is SIGKILLed: the served robot holds within 150 ms of the last command (read
  from the serve loop's own hold record, measured on its clock, in ``xrtk serve --json-summary``);
* the link is cut and restored: the robot holds, the operator side reports the loss, and motion
  resumes only after a fresh clutch (commands of the old epoch move nothing);
* 50 ms delay with 5 % of the operator's segments stalled 200 ms (what a lost segment costs TCP):
  no command is applied out of order or older than ``serve.max_command_age_s``.

Network faults come from a userspace TCP proxy (tests/remote_helpers.TcpProxy): this machine's kernel
has no netem, and a proxy needs neither root nor a second network namespace.
"""

from __future__ import annotations

import itertools
import json
import os
import signal
import subprocess
import sys
import threading

import numpy as np
import pytest
from remote_helpers import (
    WAIT_S,
    Raw,
    TcpProxy,
    endpoint,
    operator,
    operator_yaml,
    position_of,
    serve_yaml,
    served,
    step_toward,
    wait_until,
)

from xrtk.types import RobotCommand

XRTK = [sys.executable, "-c", "import sys; from xrtk.cli import main; sys.exit(main())"]


def _read_ready_line(proc: subprocess.Popen) -> str:
    """The endpoint ``xrtk serve`` prints once it listens (``listening on tcp/127.0.0.1:PORT``)."""
    result: list[str] = []
    done = threading.Event()

    def read() -> None:
        for line in proc.stdout:  # type: ignore[union-attr]
            if "listening on" in line:
                result.append(line.split("listening on ", 1)[1].split(",")[0].strip())
                break
        done.set()

    threading.Thread(target=read, daemon=True).start()
    assert done.wait(60), "xrtk serve never said where it listens"
    assert result, "xrtk serve ended before it listened"
    return result[0]


def test_a_sigkilled_operator_leaves_the_robot_held_within_150_ms_of_its_last_command(tmp_path):
    (tmp_path / "served.yaml").write_text(serve_yaml())
    summary = tmp_path / "serve.json"
    serve = subprocess.Popen(
        [*XRTK, "serve", str(tmp_path / "served.yaml"), "--json-summary", str(summary)],
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
        text=True,
    )
    op = None
    try:
        ep = _read_ready_line(serve)
        (tmp_path / "op.yaml").write_text(operator_yaml(ep))
        op = subprocess.Popen(
            [*XRTK, "run", str(tmp_path / "op.yaml"), "--quiet"],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        raw = Raw(ep)
        try:
            raw.wait(
                lambda st: st.driver != "" and st.applied_seq >= 50 and not st.holding, "an operator driving"
            )
            op.send_signal(signal.SIGKILL)
            op.wait(WAIT_S)
            raw.wait(lambda st: st.holding and st.driver == "", "the robot holding, its operator gone")
            serve.send_signal(signal.SIGUSR1)  # the robot side's e-stop
            raw.wait(lambda st: st.reason == "estop", "the e-stop latched")
        finally:
            raw.close()
        serve.send_signal(signal.SIGTERM)
        assert serve.wait(WAIT_S) == 0
    finally:
        for p in (op, serve):
            if p is not None and p.poll() is None:
                p.kill()
                p.wait(WAIT_S)
        serve.stdout.close()  # type: ignore[union-attr]
    s = json.loads(summary.read_text())
    first = s["holds"][0]
    assert first["reason"] in ("timeout", "link"), s["holds"]
    assert first["after_last_command_s"] <= 0.15, s["holds"]
    assert s["commands_received"] >= 50 and s["link_losses"] == 1 and s["stop_reason"] == "SIGTERM"
    assert s["estops"] == 1


def _command(robot, position) -> RobotCommand:
    return RobotCommand(robot.description.joint_names, np.array(position, dtype=float))


def test_a_cut_link_holds_the_robot_and_motion_resumes_only_after_a_fresh_clutch(tmp_path):
    with served(tmp_path, lease_s=0.5) as server:
        proxy = TcpProxy(endpoint(server))
        robot = operator(proxy.endpoint, lease_s=0.5).robot
        robot.connect()
        try:
            home = robot.read().position
            g1, g2 = home + 0.01, home + 0.03

            def toward(goal, clutch=False):
                return lambda: step_toward(robot, goal, clutch)

            wait_until(toward(g1, clutch=True), what="the robot at the first goal")
            proxy.cut()
            # the operator keeps moving during the cut; the robot must not follow
            wait_until(lambda: not toward(g2)() and server.holding, what="the robot holding")
            wait_until(
                lambda: not toward(g2)() and robot.health()["link"] == "lost", what="the loss reported"
            )
            held = server.p.robot.read().position
            assert server.reason == "timeout" and robot.health()["link_losses"] == 1
            proxy.restore()
            # back online, but the operator has not engaged afresh: its old-epoch commands move nothing
            wait_until(lambda: not toward(g2)() and robot.health()["link"] == "ok", what="the link back")
            wait_until(
                lambda: not toward(g2)() and server.counts["stale_epoch"] >= 5,
                what="old-epoch commands refused",
            )
            assert np.array_equal(server.p.robot.read().position, held) and server.holding
            # a fresh clutch: the loop takes the interruption (modes reset) and the new epoch moves it
            assert robot.take_interruption() and not robot.take_interruption()
            wait_until(toward(g2, clutch=True), what="the robot at the second goal after the fresh clutch")
            assert not server.holding and server.applied_epoch == robot.epoch >= 1
        finally:
            robot.close()
            proxy.close()


def test_delay_and_lost_segments_never_apply_a_stale_or_reordered_command(tmp_path):
    with served(tmp_path, max_age_s=0.15) as server:
        proxy = TcpProxy(endpoint(server), delay_s=0.05, stall_p=0.05, stall_s=0.2, seed=11)
        robot = operator(proxy.endpoint).robot
        raw = Raw(endpoint(server))  # watches the states directly, not through the proxy
        robot.connect()
        stop = threading.Event()
        try:
            home = robot.read().position
            tick = threading.Event()

            def operate() -> None:  # what the control loop does each tick, at 100 Hz
                k = 0
                while not stop.is_set():
                    robot.take_interruption()
                    k += 1
                    robot.write(_command(robot, home + 1e-4 * (k % 200)))
                    tick.wait(0.01)

            worker = threading.Thread(target=operate, daemon=True)
            worker.start()
            wait_until(
                lambda: server.counts["commands_applied"] >= 150, timeout_s=60, what="150 commands applied"
            )
            stop.set()
            worker.join(WAIT_S)
            seqs = [st.applied_seq for st in raw.states]
        finally:
            stop.set()
            robot.close()
            raw.close()
            proxy.close()
    s = server.summary()
    assert proxy.stalls >= 1
    # the stalled (late) commands were dropped by age or superseded by the newer ones behind them ...
    assert s["dropped"]["stale"] + s["commands_superseded"] >= 1
    assert s["max_applied_command_age_s"] <= 0.15  # ... and none older than the limit was applied
    assert all(b >= a for a, b in itertools.pairwise(seqs)), "an older command was applied after a newer one"
    assert np.isfinite(position_of(raw.latest())).all()


@pytest.mark.skipif(os.name != "posix", reason="signals")
def test_serve_reports_a_pipeline_error_as_one_line(tmp_path):
    (tmp_path / "bad.yaml").write_text("robot: {type: kinematic}\nserve: {hold_after_s: -1}\n")
    out = subprocess.run(
        [*XRTK, "serve", str(tmp_path / "bad.yaml")], capture_output=True, text=True, timeout=120
    )
    assert out.returncode == 2 and "serve.hold_after_s: must be >= 0.005" in out.stderr
    assert len(out.stderr.strip().splitlines()) == 1
