"""The shared official-API check script (tests/sdk_scripts/official_api_check.py) passes against
xrtk's compat module: through ``xrtk sdk-run`` in a subprocess (the official demo's payloads from
../shared) and in this process (generated payloads), with a loopback headset streaming the values
and checking that device_control_json / send_bytes_to_device reached it byte for byte."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from sdk_scripts import scenario

from xrtk.devices.xrobotoolkit.framing import CMD_BYTES_TO_DEVICE, CMD_CONTROL_JSON

SCRIPT = Path(__file__).resolve().parent / "sdk_scripts" / "official_api_check.py"
FIXTURES = Path(__file__).resolve().parents[1].parent / "shared" / "fixtures" / "xrobotoolkit"
CLI = "import sys; from xrtk.cli import main; sys.exit(main())"


def compat_env(tmp_path: Path) -> dict[str, str]:
    """Loopback, an ephemeral port written to a file, no discovery."""
    return {
        "XRTK_SDK_BIND": "127.0.0.1",
        "XRTK_SDK_PORT": "0",
        "XRTK_SDK_DISCOVERY": "0",
        "XRTK_SDK_PORT_FILE": str(tmp_path / "port"),
    }


def wait_port(port_file: Path, alive, timeout: float = 60.0) -> int:
    """The port the compat server wrote once it listens (``alive()`` False: the script died first)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if port_file.exists():
            return int(port_file.read_text())
        assert alive(), "the script ended before its server listened"
        time.sleep(0.01)
    raise AssertionError(f"no port file {port_file} within {timeout} s")


def check_headset_got_the_sends(headset: scenario.StreamingHeadset) -> None:
    exp = scenario.expected()
    assert headset.wait_for(CMD_CONTROL_JSON, exp["control_json"].encode()) is not None
    assert headset.wait_for(CMD_BYTES_TO_DEVICE, scenario.BLOB) is not None
    # the invalid JSON the script also tries never goes out
    assert all(b"not json" not in fr.payload for fr in headset.frames(CMD_CONTROL_JSON))


def assert_all_passed(result: dict) -> None:
    bad = {k: result["checks"][k] for k in result["failed"]}
    assert result["ok"], json.dumps(bad)[:3000]
    assert result["functions_called"] == 38
    assert len(result["checks"]) == 34 + 3  # every getter, both senders and the invalid JSON


@pytest.mark.shared("fixtures/xrobotoolkit/sample_unitydemo_hand.json")
def test_official_script_passes_through_sdk_run(tmp_path):
    exp_file = scenario.write_expected(tmp_path / "expected.json", FIXTURES)
    out = tmp_path / "result.json"
    env = {**os.environ, **compat_env(tmp_path)}
    cmd = [
        sys.executable,
        "-c",
        CLI,
        "sdk-run",
        str(SCRIPT),
        str(exp_file),
        "--timeout",
        "60",
        "--out",
        str(out),
    ]
    # cwd: not the checkout, whose stale xrtk.egg-info (if any) would shadow the installed entry points
    proc = subprocess.Popen(
        cmd, env=env, cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )
    try:
        port = wait_port(tmp_path / "port", lambda: proc.poll() is None)
        with scenario.StreamingHeadset(port, scenario.messages(FIXTURES)) as headset:
            stdout, stderr = proc.communicate(timeout=120)
            check_headset_got_the_sends(headset)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 0, stderr[-3000:]
    result = json.loads(out.read_text())
    assert_all_passed(result)
    assert json.loads(stdout.strip().splitlines()[-1]) == result  # the last stdout line is the result
    assert Path(result["module"]).parts[-2:] == ("compat", "xrobotoolkit_sdk.py")  # not the official wheel


def run_in_process(tmp_path: Path, exp_file: Path, timeout: str, payloads: list[bytes]) -> tuple[int, dict]:
    """The script run by ``run_script`` in a thread while a headset streams ``payloads``: (exit code, result)."""
    from xrtk.compat.commands import run_script

    out = tmp_path / "result.json"
    rc: list[int] = []
    argv = [str(exp_file), "--timeout", timeout, "--out", str(out)]
    runner = threading.Thread(target=lambda: rc.append(run_script(SCRIPT, argv)), daemon=True)
    runner.start()
    try:
        port = wait_port(tmp_path / "port", runner.is_alive)
        with scenario.StreamingHeadset(port, payloads) as headset:
            runner.join(timeout=120)
            assert not runner.is_alive(), "the script did not finish"
            if rc == [0]:
                check_headset_got_the_sends(headset)
    finally:
        runner.join(timeout=120)
    assert len(rc) == 1
    return rc[0], json.loads(out.read_text())


def test_official_script_passes_in_process(tmp_path, monkeypatch):
    for k, v in compat_env(tmp_path).items():
        monkeypatch.setenv(k, v)
    exp_file = scenario.write_expected(tmp_path / "expected.json")
    rc, result = run_in_process(tmp_path, exp_file, "60", scenario.messages())
    assert rc == 0
    assert_all_passed(result)


def test_script_fails_when_a_value_differs(tmp_path, monkeypatch):
    """The check can fail: changed expected values (the X button, a body stamp) are reported, exit code 1."""
    for k, v in compat_env(tmp_path).items():
        monkeypatch.setenv(k, v)
    exp = scenario.expected()
    exp["functions"]["get_X_button"] = not exp["functions"]["get_X_button"]
    exp["functions"]["get_body_joints_timestamp"][3] += 1
    exp_file = tmp_path / "expected.json"
    exp_file.write_text(json.dumps(exp))
    rc, result = run_in_process(tmp_path, exp_file, "2", scenario.messages())
    assert rc == 1
    assert result["failed"] == ["get_X_button", "get_body_joints_timestamp"]
    assert result["checks"]["get_X_button"]["problem"] == "wrong value"
