"""xrtk serve and the remote robot over loopback Zenoh: driving, the description over the link, one
operator at a time, garbage on the command key, out-of-order commands, versions, bad endpoints."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from remote_helpers import KEY, Raw, endpoint, operator, position_of, served, step_toward, wait_until

from xrtk.errors import ConfigError, DeviceError
from xrtk.pipeline import build_pipeline, load_pipeline
from xrtk.plugins.remote import schema
from xrtk.plugins.remote.robot import RemoteRobot
from xrtk.plugins.remote.session import ZenohSettings, close_session, open_session
from xrtk.settings import from_dict


def _target(st: schema.State, offset: float = 0.05) -> np.ndarray:
    return position_of(st) + offset


def test_an_operator_drives_the_served_robot_with_the_description_from_the_link(tmp_path):
    with served(tmp_path) as server:
        pipe = operator(endpoint(server))
        robot = pipe.robot
        assert isinstance(robot, RemoteRobot)
        desc = robot.description
        assert desc.joint_names == server.desc.joint_names and desc.urdf is not None
        assert (
            Path(desc.urdf).read_text() == Path(server.desc.urdf).read_text()
        )  # the URDF text came over the link
        assert set(desc.arms) == set(server.desc.arms)
        robot.connect()
        try:
            goal = robot.read().position + 0.02

            wait_until(lambda: step_toward(robot, goal), what="the robot at the goal")
            health = robot.health()
            assert health["driving"] and health["link"] == "ok" and health["commands_sent"] >= 1
        finally:
            robot.close()
        wait_until(lambda: server.driver == "", what="the release")
    s = server.summary()
    assert s["commands_received"] >= s["commands_applied"] >= 1 and s["releases"] == 1
    assert s["holds_by_reason"]["released"] == 1


def _command(desc, position):
    from xrtk.types import RobotCommand

    return RobotCommand(desc.joint_names, np.array(position, dtype=float))


def test_garbage_on_the_command_key_is_dropped_counted_and_moves_nothing(tmp_path):
    with served(tmp_path) as server:
        raw = Raw(endpoint(server))
        try:
            before = position_of(raw.latest())
            n = len(before)
            bad = [
                b"garbage",
                b"\x00" * 64,
                schema.Codec(schema.Command).encode(raw.command(np.full(n, np.nan))),
                schema.Codec(schema.Command).encode(raw.command(np.zeros(n), v=99)),
                schema.Codec(schema.Command).encode(raw.command(np.zeros(3))),  # wrong joint count
            ]
            for payload in bad:
                raw.put(payload)
            wait_until(
                lambda: sum(server.codec.dropped.values()) + server.counts["wrong_length"] >= len(bad),
                what="every bad message counted",
            )
            st = raw.wait(lambda st: True, "a state after the garbage")
            assert (
                np.array_equal(position_of(st), before)
                and st.holding
                and st.driver in ("", raw.stamper.sender)
            )
            d = server.codec.dropped
            assert (d["malformed"], d["invalid"], d["version"]) == (2, 1, 1)
            assert server.counts["wrong_length"] == 1 and server.counts["commands_applied"] == 0
        finally:
            raw.close()


def test_an_older_command_arriving_after_a_newer_one_is_dropped(tmp_path):
    with served(tmp_path) as server:
        raw = Raw(endpoint(server))
        try:
            home = position_of(raw.latest())
            codec = schema.Codec(schema.Command)
            newer = schema.Command(
                epoch=0, position=schema.pack(home + 0.01), seq=5, sent_ns=raw.stamper.clock(), sender="op"
            )
            older = schema.Command(
                epoch=0, position=schema.pack(home + 0.03), seq=3, sent_ns=raw.stamper.clock(), sender="op"
            )
            raw.put(codec.encode(newer))
            raw.wait(lambda st: st.applied_seq == 5, "seq 5 applied")
            raw.put(codec.encode(older))
            wait_until(lambda: server.codec.dropped["stale"] == 1, what="the older command dropped")
            st = raw.wait(lambda st: True, "a state after the older command")
            assert st.applied_seq == 5 and server.counts["commands_applied"] == 1
            # the robot went toward the newer target only (never past it toward the older one)
            assert (server.p.robot.read().position <= home + 0.01 + 1e-9).all()
        finally:
            raw.close()


def test_a_second_operator_is_refused_until_the_first_releases(tmp_path):
    with served(tmp_path) as server:
        ep = endpoint(server)
        first, second = operator(ep).robot, operator(ep).robot
        first.connect()
        try:
            goal = first.read().position + 0.01
            first.write(_command(first.description, goal))
            wait_until(lambda: server.driver == first.sender, what="the first operator driving")
            wait_until(lambda: first.health()["driving"], what="the first operator seeing it drives")
            with pytest.raises(DeviceError, match="driven by another operator"):
                second.connect()
            # a second operator that writes anyway is refused, counted, and moves nothing
            second._pub = second._session.declare_publisher(f"xrtk/{KEY}/command")
            second.write(_command(second.description, goal + 0.5))
            wait_until(lambda: server.counts["refused_operator"] >= 1, what="the refusal")
            assert server.refused == {second.sender: server.counts["refused_operator"]}
        finally:
            first.close()
        wait_until(lambda: server.driver == "", what="the first operator's release")
        second.close()
        third = operator(ep).robot
        third.connect()
        try:
            third.write(_command(third.description, goal + 0.01))
            wait_until(lambda: server.driver == third.sender, what="the next operator driving")
        finally:
            third.close()


def test_nothing_serving_the_key_is_one_clear_line_naming_key_and_endpoints():
    text = (
        "rate_hz: 100\nxr: {type: synthetic}\nrobot: {type: remote, key: nobody, connect_timeout_s: 0.3}\n"
        "zenoh: {connect: [tcp/127.0.0.1:9]}\n"
    )
    with pytest.raises(DeviceError) as err:
        build_pipeline(load_pipeline(text=text, source="op.yaml"))
    msg = str(err.value)
    assert "nothing serves xrtk/nobody" in msg and "tcp/127.0.0.1:9" in msg and "\n" not in msg


def test_a_robot_speaking_another_schema_version_is_refused_by_name():
    listener = open_session(from_dict(ZenohSettings, {"listen": ["tcp/127.0.0.1:0"]}))
    try:
        from xrtk.plugins.remote.session import listening_endpoints

        (ep,) = listening_endpoints(listener)
        desc = schema.Description(
            name="r",
            joint_names=("a",),
            lower=[0.0],
            upper=[1.0],
            velocity_limit=[1.0],
            v=schema.SCHEMA_VERSION + 1,
        )
        payload = schema.Codec(schema.Description).encode(desc)
        q = listener.declare_queryable(
            "xrtk/future/description", lambda query: query.reply(query.key_expr, payload)
        )
        text = f"rate_hz: 100\nxr: {{type: synthetic}}\nrobot: {{type: remote, key: future}}\nzenoh: {{connect: [{ep}]}}\n"
        with pytest.raises(
            DeviceError, match=rf"schema v{schema.SCHEMA_VERSION + 1}.*speaks v{schema.SCHEMA_VERSION}"
        ):
            build_pipeline(load_pipeline(text=text, source="op.yaml"))
        q.undeclare()
    finally:
        close_session(listener)


def test_an_operator_at_another_rate_is_refused(tmp_path):
    with served(tmp_path) as server:
        with pytest.raises(DeviceError, match=r"served at 100 Hz.*set rate_hz: 100"):
            build_pipeline(load_pipeline(text=operator_yaml_at(endpoint(server), 50), source="operator.yaml"))


def operator_yaml_at(ep: str, rate: int) -> str:
    from remote_helpers import operator_yaml

    return operator_yaml(ep).replace("rate_hz: 100", f"rate_hz: {rate}")


def test_a_serve_pipeline_with_control_modes_is_refused(tmp_path):
    from xrtk.plugins.remote.serve import load_serve_pipeline
    from xrtk.registry import default_registry

    path = tmp_path / "p.yaml"
    path.write_text("robot: {type: kinematic}\ncontrol: [{type: arm-ik}]\n")
    with pytest.raises(ConfigError, match="belong in the operator pipeline"):
        load_serve_pipeline(str(path), [], default_registry())
    path.write_text("robot: {type: kinematic}\nserve: {hold_after_s: 0}\n")
    with pytest.raises(ConfigError, match=r"p.yaml:2:\d+ serve.hold_after_s: must be >= 0.005"):
        load_serve_pipeline(str(path), [], default_registry())


def test_the_robot_side_records_what_it_applies_with_its_own_camera(tmp_path):
    extra = (
        "video: {sources: [{type: synthetic, name: head, width: 160, height: 120, fps: 30}]}\n"
        f"recorder: {{type: lerobot, root: {tmp_path / 'ds'}, fps: 30, auto_start: true, episode_s: 1}}\n"
    )
    with served(tmp_path, extra=extra) as server:
        robot = operator(endpoint(server)).robot
        robot.connect()
        try:
            home = robot.read().position
            k = [0]

            def recorded() -> bool:
                k[0] += 1
                step_toward(robot, home + 0.001 * np.sin(k[0] / 20))
                return server.p.recorder.health()["episodes_saved"] >= 1

            wait_until(recorded, timeout_s=60, what="an episode saved on the robot side")
        finally:
            robot.close()
    s = server.summary()
    assert s["recorder"]["frames_saved"] >= 1 and s["video"]["frames"]["head"] >= 1


def test_an_operator_sending_faster_than_the_robot_rate_never_gets_more_writes(tmp_path):
    """The safety layer limits each write's step for one period: writes are paced to the rate."""
    with served(tmp_path) as server:
        raw = Raw(endpoint(server))
        try:
            home = position_of(raw.latest())
            codec = schema.Codec(schema.Command)
            start = server.counts["writes"]
            t0 = server.clock()
            for _ in range(30):  # each command as soon as the last one shows applied: far above 100 Hz
                cmd = raw.command(home + 1e-5 * raw.stamper._seq.get(schema.Command, 0))
                raw.put(codec.encode(cmd))
                raw.wait(lambda st, seq=cmd.seq: st.applied_seq >= seq, "the command applied")
            writes, elapsed_ns = server.counts["writes"] - start, server.last_write_ns - t0
        finally:
            raw.close()
    # one write per period on average, one of burst (all counted on the serve loop's own clock);
    # without the limit 30 round trips of ~1 ms would be 30 writes in a few periods
    assert writes <= elapsed_ns / server.period_ns + 2


def test_the_robot_side_estop_latches_refuses_commands_and_rearms_into_a_fresh_clutch(tmp_path):
    with served(tmp_path) as server:
        robot = operator(endpoint(server)).robot
        robot.connect()
        try:
            home = robot.read().position
            wait_until(lambda: step_toward(robot, home + 0.01), what="the robot at the first goal")
            server.request_estop()  # what SIGUSR1 does
            wait_until(lambda: server.estopped and server.holding, what="the e-stop latched")
            held = server.p.robot.read().position
            # an operator that even engages afresh moves nothing while it is latched
            wait_until(
                lambda: not step_toward(robot, home + 0.03) and server.counts["estop_refused"] >= 5,
                what="commands refused while latched",
            )
            assert np.array_equal(server.p.robot.read().position, held)
            epoch = robot.epoch
            server.request_rearm()  # SIGUSR2: the epoch moves on, so only a clutch after the re-arm counts
            wait_until(lambda: step_toward(robot, home + 0.03), what="the robot moving after the re-arm")
            assert robot.epoch > epoch and server.holds_by_reason["estop"] == 1
        finally:
            robot.close()


def test_another_robot_process_answering_makes_the_operator_engage_afresh(tmp_path):
    """A restarted xrtk serve starts at epoch 0 and knows nothing of the old clutch: the operator side
    takes it as an interruption and moves on to a new epoch by itself."""
    with served(tmp_path) as server:
        robot = operator(endpoint(server)).robot
        robot.connect()
        try:
            wait_until(lambda: step_toward(robot, robot.read().position + 0.0), what="driving")
            assert not robot.take_interruption()
            latest = robot._latest()
            other = schema.State(
                position=latest.position, velocity=latest.velocity, seq=1, sender="restarted"
            )
            payload = schema.Codec(schema.State).encode(other)
            robot._on_state(
                type("Sample", (), {"payload": type("P", (), {"to_bytes": lambda self: payload})()})()
            )
            epoch = robot.epoch
            assert robot.take_interruption() and robot.epoch == epoch + 1 and not robot.take_interruption()
        finally:
            robot.close()
