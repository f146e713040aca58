"""The REAL official SDK wheel (``xrobotoolkit-sdk`` 1.1.0, the ``sdk`` extra) against ``xrtk pc-service``.

Each test starts ``xrtk pc-service`` in a subprocess (gRPC and headset link on loopback ephemeral
ports, read back from its output, discovery off), streams the shared scenario from a loopback
headset into it, and runs the shared check script tests/sdk_scripts/official_api_check.py (written
only against the official function list) with the wheel in another subprocess. The wheel's C SDK
reads ``PXREASetting.ini`` (``[Client] connectAddr/connectPort``) from its working directory, so
the port is not fixed: each script runs in its own directory with an ini naming the service's
ephemeral port; nothing here touches 60061.

Without the wheel these tests skip, saying why (its import error); with ``XRTK_REQUIRE_SDK=1``
(CI sets it, after installing the ``sdk`` extra) they fail instead.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest
from sdk_scripts import scenario

from xrtk.devices.xrobotoolkit.framing import CMD_BYTES_TO_DEVICE, CMD_CONTROL_JSON

SCRIPT = Path(__file__).resolve().parent / "sdk_scripts" / "official_api_check.py"
FIXTURES = Path(__file__).resolve().parents[1].parent / "shared" / "fixtures" / "xrobotoolkit"
REQUIRE_ENV = "XRTK_REQUIRE_SDK"
TIMEOUT = 120.0  # generous; every wait ends as soon as its condition holds
CLI = "import sys; from xrtk.cli import main; sys.exit(main())"


def _wheel_problem() -> str | None:
    """Why the official module cannot be used here (None: it imports, and it is the wheel)."""
    probe = "import xrobotoolkit_sdk as x, sys; print(x.__file__); sys.exit(0 if hasattr(x, 'init') else 3)"
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=TIMEOUT)
    if out.returncode != 0:
        last = (out.stderr.strip().splitlines() or ["no output"])[-1]
        return f"the official xrobotoolkit_sdk wheel does not load here: {last} (pip install 'xrtk[sdk]')"
    if "compat" in Path(out.stdout.strip()).parts:
        return f"xrobotoolkit_sdk is xrtk's compat module ({out.stdout.strip()}), not the official wheel"
    return None


@pytest.fixture(scope="module")
def wheel() -> None:
    problem = _wheel_problem()
    if problem is None:
        return
    if os.environ.get(REQUIRE_ENV) == "1":
        pytest.fail(f"{problem} ({REQUIRE_ENV}=1: the wheel must be installed)", pytrace=False)
    pytest.skip(problem)


class Service:
    """``xrtk pc-service`` in a subprocess; ``grpc_port`` and ``headset_port`` read from its output."""

    def __init__(self, cwd: Path, *extra: str):
        cmd = [
            sys.executable,
            "-c",
            CLI,
            "pc-service",
            "--bind",
            "127.0.0.1:0",
            "--headset-bind",
            "127.0.0.1",
        ]
        cmd += ["--headset-port", "0", "--no-discovery", *extra]
        # cwd: not the checkout, whose stale xrtk.egg-info (if any) would shadow the entry points
        self.proc = subprocess.Popen(cmd, cwd=cwd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        self.lines: list[str] = []
        ports: dict[str, int] = {}
        assert self.proc.stdout is not None
        for line in self.proc.stdout:  # ends at EOF if the service dies
            self.lines.append(line)
            words = line.split()
            if line.startswith("pc-service: SDK clients: "):
                ports["grpc"] = int(words[3].rsplit(":", 1)[1])
            elif line.startswith("pc-service: headsets: "):
                ports["headsets"] = int(words[2].rsplit(":", 1)[1])
                break
        if len(ports) != 2:
            self.stop()
            raise AssertionError(f"xrtk pc-service did not start: {self.out}{self.err}")
        self.grpc_port, self.headset_port = ports["grpc"], ports["headsets"]
        self.out = self.err = ""

    def stop(self) -> int:
        """Ctrl-C, then the exit code (the output in ``out`` / ``err``)."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
        try:
            out, err = self.proc.communicate(timeout=TIMEOUT)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            out, err = self.proc.communicate()
        self.out, self.err = "".join(self.lines) + out, err
        return self.proc.returncode


def script_dir(tmp_path: Path, name: str, grpc_port: int) -> Path:
    """A working directory whose PXREASetting.ini points the wheel at the service."""
    d = tmp_path / name
    d.mkdir()
    (d / "PXREASetting.ini").write_text(f"[Client]\nconnectAddr=127.0.0.1\nconnectPort={grpc_port}\n")
    return d


def start_script(cwd: Path, expected: Path, *args: str) -> subprocess.Popen:
    cmd = [sys.executable, str(SCRIPT), str(expected), "--timeout", "60", "--out", str(cwd / "result.json")]
    return subprocess.Popen([*cmd, *args], cwd=cwd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def finish(proc: subprocess.Popen) -> tuple[int, str, str]:
    try:
        out, err = proc.communicate(timeout=TIMEOUT)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    return proc.returncode, out, err


def assert_passed_with_the_wheel(cwd: Path, rc: int, err: str) -> dict[str, Any]:
    result = json.loads((cwd / "result.json").read_text())
    bad = {k: result["checks"][k] for k in result["failed"]}
    assert rc == 0 and result["ok"], (json.dumps(bad)[:3000], err[-2000:])
    assert result["functions_called"] == 38
    assert len(result["checks"]) == 34 + 3  # every getter, both senders and the invalid JSON
    module = Path(result["module"])
    assert "compat" not in module.parts and module.parts[-2] == "xrobotoolkit_sdk"  # the real wheel
    return result


def check_headset_got_the_sends(headset: scenario.StreamingHeadset) -> None:
    exp = scenario.expected()
    assert headset.wait_for(CMD_CONTROL_JSON, exp["control_json"].encode(), timeout=TIMEOUT) is not None
    assert headset.wait_for(CMD_BYTES_TO_DEVICE, scenario.BLOB, timeout=TIMEOUT) is not None  # byte-exact
    assert all(b"not json" not in fr.payload for fr in headset.frames(CMD_CONTROL_JSON))


def run_check(tmp_path: Path, fixtures: Path | None, clients: int = 1) -> Service:
    service = Service(tmp_path)
    try:
        exp = scenario.write_expected(tmp_path / "expected.json", fixtures)
        with scenario.StreamingHeadset(service.headset_port, scenario.messages(fixtures)) as headset:
            dirs = [script_dir(tmp_path, f"client{i}", service.grpc_port) for i in range(clients)]
            procs = [start_script(d, exp) for d in dirs]  # all at once: several subscribers
            outcomes = [finish(p) for p in procs]
            check_headset_got_the_sends(headset)
        for d, (rc, _, err) in zip(dirs, outcomes):
            assert_passed_with_the_wheel(d, rc, err)
    finally:
        code = service.stop()
    assert code == 0, service.err[-3000:]
    return service


@pytest.mark.shared("fixtures/xrobotoolkit/sample_unitydemo_hand.json")
def test_the_official_wheel_reads_every_value_through_pc_service(wheel, tmp_path):
    service = run_check(tmp_path, FIXTURES)
    assert f"pc-service: headset {scenario.SERIAL} connected" in service.out
    assert "joined (1 subscriber)" in service.out


def test_two_official_clients_at_once_both_get_everything(wheel, tmp_path):
    """The original service ends every other stream when one subscribes; here both scripts pass."""
    service = run_check(tmp_path, None, clients=2)
    assert "joined (2 subscribers)" in service.out


def test_the_wheel_raises_for_an_unknown_device(wheel, tmp_path):
    service = Service(tmp_path)
    try:
        d = script_dir(tmp_path, "client", service.grpc_port)
        code = (  # data first (the connection is up), then the call; close() right after init() can hang
            "import time, xrobotoolkit_sdk as x\n"
            "x.init()\n"
            "end = time.monotonic() + 60\n"
            "while not x.get_time_stamp_ns() and time.monotonic() < end:\n"
            "    time.sleep(0.02)\n"
            "try:\n"
            "    x.device_control_json('NoSuchHeadset', '{\"a\": 1}')\n"
            "except RuntimeError as exc:\n"
            "    print('\\nRAISED', exc)\n"
            "x.close()\n"
        )
        with scenario.StreamingHeadset(service.headset_port, scenario.messages()):
            rc, out, err = finish(
                subprocess.Popen(
                    [sys.executable, "-c", code],
                    cwd=d,
                    stdout=subprocess.PIPE,
                    stderr=subprocess.PIPE,
                    text=True,
                )
            )
    finally:
        assert service.stop() == 0, service.err[-3000:]
    assert rc == 0, err[-2000:]
    assert "\nRAISED" in out
    assert "no connected headset 'NoSuchHeadset'" in service.err  # the service's one-line reason


#: xrtk's own ``xrobotoolkit-sdk`` XR source on the real wheel: one frame with every section, as JSON
SDK_SOURCE = """
import json, time
from xrtk.devices.xr_sdk import XRSdkSettings, XRSdkSource
src = XRSdkSource(XRSdkSettings(), None)
src.connect()
end, f = time.monotonic() + 60, None
while time.monotonic() < end:
    f = src.latest()
    if f is not None and f.body is not None and f.left_hand is not None and len(f.trackers) == 3:
        break
    time.sleep(0.02)
out = None if f is None else {
    "head": f.head.pose.to_array().tolist(),
    "body": f.body is not None,
    "trackers": sorted(f.trackers),
    "hand0": [float(v) for v in f.left_hand.poses[0]] if f.left_hand is not None else None,
    "health": src.health(),
}
src.close()
print("\\nRESULT " + json.dumps(out))
"""


def changing_stamps() -> list[bytes]:
    """The scenario's messages A and B with top-level ``timeStampNs`` differing by one.

    The source builds a frame when ``get_time_stamp_ns()`` changes; with one stamp for both (as the
    scenario has) its only frame could be taken between A and B (no body yet, under load). Streamed
    A, B, A, B, ... the stamp changes with every message, so frames keep coming."""
    a, b = scenario.tracking_objects()
    return [
        scenario.envelope_bytes({**obj, "timeStampNs": scenario.TIME_STAMP_NS + k})
        for k, obj in enumerate((a, b))
    ]


def test_xrtks_sdk_source_reads_the_real_wheel_through_pc_service(wheel, tmp_path):
    """The ``xrobotoolkit-sdk`` XR source of a pipeline, on the official wheel, fed by xrtk pc-service."""
    service = Service(tmp_path)
    try:
        d = script_dir(tmp_path, "client", service.grpc_port)
        with scenario.StreamingHeadset(service.headset_port, changing_stamps()):
            argv = [sys.executable, "-c", SDK_SOURCE]
            rc, out, err = finish(
                subprocess.Popen(argv, cwd=d, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
            )
    finally:
        assert service.stop() == 0, service.err[-3000:]
    assert rc == 0, err[-2000:]
    got = json.loads(out.split("\nRESULT ", 1)[1].splitlines()[0])
    exp = scenario.expected()["functions"]
    assert got is not None, out[-2000:]
    assert got["head"] == pytest.approx(exp["get_headset_pose"], abs=1e-6)
    assert got["hand0"] == pytest.approx(exp["get_left_hand_tracking_state"][0], abs=1e-6)
    assert got["body"] and got["trackers"] == sorted(exp["get_motion_tracker_serial_numbers"])
    assert got["health"]["errors"] == 0 and got["health"]["bad_input"] == {}
    assert "compat" not in Path(got["health"]["sdk"]).parts
