"""``xrtk run --console`` / a pipeline's ``console:`` section: the URL line and the summary's section."""

from __future__ import annotations

import json
import subprocess
import sys

PIPELINE = (
    "name: console-cli\nrate_hz: 60\nxr: {type: synthetic}\nrobot: {type: kinematic, scene: dual_ur5e}\n"
    "control: []\n"
)


def _run(tmp_path, *args, text=PIPELINE):
    path = tmp_path / "p.yaml"
    path.write_text(text)
    out = tmp_path / "summary.json"
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "xrtk.cli",
            "run",
            str(path),
            "--duration",
            "1",
            "--json-summary",
            str(out),
            *args,
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    return proc, (json.loads(out.read_text()) if out.exists() else None)


def test_the_console_flag_prints_its_url_and_the_summary_has_its_section(tmp_path):
    proc, summary = _run(tmp_path, "--console", "--console-port", "0")
    assert proc.returncode == 0, proc.stderr
    line = next(ln for ln in proc.stdout.splitlines() if ln.startswith("console: "))
    assert line.startswith("console: http://127.0.0.1:") and "token" not in line
    assert summary["console"]["url"] == line.removeprefix("console: ")
    assert summary["console"]["actions"]["estop"] == 0
    assert "  console: " in proc.stdout  # the summary's line


def test_the_pipeline_section_starts_it_too_and_without_either_there_is_none(tmp_path):
    proc, summary = _run(tmp_path, text=PIPELINE + "console: {enabled: true, port: 0}\n")
    assert proc.returncode == 0, proc.stderr
    assert "console: http://127.0.0.1:" in proc.stdout and "console" in summary
    proc, summary = _run(tmp_path)
    assert proc.returncode == 0 and "console" not in summary and "console: http" not in proc.stdout


def test_a_bad_port_is_one_line_error(tmp_path):
    proc, _ = _run(tmp_path, "--console-port", "70000")
    assert proc.returncode == 2 and "expected a port number 0..65535" in proc.stderr
    proc, _ = _run(tmp_path, text=PIPELINE + "console: {bind: 192.0.2.1, rate_hz: 0}\n")
    assert proc.returncode == 2 and "console.rate_hz" in proc.stderr
