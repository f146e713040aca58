"""``xrtk pc-service``'s gRPC side, called through the committed stubs, against a loopback headset.

Every server binds 127.0.0.1 port 0 (gRPC and headset link), discovery off. Waits are for
conditions (messages arrived, a stream ended) with generous limits, never for time.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
from dataclasses import dataclass, field
from typing import Any

import pytest

grpc = pytest.importorskip("grpc", reason="grpcio is not installed (the test extra pulls it)")

from dataset_helpers import wait_for  # noqa: E402
from google.protobuf import empty_pb2  # noqa: E402

from xrtk.devices.xrobotoolkit.emulator import HeadsetEmulator, full_frame, headset_frame  # noqa: E402
from xrtk.devices.xrobotoolkit.encode import envelope, tracking_payload  # noqa: E402
from xrtk.devices.xrobotoolkit.framing import (  # noqa: E402
    CMD_BYTES_TO_DEVICE,
    CMD_CONNECT,
    CMD_CONTROL_JSON,
    CMD_CUSTOM_TO_PC,
    CMD_STATE_JSON,
    HEADSET_MAX_PAYLOAD,
)
from xrtk.devices.xrobotoolkit.pcservice import PXREAService_pb2 as pb  # noqa: E402
from xrtk.devices.xrobotoolkit.pcservice import PXREAService_pb2_grpc as pb_grpc  # noqa: E402
from xrtk.devices.xrobotoolkit.pcservice.service import PCService  # noqa: E402
from xrtk.devices.xrobotoolkit.server import HeadsetServer, ServerSettings  # noqa: E402
from xrtk.devices.xrobotoolkit.source import PicoSource  # noqa: E402
from xrtk.errors import ConfigError, DeviceError  # noqa: E402
from xrtk.settings import from_dict  # noqa: E402

TIMEOUT = 20.0  # generous: the machine may be loaded; every wait ends as soon as its condition holds


def settings(**kw: Any) -> ServerSettings:
    base = {"bind": "127.0.0.1", "port": 0, "discovery": False, "rtt_interval_s": 0.0}
    base.update(kw)
    return from_dict(ServerSettings, base)


class Feed:
    """One WatchServerFeedback stream read by a thread into ``msgs``."""

    def __init__(self, stub: Any, pid: int):
        self.call = stub.WatchServerFeedback(pb.VRPid(pid=pid))
        self.msgs: list[Any] = []
        self.error: Any = None
        self.cond = threading.Condition()
        self.ended = threading.Event()
        self.thread = threading.Thread(target=self._read, daemon=True)
        self.thread.start()

    def _read(self) -> None:
        try:
            for m in self.call:
                with self.cond:
                    self.msgs.append(m)
                    self.cond.notify_all()
        except grpc.RpcError as exc:
            self.error = exc
        finally:
            self.ended.set()
            with self.cond:
                self.cond.notify_all()

    def wait(self, pred, timeout: float = TIMEOUT) -> bool:
        """Whether ``pred(msgs)`` came true within ``timeout`` s."""
        with self.cond:
            return self.cond.wait_for(lambda: pred(self.msgs), timeout)

    def names(self) -> list[str]:
        with self.cond:
            return [m.name for m in self.msgs]

    def states(self) -> list[Any]:
        with self.cond:
            return [m.devicestatejson for m in self.msgs if m.name == "deviceStateJson"]

    def close(self) -> None:
        self.call.cancel()
        self.thread.join(timeout=TIMEOUT)


@dataclass
class Rig:
    svc: PCService
    server: HeadsetServer
    channel: Any
    stub: Any
    feeds: list[Feed] = field(default_factory=list)
    headsets: list[HeadsetEmulator] = field(default_factory=list)

    def feed(self, pid: int = 1) -> Feed:
        n = len(self.svc.health()["subscribers"])
        f = Feed(self.stub, pid)
        self.feeds.append(f)
        assert wait_for(
            lambda: len(self.svc.health()["subscribers"]) > n or f.ended.is_set(), "the subscription"
        )
        return f

    def headset(self, serial: str = "TestDevice") -> HeadsetEmulator:
        h = HeadsetEmulator(port=self.server.port, serial=serial).connect()
        self.headsets.append(h)
        assert wait_for(lambda: serial in self.server.serials(), f"headset {serial} identified")
        return h


@pytest.fixture
def rig():
    made: list[Rig] = []

    def make(forward: str = "driving", max_subscribers: int = 16, **kw: Any) -> Rig:
        svc = PCService("127.0.0.1:0", forward, max_subscribers)
        server = HeadsetServer(settings(**kw), on_raw=svc.on_raw, on_link=svc.on_link)
        server.start()
        svc.start(server)
        channel = grpc.insecure_channel(f"127.0.0.1:{svc.port}")
        r = Rig(svc, server, channel, pb_grpc.EAServiceStub(channel))
        made.append(r)
        return r

    yield make
    for r in made:
        for h in r.headsets:
            h.close()
        for f in r.feeds:
            f.close()
        r.channel.close()
        r.svc.stop()
        r.server.stop()


def received(h: HeadsetEmulator, cmd: int, payload: bytes) -> bool:
    return h.wait_received(lambda fr: fr.cmd == cmd and fr.payload == payload, timeout=TIMEOUT) is not None


def test_the_proto_matches_the_spec_field_numbers():
    fb = pb.ServerFeedback.DESCRIPTOR.fields_by_name
    assert {n: fb[n].number for n in ("name", "devid", "devstatus", "devblob", "devicestatejson")} == {
        "name": 1,
        "devid": 3,
        "devstatus": 5,
        "devblob": 6,
        "devicestatejson": 15,
    }
    assert [f.name for f in fb["devid"].containing_oneof.fields] == [
        "devid",
        "devstatus",
        "devblob",
        "devicestatejson",
    ]
    numbers = {
        m: [(f.name, f.number) for f in getattr(pb, m).DESCRIPTOR.fields] for m in ("VRPid", "DeviceStatus")
    }
    assert numbers == {"VRPid": [("pid", 1)], "DeviceStatus": [("devid", 1), ("status", 2)]}
    for m in ("DeviceBlob", "DeviceBytesInfo"):
        assert [(f.name, f.number) for f in getattr(pb, m).DESCRIPTOR.fields] == [
            ("devid", 1),
            ("content", 2),
        ]
    assert [(f.name, f.number) for f in pb.DeviceStateJson.DESCRIPTOR.fields] == [
        ("devid", 1),
        ("statejson", 2),
    ]
    assert [(f.name, f.number) for f in pb.DeviceControlParameterJson.DESCRIPTOR.fields] == [
        ("devid", 1),
        ("parameter", 2),
    ]
    assert [(f.name, f.number) for f in pb.RoomBytesInfo.DESCRIPTOR.fields] == [("content", 1)]
    svc = pb.DESCRIPTOR.services_by_name["EAService"]
    assert svc.full_name == "PXREAService.EAService"
    assert {m.name: (m.input_type.full_name, m.output_type.full_name) for m in svc.methods} == {
        "SendBeat": ("google.protobuf.Empty", "google.protobuf.Empty"),
        "WatchServerFeedback": ("PXREAService.VRPid", "PXREAService.ServerFeedback"),
        "CancelServerFeedback": ("PXREAService.VRPid", "google.protobuf.Empty"),
        "DeviceControlJson": ("PXREAService.DeviceControlParameterJson", "google.protobuf.Empty"),
        "SendBytesToDevice": ("PXREAService.DeviceBytesInfo", "google.protobuf.Empty"),
        "SendBytesToRoom": ("PXREAService.RoomBytesInfo", "google.protobuf.Empty"),
    }


def test_send_beat(rig):
    r = rig()
    assert r.stub.SendBeat(empty_pb2.Empty(), timeout=TIMEOUT) == empty_pb2.Empty()


def test_feedback_events_arrive_in_order(rig):
    r = rig()
    feed = r.feed(pid=7)
    h = r.headset("TestDevice")
    tracking = headset_frame(CMD_STATE_JSON, tracking_payload(full_frame()))
    h.send(tracking)
    h.send(headset_frame(CMD_CUSTOM_TO_PC, b"\xa1\x03\x02\x00\x00\x00SN1\x00\xff"))
    h.send(headset_frame(CMD_CONNECT, "TestDevice|1"))  # the app identifying again: deviceConnect
    assert feed.wait(lambda m: len(m) >= 4)
    h.close()
    want = ["deviceFind", "deviceStateJson", "deviceCustomMessage", "deviceConnect", "deviceMissing"]
    assert feed.wait(lambda m: len(m) >= 5), feed.names()
    assert feed.names() == want
    find, state, custom, connect, missing = feed.msgs
    assert find.WhichOneof("FeedbackArgs") == "devid" and find.devid == "TestDevice"
    assert state.devicestatejson.devid == "TestDevice"
    assert state.devicestatejson.statejson.encode() == tracking_payload(full_frame())
    assert (
        custom.devblob.devid == "TestDevice"
        and custom.devblob.content == b"\xa1\x03\x02\x00\x00\x00SN1\x00\xff"
    )
    assert (connect.devstatus.devid, connect.devstatus.status) == ("TestDevice", 1)
    assert missing.WhichOneof("FeedbackArgs") == "devid" and missing.devid == "TestDevice"


def test_a_new_subscriber_hears_of_the_online_headsets_first(rig):
    r = rig()
    r.headset("A")
    r.headset("B")
    feed = r.feed()
    assert feed.wait(lambda m: len(m) >= 2)
    assert sorted((m.name, m.devid) for m in feed.msgs[:2]) == [("deviceFind", "A"), ("deviceFind", "B")]


def test_several_subscribers_each_get_every_message(rig):
    r = rig()
    feeds = [r.feed(pid) for pid in (11, 12, 13)]
    h = r.headset()
    payloads = [envelope("Custom", json.dumps({"i": i})).encode() for i in range(40)]
    for p in payloads:
        h.send(headset_frame(CMD_STATE_JSON, p))
    for f in feeds:
        assert f.wait(lambda m: len(m) >= 41), f.names()
        assert f.names()[0] == "deviceFind"
        assert [s.statejson.encode() for s in f.states()] == payloads
    assert [s["sent"] for s in r.svc.health()["subscribers"]] == [41, 41, 41]


def test_cancel_ends_that_pids_stream_only(rig):
    r = rig()
    one, two = r.feed(pid=1), r.feed(pid=2)
    h = r.headset()
    assert one.wait(lambda m: len(m) >= 1) and two.wait(lambda m: len(m) >= 1)
    r.stub.CancelServerFeedback(pb.VRPid(pid=1), timeout=TIMEOUT)
    assert one.ended.wait(TIMEOUT)
    assert one.error is None  # ended by the server: the stream completed, it did not fail
    assert wait_for(lambda: [s["pid"] for s in r.svc.health()["subscribers"]] == [2], "pid 1 unsubscribed")
    h.send(headset_frame(CMD_STATE_JSON, envelope("After", "")))
    assert two.wait(lambda m: len(m) >= 2)
    assert two.msgs[1].devicestatejson.statejson == envelope("After", "")
    assert not two.ended.is_set()
    assert one.names() == ["deviceFind"]


def test_a_client_that_goes_away_is_unsubscribed(rig):
    r = rig()
    f = r.feed(pid=3)
    f.close()
    assert wait_for(lambda: r.svc.health()["subscribers"] == [], "the subscriber gone")


def test_device_control_json_reaches_the_headset_byte_exact(rig):
    r = rig()
    h = r.headset("PICO-1")
    param = json.dumps({"functionName": "CameraRecord", "value": json.dumps({"on": 1, "note": "größe"})})
    r.stub.DeviceControlJson(pb.DeviceControlParameterJson(devid="PICO-1", parameter=param), timeout=TIMEOUT)
    assert received(h, CMD_CONTROL_JSON, param.encode("utf-8"))
    r.stub.DeviceControlJson(pb.DeviceControlParameterJson(devid="", parameter="[1]"), timeout=TIMEOUT)
    assert received(h, CMD_CONTROL_JSON, b"[1]")  # empty devid: the driving (here: the only) headset


def test_send_bytes_to_device_is_binary_safe(rig):
    r = rig()
    h = r.headset("PICO-1")
    blob = bytes(range(256)) + b"\xaa\x55\x10\x00\xff\xfe"
    r.stub.SendBytesToDevice(pb.DeviceBytesInfo(devid="PICO-1", content=blob), timeout=TIMEOUT)
    assert received(h, CMD_BYTES_TO_DEVICE, blob)


def test_send_bytes_to_room_reaches_every_headset(rig):
    r = rig()
    a, b = r.headset("A"), r.headset("B")
    blob = b"\x00\xaa room \xff"
    r.stub.SendBytesToRoom(pb.RoomBytesInfo(content=blob), timeout=TIMEOUT)
    assert received(a, CMD_BYTES_TO_DEVICE, blob) and received(b, CMD_BYTES_TO_DEVICE, blob)


def test_state_larger_than_16_kb_arrives_whole(rig):
    r = rig()
    feed = r.feed()
    h = r.headset()
    inner = tracking_payload(full_frame()).decode()
    big = envelope("Tracking", json.loads(inner)["value"] + " " * 0)  # the real frame...
    padded = json.dumps({"functionName": "Big", "value": "x" * 40_000}).encode()  # ...and 40 kB
    assert len(padded) > 16352
    h.send(headset_frame(CMD_STATE_JSON, big) + headset_frame(CMD_STATE_JSON, padded))
    assert feed.wait(lambda m: len(m) >= 3)
    assert [s.statejson.encode() for s in feed.states()] == [big.encode(), padded]


def test_bad_requests_get_a_one_line_error_and_lose_nothing(rig):
    r = rig()
    feed = r.feed()
    h = r.headset("PICO-1")
    cases = [
        (
            r.stub.DeviceControlJson,
            pb.DeviceControlParameterJson(devid="PICO-1", parameter="{not json"),
            "INVALID_ARGUMENT",
            "not JSON",
        ),
        (
            r.stub.DeviceControlJson,
            pb.DeviceControlParameterJson(devid="Nope", parameter="{}"),
            "NOT_FOUND",
            "no connected headset 'Nope' (connected: PICO-1)",
        ),
        (
            r.stub.SendBytesToDevice,
            pb.DeviceBytesInfo(devid="Nope", content=b"x"),
            "NOT_FOUND",
            "no connected headset 'Nope'",
        ),
        (
            r.stub.SendBytesToDevice,
            pb.DeviceBytesInfo(devid="PICO-1", content=b"x" * (HEADSET_MAX_PAYLOAD + 1)),
            "INVALID_ARGUMENT",
            "64497-byte limit",
        ),
    ]
    for rpc, req, code, text in cases:
        with pytest.raises(grpc.RpcError) as info:
            rpc(req, timeout=TIMEOUT)
        assert info.value.code().name == code
        assert text in info.value.details() and "nothing sent" in info.value.details()
        assert "\n" not in info.value.details()
    assert r.svc.health()["bad_input"] == {"bad_json": 1, "too_large": 1, "unknown_device": 2}
    # nothing of it reached the headset; the link, the stream and the next request are fine
    r.stub.DeviceControlJson(
        pb.DeviceControlParameterJson(devid="PICO-1", parameter='{"ok":1}'), timeout=TIMEOUT
    )
    assert received(h, CMD_CONTROL_JSON, b'{"ok":1}')
    assert [fr.payload for fr in h.received if fr.cmd in (CMD_CONTROL_JSON, CMD_BYTES_TO_DEVICE)] == [
        b'{"ok":1}'
    ]
    h.send(headset_frame(CMD_STATE_JSON, envelope("Still", "")))
    assert feed.wait(lambda m: any(s.statejson == envelope("Still", "") for s in feed.states()))


def test_room_without_headsets_is_an_error(rig):
    r = rig()
    with pytest.raises(grpc.RpcError) as info:
        r.stub.SendBytesToRoom(pb.RoomBytesInfo(content=b"x"), timeout=TIMEOUT)
    assert info.value.code().name == "NOT_FOUND" and "no headset is connected" in info.value.details()


def test_xrtks_own_rtt_probe_answers_are_not_forwarded(rig):
    r = rig(rtt_interval_s=0.05)
    feed = r.feed()
    r.headset("PICO-1")
    assert wait_for(
        lambda: (r.server.headsets() or [{}])[0].get("rtt_ms") is not None, "an RTT probe answered"
    )
    rounds = r.server.timer_rounds
    assert wait_for(lambda: r.server.timer_rounds >= rounds + 2, "two more timer rounds")
    assert "deviceStateJson" not in feed.names()
    # an SDK client's own probe is answered to the subscribers
    r.stub.DeviceControlJson(
        pb.DeviceControlParameterJson(devid="PICO-1", parameter=envelope("timeTest", "")), timeout=TIMEOUT
    )
    assert feed.wait(lambda m: any(x.name == "deviceStateJson" for x in m))
    assert [s.statejson for s in feed.states()] == ["timeTest"]


def test_state_comes_from_the_driving_headset_only(rig):
    r = rig()
    feed = r.feed()
    a, b = r.headset("A"), r.headset("B")
    a.send_tracking(full_frame(1.0))
    assert wait_for(lambda: r.server.selected_serial() == "A", "A driving")
    b.send_tracking(full_frame(2.0))
    b.send(headset_frame(CMD_CUSTOM_TO_PC, b"from B"))
    # B's frames handled (handshake 2 + these 2) before A's last one: had they been forwarded, they came first
    assert wait_for(
        lambda: any(h["serial"] == "B" and h["frames"] >= 4 for h in r.server.headsets()), "B's frames"
    )
    a.send(headset_frame(CMD_STATE_JSON, envelope("Last", "")))
    assert feed.wait(lambda m: any(s.statejson == envelope("Last", "") for s in feed.states()))
    assert {s.devid for s in feed.states()} == {"A"}
    assert "deviceCustomMessage" not in feed.names()
    assert sorted(m.devid for m in feed.msgs if m.name == "deviceFind") == ["A", "B"]


def test_forward_all_tags_every_headsets_state(rig):
    r = rig(forward="all")
    feed = r.feed()
    a, b = r.headset("A"), r.headset("B")
    a.send_tracking(full_frame(1.0))
    assert wait_for(lambda: r.server.selected_serial() == "A", "A driving")
    b.send(headset_frame(CMD_STATE_JSON, envelope("FromB", "")))
    assert feed.wait(lambda m: any(s.devid == "B" for s in feed.states()))


def test_the_allowlist_keeps_other_headsets_invisible(rig):
    r = rig(allow_serials=["A"])
    feed = r.feed()
    r.headset("A")
    other = HeadsetEmulator(port=r.server.port, serial="Intruder").connect()
    try:
        assert other.wait_closed(TIMEOUT)
    finally:
        other.close()
    assert r.server.health()["refused"] == 1
    assert feed.wait(lambda m: len(m) >= 1)
    assert [(m.name, m.devid) for m in feed.msgs] == [("deviceFind", "A")]


def test_more_subscribers_than_allowed_are_refused_clearly(rig):
    r = rig(max_subscribers=1)
    r.feed(pid=1)
    extra = Feed(r.stub, 2)
    r.feeds.append(extra)
    assert extra.ended.wait(TIMEOUT)
    assert extra.error.code().name == "RESOURCE_EXHAUSTED" and "max_subscribers" in extra.error.details()


def test_a_second_service_on_the_same_port_fails_clearly(rig):
    r = rig()
    other = PCService(f"127.0.0.1:{r.svc.port}")
    with pytest.raises(DeviceError, match=r"cannot listen for SDK clients on 127\.0\.0\.1:"):
        other.start(r.server)


@pytest.mark.parametrize(
    ("bind", "forward", "text"),
    [
        ("localhost:60061", "driving", "expected IP:PORT"),
        ("127.0.0.1:70000", "driving", "0..65535"),
        ("127.0.0.1:1", "some", "forward 'some'"),
    ],
)
def test_bad_settings_are_config_errors(bind, forward, text):
    with pytest.raises(ConfigError, match=text):
        PCService(bind, forward)


def test_the_pico_source_serves_sdk_clients_from_its_own_headset():
    src = PicoSource(settings(sdk_service=True, sdk_service_bind="127.0.0.1:0"), None)
    src.connect()
    try:
        svc = src.sdk_service
        channel = grpc.insecure_channel(svc.address)
        feed = Feed(pb_grpc.EAServiceStub(channel), 5)
        assert wait_for(lambda: len(src.health()["sdk_service"]["subscribers"]) == 1, "the subscription")
        with HeadsetEmulator(port=src.port, serial="Shared") as h:
            frame = full_frame(3.0)
            h.send_tracking(frame)
            assert feed.wait(lambda m: len(m) >= 2)
            assert (
                wait_for(src.latest, "a frame in the source") is not None
            )  # xrtk's own loop reads the same headset
            assert src.latest().head is not None
            assert feed.states()[0].statejson.encode() == tracking_payload(frame)
        feed.close()
        channel.close()
    finally:
        src.close()
    assert not svc.running


def test_the_source_without_the_setting_opens_no_grpc_port():
    src = PicoSource(settings(), None)
    assert src.sdk_service is None
    assert "sdk_service" not in src.health()


#: ``xrtk pc-service`` on loopback ephemeral ports, discovery off
CLI = [sys.executable, "-m", "xrtk.cli", "pc-service", "--bind", "127.0.0.1:0", "--headset-bind", "127.0.0.1"]
CLI += ["--headset-port", "0", "--no-discovery"]


def _start_cli(cwd: Any, *extra: str) -> tuple[subprocess.Popen, dict[str, str]]:
    cmd = [*CLI, *extra]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=cwd)
    found: dict[str, str] = {}
    assert proc.stdout is not None
    for line in proc.stdout:
        if line.startswith("pc-service: SDK clients: "):
            found["grpc"] = line.split()[3]
        elif line.startswith("pc-service: headsets: "):
            found["headsets"] = line.split()[2]
            break
    return proc, found


def test_the_cli_prints_ports_headsets_and_stops_cleanly_on_ctrl_c(tmp_path):
    proc, ports = _start_cli(tmp_path)  # cwd: not a checkout's stale build metadata
    try:
        assert set(ports) == {"grpc", "headsets"}, proc.stderr.read() if proc.poll() is not None else ports
        channel = grpc.insecure_channel(ports["grpc"])
        feed = Feed(pb_grpc.EAServiceStub(channel), 9)
        with HeadsetEmulator(port=int(ports["headsets"].rsplit(":", 1)[1]), serial="CliDevice") as h:
            assert feed.wait(lambda m: len(m) >= 1)
            h.send(headset_frame(CMD_STATE_JSON, envelope("X", "")))
            assert feed.wait(lambda m: len(m) >= 2)
        assert feed.wait(lambda m: len(m) >= 3)  # deviceMissing
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=TIMEOUT)
        feed.close()
        channel.close()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 0, err
    assert "pc-service: headset CliDevice connected" in out
    assert "pc-service: headset CliDevice left" in out
    assert "pc-service: stopped: 3 messages forwarded" in out
    assert "pc-service: subscriber pid 9 (" in out and "joined (1 subscriber)" in out


def test_the_cli_without_grpc_names_the_extra(tmp_path):
    blocker = tmp_path / "grpc.py"
    blocker.write_text("raise ImportError('blocked for this test', name='grpc')\n")
    env = {**os.environ, "PYTHONPATH": f"{tmp_path}{os.pathsep}{os.environ.get('PYTHONPATH', '')}"}
    out = subprocess.run(
        CLI,
        capture_output=True,
        text=True,
        env=env,
        cwd=tmp_path,
        timeout=TIMEOUT * 3,
    )
    assert out.returncode == 2
    assert "xrtk[pc-service]" in out.stderr and out.stderr.count("\n") == 1


def test_frames_queued_just_before_stop_still_reach_the_headset():
    server = HeadsetServer(settings())
    server.start()
    try:
        with HeadsetEmulator(port=server.port, serial="Quick") as h:
            assert wait_for(lambda: "Quick" in server.serials(), "Quick identified")
            for i in range(50):
                assert server.send_frame(CMD_BYTES_TO_DEVICE, b"%d" % i, "Quick")
            server.stop()  # at once: what was queued goes out before the sockets close
            assert received(h, CMD_BYTES_TO_DEVICE, b"49")
            assert [fr.payload for fr in h.received if fr.cmd == CMD_BYTES_TO_DEVICE] == [
                b"%d" % i for i in range(50)
            ]
    finally:
        server.stop()


def test_stop_ends_the_streams_and_the_threads():
    server = HeadsetServer(settings())
    svc = PCService("127.0.0.1:0")
    server.start()
    svc.start(server)
    channel = grpc.insecure_channel(svc.address)
    feed = Feed(pb_grpc.EAServiceStub(channel), 4)
    try:
        wait_for(lambda: svc.health()["subscribers"], "the subscription")
        svc.stop()
        assert feed.ended.wait(TIMEOUT)
    finally:
        feed.close()
        channel.close()
        svc.stop()
        server.stop()
    assert not svc.running
    wait_for(
        lambda: not [t for t in threading.enumerate() if t.name.startswith("xrtk-pcservice")],
        "no service threads",
    )


def test_the_benchmark_times_every_message_to_every_subscriber():
    import argparse

    from xrtk.devices.xrobotoolkit.pcservice.bench import run_bench

    out = run_bench(argparse.Namespace(seconds=0.2, subscribers=2))
    rows = {r["case"]: r for r in out["rows"]}
    n = 18  # 0.2 s at 90 Hz
    assert rows["baseline: headset link alone (frame -> on_raw)"]["n"] == n
    for k in (1, 2):
        row = rows[f"gRPC deviceStateJson, {k} subscriber(s), each"]
        assert (row["n"], row["lost"]) == (n * k, 0)  # nothing dropped: each queue holds 512
        assert 0 < row["median_us"] <= row["p99_us"]
    assert out["columns"][:4] == ["case", "median_us", "p99_us", "vs_baseline"]


def test_the_setting_without_grpc_names_the_extra(monkeypatch):
    from xrtk.devices.xrobotoolkit import pcservice
    from xrtk.errors import MissingDependencyError

    monkeypatch.delitem(sys.modules, "xrtk.devices.xrobotoolkit.pcservice.service")
    monkeypatch.delattr(pcservice, "service")  # imported afresh, without grpc
    monkeypatch.setitem(sys.modules, "grpc", None)  # not installed
    with pytest.raises(MissingDependencyError, match=r"'grpc', which is not installed.*xrtk\[pc-service\]"):
        PicoSource(settings(sdk_service=True, sdk_service_bind="127.0.0.1:0"), None)


def test_the_committed_generated_code_is_what_the_proto_gives(tmp_path, capsys):
    pytest.importorskip("grpc_tools", reason="grpcio-tools is not installed (the test extra pulls it)")
    from xrtk.devices.xrobotoolkit.pcservice import regenerate

    assert regenerate.main(["--out", str(tmp_path)]) == 0
    for name in regenerate.GENERATED:
        assert (tmp_path / name).read_bytes() == (regenerate.HERE / name).read_bytes(), (
            f"{name} is stale: run python devices/xrobotoolkit/pcservice/regenerate.py"
        )
