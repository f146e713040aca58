"""Run in a lerobot environment by tests/test_lerobot_teleop_lerobot.py (not a test itself).

LeRobot's own teleoperation loop (``lerobot.scripts.lerobot_teleoperate.teleop_loop``) with the
xrtk teleoperator on the ``pico`` source, fed on loopback by xrtk's headset emulator (the
XRoboToolkit app's side of the link) streaming the synthetic operator's controllers and head at 90 Hz; the fake robot
(``lerobot_robot_xrtkfake``, standing at ``INITIAL``) records the actions; before the loop the
teleoperator is told where the robot is (``send_feedback`` with its observation). Both devices are
made by LeRobot's factories from their configs. Prints one line ``XRTK-RESULT <json>``: the monotonic time of the operator's t = 0
(the clock of the fake robot's ``t_ns``), the frames sent, the port, the ticks and the source's health.

    python lerobot_teleop_pico.py ACTIONS_FILE MAX_ACTIONS OPERATOR_JSON OVERRIDES_JSON INITIAL_JSON

The loop ends after MAX_ACTIONS actions (the fake robot's Ctrl-C), within 600 s.
"""

from __future__ import annotations

import json
import sys
import threading
import time

import lerobot_robot_xrtkfake
from lerobot.processor import make_default_processors
from lerobot.robots import make_robot_from_config
from lerobot.scripts.lerobot_teleoperate import teleop_loop
from lerobot.teleoperators import make_teleoperator_from_config

from lerobot_teleoperator_xrtk import XrtkTeleoperator, XrtkTeleoperatorConfig
from xrtk.devices.synthetic import SyntheticOperator, SyntheticSettings
from xrtk.devices.xrobotoolkit.emulator import HeadsetEmulator

HEADSET_HZ = 90.0


def stream(
    port: int, operator: SyntheticOperator, t0_ns: int, stop: threading.Event, sent: list[int]
) -> None:
    """The operator's pose of the current 1/90 s slot since ``t0_ns``, one frame per slot (a paced
    producer that skips the slots it missed on a loaded machine, so the frames never lag the clock),
    until ``stop``."""
    with HeadsetEmulator("127.0.0.1", port, serial="PICO-LEROBOT") as hs:
        slot = -1
        while not stop.is_set():
            slot = max(slot + 1, int((time.monotonic_ns() - t0_ns) * HEADSET_HZ / 1e9))
            hs.send_tracking(operator.frame_at(slot / HEADSET_HZ))
            sent[0] += 1
            stop.wait(max(0.0, (t0_ns + (slot + 1) * 1e9 / HEADSET_HZ - time.monotonic_ns()) / 1e9))


def main(actions_file: str, max_actions: int, operator: dict, overrides: list[str], initial: dict) -> dict:
    local = ["xr.bind=127.0.0.1", "xr.port=0", "xr.discovery=false", "loop.start_timeout_s=0"]
    teleop = make_teleoperator_from_config(XrtkTeleoperatorConfig(xr="pico", overrides=[*local, *overrides]))
    assert isinstance(teleop, XrtkTeleoperator)
    robot = make_robot_from_config(
        lerobot_robot_xrtkfake.XrtkFakeConfig(
            actions_file=actions_file, initial=initial, max_actions=max_actions
        )
    )
    teleop.connect()
    robot.connect()
    source = teleop.driver.pipe.xr
    stop, sent = threading.Event(), [0]
    t0_ns = time.monotonic_ns()
    # controllers and head: what the arm needs (a loaded machine need not encode hands and body)
    op = SyntheticOperator(
        SyntheticSettings(**{"hands": False, "body": False, "trackers": False, **operator})
    )
    streamer = threading.Thread(target=stream, args=(source.port, op, t0_ns, stop, sent), daemon=True)
    streamer.start()
    try:
        if source.wait_frame(None, 30.0) is None:
            raise SystemExit("the emulated headset's first frame did not arrive in 30 s")
        teleop.send_feedback(robot.get_observation())
        processors = make_default_processors()
        try:
            teleop_loop(teleop, robot, 30, *processors, duration=600.0)
        except KeyboardInterrupt:  # the fake robot's max_actions
            pass
    finally:
        stop.set()
        streamer.join(timeout=10.0)
        summary = teleop.driver.close()
        robot.disconnect()
    assert summary is not None
    return {
        "t0_ns": t0_ns,
        "frames_sent": sent[0],
        "port": source.port,
        "ticks": summary["ticks"],
        "xr": {k: v for k, v in summary["xr"].items() if isinstance(v, (int, float, str, bool))},
    }


if __name__ == "__main__":
    out = main(sys.argv[1], int(sys.argv[2]), *(json.loads(a) for a in sys.argv[3:6]))
    print("XRTK-RESULT " + json.dumps(out))
