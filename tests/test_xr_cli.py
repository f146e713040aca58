"""``xrtk xr dump|monitor|record``, ``xrtk doctor`` and ``xrtk bench xr`` (all on loopback, discovery off)."""

from __future__ import annotations

import json
import socket
import threading
import time

import pytest

from xrtk.cli import main
from xrtk.devices.xrobotoolkit.emulator import HeadsetEmulator, full_frame

DUMP_KEYS = {
    "schema",
    "source",
    "serial",
    "seq",
    "timestamps",
    "input_mode",
    "app_focus",
    "head",
    "controllers",
    "hands",
    "body",
    "trackers",
}


def free_port() -> int:
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


def wait_until(pred, timeout: float = 5.0) -> bool:
    end = time.monotonic() + timeout
    while not pred():
        if time.monotonic() > end:
            return False
        time.sleep(0.005)
    return True


def headset_in_background(port: int, frames: int, serial: str = "CLI01", delay: float = 0.3):
    """Connects once the command listens, then sends ``frames`` tracking frames at ~100 Hz."""

    def run():
        end = time.monotonic() + 5
        while time.monotonic() < end:
            try:
                hs = HeadsetEmulator("127.0.0.1", port, serial=serial).connect()
                break
            except OSError:
                time.sleep(0.05)
        else:
            return
        time.sleep(0.05)
        try:
            for k in range(frames):
                hs.send_tracking(full_frame(1.0 + k * 0.01))
                time.sleep(0.01)
            time.sleep(delay)
        except OSError:  # the command stopped listening once it had enough
            pass
        hs.close()

    t = threading.Thread(target=run, daemon=True)
    t.start()
    return t


def test_dump_live_headset(capsys):
    port = free_port()
    t = headset_in_background(port, 5)
    rc = main(
        [
            "xr",
            "dump",
            "--bind",
            "127.0.0.1",
            "--port",
            str(port),
            "--no-discovery",
            "--count",
            "3",
            "--duration",
            "10",
        ]
    )
    t.join(5)
    assert rc == 0
    lines = [json.loads(x) for x in capsys.readouterr().out.splitlines()]
    assert len(lines) == 3
    d = lines[0]
    assert set(d) == DUMP_KEYS and d["schema"] == 1 and d["serial"] == "CLI01" and d["source"] == "pico"
    assert (
        len(d["hands"]["left"]["joints"]) == 26 and len(d["body"]["joints"]) == 24 and len(d["trackers"]) == 3
    )
    assert set(d["controllers"]["left"]) == {
        "p",
        "q",
        "axis",
        "axis_click",
        "grip",
        "trigger",
        "primary",
        "secondary",
        "menu",
    }
    assert len(d["head"]["q"]) == 4 and d["timestamps"]["device_ns"] == full_frame(1.0).device_stamp_ns
    assert [x["seq"] for x in lines] == [1, 2, 3]


def test_dump_replay_file(capsys):
    rc = main(["xr", "dump", "--source", "replay", "--count", "2"])
    assert rc == 0
    lines = [json.loads(x) for x in capsys.readouterr().out.splitlines()]
    assert len(lines) == 2 and lines[1]["seq"] == 2 and lines[0]["source"] == "replay"


def test_record_then_replay(tmp_path, capsys):
    port = free_port()
    out = tmp_path / "rec.jsonl"
    t = headset_in_background(port, 4, serial="REC01")
    rc = main(
        [
            "xr",
            "record",
            "--bind",
            "127.0.0.1",
            "--port",
            str(port),
            "--no-discovery",
            "--out",
            str(out),
            "--count",
            "4",
            "--duration",
            "10",
        ]
    )
    t.join(5)
    assert rc == 0 and out.exists()
    assert "REC01" in out.read_text()
    capsys.readouterr()
    assert main(["xr", "dump", "--source", "replay", "--file", str(out)]) == 0
    lines = [json.loads(x) for x in capsys.readouterr().out.splitlines()]
    assert [x["timestamps"]["predict_time_us"] for x in lines] == [
        full_frame(1.0 + k * 0.01).predict_time_us for k in range(4)
    ]


def test_monitor_once_and_render(capsys):
    from xrtk.devices.xrcli import render_monitor
    from xrtk.devices.xrobotoolkit.server import HeadsetServer, ServerSettings

    port = free_port()
    assert (
        main(["xr", "monitor", "--bind", "127.0.0.1", "--port", str(port), "--no-discovery", "--once"]) == 0
    )
    assert "no headset connected" in capsys.readouterr().out
    srv = HeadsetServer(ServerSettings(bind="127.0.0.1", port=0, discovery=False, rtt_interval_s=0.05))
    srv.start()
    try:
        with HeadsetEmulator("127.0.0.1", srv.port, serial="MON01") as hs:
            f = full_frame()
            f.right.primary = True
            hs.heartbeat()
            hs.send_tracking(f)
            end = time.monotonic() + 3
            while time.monotonic() < end and (srv.latest() is None or srv.headsets()[0]["rtt_ms"] is None):
                time.sleep(0.01)
            screen = render_monitor(srv.health())
    finally:
        srv.stop()
    assert "MON01" in screen and "127.0.0.1" in screen and "1.1.1" in screen
    assert "R: grip" in screen and "primary" in screen
    assert "rtt ms" in screen and "age ms" in screen
    assert "PICO 4 Ultra (XRoboToolkit app): predictTime is display time (us)" in screen


def test_monitor_shows_which_headset_drives_and_the_implausible_counts():
    from xrtk.devices.xrcli import render_monitor
    from xrtk.devices.xrobotoolkit.server import QUEST, HeadsetServer, ServerSettings

    srv = HeadsetServer(ServerSettings(bind="127.0.0.1", port=0, discovery=False, rtt_interval_s=0.0), QUEST)
    srv.start()
    try:
        with HeadsetEmulator("127.0.0.1", srv.port, serial="DRIVER") as a:
            a.send_tracking(full_frame())
            assert wait_until(lambda: srv.latest() is not None)
            with HeadsetEmulator("127.0.0.1", srv.port, serial="OTHER") as b:
                f = full_frame()
                f.body, f.trackers, f.left.grip = None, {}, 7.0  # implausible grip
                b.send_tracking(f)
                assert wait_until(lambda: srv.latest("OTHER") is not None)
                screen = render_monitor(srv.health())
    finally:
        srv.stop()
    rows = {line.split()[0]: line for line in screen.splitlines() if line.startswith(("DRIVER", "OTHER"))}
    assert rows["DRIVER"].split()[1] == "yes" and rows["OTHER"].split()[1] != "yes"
    assert rows["OTHER"].count("n/a") == 2  # body, trackers: a Quest cannot send them (not "0 Hz")
    assert "implausible: grip 1" in screen
    assert (
        "Meta Quest 3 (XRoboToolkit Quest app): predictTime is Unity time since app start (us); never sends body, trackers"
        in screen
    )


def test_doctor(capsys):
    port = free_port()
    assert main(["doctor", "--bind", "127.0.0.1", "--port", str(port), "--json"]) == 0
    r = json.loads(capsys.readouterr().out)
    assert r["tcp"]["free"] is True and r["wired"][0] == f"adb reverse tcp:{port} tcp:{port}"
    assert all(not a["address"].startswith("127.") for a in r["addresses"])
    busy = socket.socket()
    busy.bind(("127.0.0.1", 0))
    busy.listen(1)
    try:
        rc = main(["doctor", "--bind", "127.0.0.1", "--port", str(busy.getsockname()[1])])
    finally:
        busy.close()
    out = capsys.readouterr().out
    assert rc == 1 and "NOT free" in out and "adb reverse" in out


def test_the_bench_baseline_builds_the_same_frame_as_the_decoder():
    from xrtk.devices.xrcli import baseline_decode
    from xrtk.devices.xrobotoolkit.decode import TrackingDecoder
    from xrtk.devices.xrobotoolkit.encode import tracking_payload
    from xrtk.devices.xrobotoolkit.schema import frame_to_dict

    payload = tracking_payload(full_frame())
    ours, base = TrackingDecoder().decode_payload(payload).frame, baseline_decode(payload)
    assert {**frame_to_dict(ours), "source": "", "seq": 0} == {**frame_to_dict(base), "source": "", "seq": 0}
    assert not base.left_hand.poses.flags.writeable and not base.body.linear_velocity.flags.writeable


def test_bench_runs_and_reports(tmp_path, capsys):
    out = tmp_path / "bench.json"
    assert main(["bench", "xr", "--n", "40", "--seconds", "0.3", "--json", str(out)]) == 0
    r = json.loads(out.read_text())
    cases = [row["case"] for row in r["rows"]]
    assert cases[0].startswith("decode full packet") and cases[1].startswith("baseline")
    assert r["rows"][0]["bytes"] > 12000 and r["e2e"]["n"] > 0 and r["e2e"]["superseded"] >= 0
    assert r["machine"] and any("end to end" in n for n in r["notes"])


def test_xr_without_action_prints_help(capsys):
    assert main(["xr"]) == 2
    assert "dump" in capsys.readouterr().out


@pytest.mark.parametrize("bad", [["--allow-address", "nonsense"]])
def test_bad_settings_from_the_command_line(bad, capsys):
    assert main(["xr", "dump", "--bind", "127.0.0.1", "--port", "0", "--no-discovery", *bad]) == 2
    assert "not an IP address" in capsys.readouterr().err


# ---- no socket unless listening is the command's purpose ------------------------------------------


@pytest.fixture
def no_sockets(monkeypatch):
    """Any socket a command creates fails the test (replaying, listing, validating need none)."""

    def refuse(*a, **k):
        raise AssertionError("this command must not open a socket")

    for name in ("socket", "socketpair", "create_connection", "create_server"):
        monkeypatch.setattr(socket, name, refuse)


def test_monitor_replays_a_file_without_a_socket(no_sockets, capsys):
    assert main(["xr", "monitor", "--source", "replay", "--once"]) == 0
    screen = capsys.readouterr().out
    assert screen.startswith("xrtk xr monitor  replay on (built-in session)")
    assert "L: grip" in screen and " 90 " in screen  # the built-in session's rate, on the file's clock


def test_record_converts_a_file_without_a_socket(no_sockets, tmp_path, capsys):
    out = tmp_path / "copy.jsonl"
    assert main(["xr", "record", "--source", "replay", "--out", str(out), "--count", "5"]) == 0
    assert "5 tracking frames from (built-in session)" in capsys.readouterr().err
    assert main(["xr", "dump", "--file", str(out)]) == 0  # --file alone means replay
    copied = [json.loads(x) for x in capsys.readouterr().out.splitlines()]
    assert main(["xr", "dump", "--source", "replay", "--count", "5"]) == 0
    original = [json.loads(x) for x in capsys.readouterr().out.splitlines()]
    assert [d["timestamps"]["predict_time_us"] for d in copied] == [
        d["timestamps"]["predict_time_us"] for d in original
    ]
    t = [json.loads(x)["t"] for x in out.read_text().splitlines()[1:]]
    assert t == [round(k * 1e9 / 90) for k in range(5)]  # the file's timing, not the copy's


@pytest.mark.parametrize(
    "argv",
    [
        ["list-plugins"],
        ["pipelines"],
        ["describe", "pico"],
        ["validate", "pico"],
        ["validate", "default_video"],
        ["xr", "dump", "--source", "replay", "--count", "3"],
    ],
)
def test_commands_that_only_look_open_no_socket(no_sockets, argv, capsys):
    assert main(argv) == 0


def test_file_with_a_headset_source_is_an_error(capsys):
    argv = ["--bind", "127.0.0.1", "--port", "0", "--no-discovery", "--duration", "0.1"]
    assert main(["xr", "dump", "--source", "pico", "--file", "x.jsonl", *argv]) == 2
    assert "--file replays a file: use it with --source replay" in capsys.readouterr().err


def test_dump_says_it_is_waiting_for_a_headset(monkeypatch, capsys):
    from xrtk.devices import xrcli

    monkeypatch.setattr(xrcli, "WAIT_NOTICE_S", 0.0)
    rc = main(["xr", "dump", "--bind", "127.0.0.1", "--port", "0", "--no-discovery", "--duration", "0.1"])
    err = capsys.readouterr().err
    assert (
        rc == 0 and "xrtk xr dump: waiting for a headset on 127.0.0.1:" in err and "(see xrtk doctor)" in err
    )
