"""A served robot behind TLS and user/password authentication (certificates made by openssl here)."""

from __future__ import annotations

import shutil
import subprocess

import pytest
from remote_helpers import RATE_HZ, served, step_toward, wait_until

from xrtk.errors import DeviceError
from xrtk.pipeline import build_pipeline, load_pipeline

pytestmark = pytest.mark.skipif(shutil.which("openssl") is None, reason="needs the openssl command")


def _certificates(d):
    """A lab CA and the robot PC's certificate for 127.0.0.1 (the commands docs/remote.md shows)."""

    def run(*args):
        subprocess.run(["openssl", *args], cwd=d, check=True, capture_output=True, timeout=60)

    run(
        "req",
        "-x509",
        "-newkey",
        "rsa:2048",
        "-nodes",
        "-keyout",
        "ca.key",
        "-out",
        "ca.pem",
        "-days",
        "2",
        "-subj",
        "/CN=xrtk test CA",
    )
    run(
        "req",
        "-newkey",
        "rsa:2048",
        "-nodes",
        "-keyout",
        "robot.key",
        "-out",
        "robot.csr",
        "-subj",
        "/CN=robot-pc",
    )
    (d / "robot.ext").write_text("subjectAltName=DNS:localhost,IP:127.0.0.1\n")
    run(
        "x509",
        "-req",
        "-in",
        "robot.csr",
        "-CA",
        "ca.pem",
        "-CAkey",
        "ca.key",
        "-CAcreateserial",
        "-out",
        "robot.pem",
        "-days",
        "2",
        "-extfile",
        "robot.ext",
    )
    (d / "users.txt").write_text("operator:correct horse\n")
    (d / "operator.cred").write_text("operator:correct horse\n")
    (d / "wrong.cred").write_text("operator:battery staple\n")


def _operator(d, ep: str, cred: str | None):
    auth = f", credentials_file: {d / cred}" if cred else ""
    text = (
        f"rate_hz: {RATE_HZ}\nxr: {{type: synthetic}}\nrobot: {{type: remote, key: arm, connect_timeout_s: 3}}\n"
        f"zenoh: {{connect: [{ep}], tls: {{root_ca: {d / 'ca.pem'}}}{auth}}}\n"
    )
    return build_pipeline(load_pipeline(text=text, source=str(d / "op.yaml")))


def test_an_operator_with_the_ca_and_a_password_drives_and_others_are_not_let_in(tmp_path):
    _certificates(tmp_path)
    zenoh = (
        f"{{listen: [tls/127.0.0.1:0], tls: {{root_ca: {tmp_path / 'ca.pem'}, cert: {tmp_path / 'robot.pem'}, "
        f"key: {tmp_path / 'robot.key'}}}, users_file: {tmp_path / 'users.txt'}}}"
    )
    with served(tmp_path, zenoh=zenoh) as server:
        (ep,) = server.endpoints
        assert ep.startswith("tls/127.0.0.1:")
        for cred in (None, "wrong.cred"):
            with pytest.raises(DeviceError, match="nothing serves xrtk/arm"):
                _operator(tmp_path, ep, cred)
        robot = _operator(tmp_path, ep, "operator.cred").robot
        robot.connect()
        try:
            goal = robot.read().position + 0.01

            wait_until(lambda: step_toward(robot, goal), what="the robot at the goal over TLS")
        finally:
            robot.close()
