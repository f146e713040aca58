"""The webxr page in headless chromium with an emulated Quest 3 (IWER): what xrtk decodes from it.

One browser for the module; the source binds 127.0.0.1 port 0 with ``tls: false`` (localhost is a
secure context). Each test scripts the emulated headset through IWER and waits for the frame that
carries the scripted state (on the source's frame signal, bounded), never on a sleep.
"""

from __future__ import annotations

import math
import time
from pathlib import Path

import numpy as np
import pytest
from browser import chromium  # noqa: F401 - the module-scoped browser fixture
from webxr_browser import frame_where, open_xr_page, pose_matrix, webxr_config  # noqa: F401

from xrtk.buttons import Button
from xrtk.devices.webxr.source import WebXRSettings, WebXRSource
from xrtk.operator import GateSettings, OperatorGate
from xrtk.types import Pose

WAIT_S = 30.0  # SwiftShader on a loaded machine: a bound, not a measurement
SCREENSHOT = Path(__file__).resolve().parents[1] / "docs" / "img" / "webxr.png"
HEAD_AT = (0.0, 1.6, 0.0)  # where the emulated headset stands when the session starts ('local' origin)


@pytest.fixture
def source(webxr_config):  # noqa: F811
    src = WebXRSource(WebXRSettings(bind="127.0.0.1", port=0, tls=False, qr_code=False))
    src.connect()
    src.server.describe(robot="dual_ur5e (MuJoCo)", pipeline="webxr")
    yield src
    src.close()


def in_local(m: np.ndarray) -> Pose:
    """A pose IWER holds in its global space, in the session's 'local' space (origin: HEAD_AT)."""
    local = pose_matrix(HEAD_AT, (0, 0, 0, 1))
    return Pose.from_matrix(np.linalg.inv(local) @ m)


def quat_close(a, b, tol=1e-3) -> bool:
    return abs(abs(float(np.dot(a, b))) - 1.0) < tol


def axis_angle_q(axis, deg):
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    h = math.radians(deg) / 2
    return (*(a * math.sin(h)), math.cos(h))


def test_controllers_head_and_buttons_reach_xrtk(chromium, source):  # noqa: F811
    page = open_xr_page(chromium, source.url)
    st = page.state()
    assert st["token"] == "accepted" and st["robot"] == "dual_ur5e (MuJoCo)" and st["pipeline"] == "webxr"
    assert page.text_of("#robot") == "dual_ur5e (MuJoCo)"
    page.screenshot(SCREENSHOT)
    assert page.external == []  # the page fetches nothing from elsewhere
    page.set_headset(HEAD_AT)

    q_left = axis_angle_q((1, 1, 0), 30)
    page.set_controller(
        "left",
        (-0.2, 1.3, -0.4),
        q_left,
        buttons={"trigger": 0.6, "squeeze": 1.0, "x-button": 1},
        thumbstick=(0.3, -0.5),
    )
    page.set_controller("right", (0.25, 1.1, -0.35), (0, 0, 0, 1), buttons={"b-button": 1})
    page.enter_vr()  # after placing the controllers: a jump of 40 cm in one frame is implausible (speed)
    f = frame_where(
        source, lambda f: f.left is not None and abs(f.left.trigger - 0.6) < 1e-6 and f.right is not None
        and f.right.secondary, "the scripted controllers",
    )  # fmt: skip
    want = in_local(pose_matrix((-0.2, 1.3, -0.4), q_left) @ page.grip_offset("left"))
    np.testing.assert_allclose(f.left.pose.position, want.position, atol=1e-3)
    assert quat_close(f.left.pose.quaternion, want.quaternion)
    assert f.left.grip == pytest.approx(1.0) and f.left.primary and not f.left.secondary
    np.testing.assert_allclose(f.left.axis, (0.3, 0.5), atol=1e-6)  # +y forward, as the app sends it
    want_r = in_local(pose_matrix((0.25, 1.1, -0.35), (0, 0, 0, 1)) @ page.grip_offset("right"))
    np.testing.assert_allclose(f.right.pose.position, want_r.position, atol=1e-3)
    np.testing.assert_allclose(f.head.pose.position, (0, 0, 0), atol=1e-3)  # the head at the 'local' origin

    # the head moves: 10 cm right, 5 cm down, turned 20 degrees left
    q_head = axis_angle_q((0, 1, 0), 20)
    page.set_headset((0.1, 1.55, 0.0), q_head)
    f = frame_where(source, lambda f: f.head is not None and f.head.pose.position[0] > 0.05, "the moved head")
    np.testing.assert_allclose(f.head.pose.position, (0.1, -0.05, 0.0), atol=1e-3)
    assert quat_close(f.head.pose.quaternion, q_head)

    # button edges through the operator gate, as the loop sees them
    gate = OperatorGate(GateSettings(max_xr_age_s=60.0))
    assert {Button("left", "primary"), Button("right", "secondary")} <= gate.step(f).pressed
    page.set_controller("left", buttons={"x-button": 0})
    f = frame_where(source, lambda f: not f.left.primary, "X released")
    assert Button("left", "primary") in gate.step(f).released
    page.set_controller("left", buttons={"x-button": 1, "thumbstick": 1})
    f = frame_where(source, lambda f: f.left.primary and f.left.axis_click, "X and the stick pressed")
    assert {Button("left", "primary"), Button("left", "axis_click")} <= gate.step(f).pressed

    h = source.health()
    row = h["headsets"][0]
    assert h["selected"] == row["serial"] == st["page"] and row["driving"] and row["profile"] == "quest3"
    assert h["device"]["model"] == "Meta Quest 3" and row["session"] == "immersive-vr"
    assert h["bad_input"] == {} and h["implausible"] == {}

    # a second page (its own tab) is listed but does not drive
    other = open_xr_page(chromium, source.url)
    other.wait_for("() => window.xrtk.state.status.driven && !window.xrtk.state.driving")
    assert other.text_of("#driving") == "another page drives"
    other.close()

    # the driving page closes: no frames, the watchdog holds
    page.close()
    deadline = time.monotonic() + WAIT_S
    while source.latest() is not None:
        assert time.monotonic() < deadline, "the closed page's frames did not stop"
        source.wait_frame(f, 0.2)
    gate2 = OperatorGate(GateSettings())
    gate2.step(f)
    assert gate2.step(source.latest()).reason == "stale"


def test_hand_joints_reach_xrtk_as_26_openxr_joints(chromium, source):  # noqa: F811
    page = open_xr_page(chromium, source.url)
    page.set_headset(HEAD_AT)
    page.set_input_mode("hand")
    joints = np.zeros((25, 7))
    for j in range(25):  # joints fanned out in the hand's frame, each turned a little about its z
        joints[j, :3] = (0.004 * j - 0.05, 0.002 * (j % 5), -0.006 * j)
        joints[j, 3:] = axis_angle_q((0, 0, 1), 2.0 * j)
    radii = 0.004 + 0.0002 * np.arange(25)
    hand_p, hand_q = (-0.15, 1.25, -0.3), axis_angle_q((0, 1, 0), 15)
    page.set_hand("left", hand_p, hand_q, joints, radii)
    page.enter_vr()
    f = frame_where(
        source,
        lambda f: f.left_hand is not None and abs(f.left_hand.radii[1] - radii[0]) < 1e-6,
        "the left hand",
    )
    h = f.left_hand
    assert f.left is None and f.input_mode == 2 and h.active
    base = pose_matrix(hand_p, hand_q)
    for j in range(25):
        want = in_local(base @ pose_matrix(joints[j, :3], joints[j, 3:]))
        np.testing.assert_allclose(h.poses[1 + j, :3], want.position, atol=1e-3, err_msg=f"joint {j}")
        assert quat_close(h.poses[1 + j, 3:], want.quaternion), f"joint {j}"
    np.testing.assert_allclose(h.radii[1:], radii, atol=1e-6)
    np.testing.assert_allclose(h.poses[0, :3], (h.poses[11, :3] + h.poses[12, :3]) / 2, atol=1e-9)  # palm
    assert (h.flags == 15).all()
    assert source.health()["headsets"][0]["rates_hz"]["body"] is None  # a page never sends a body
    page.close()


def test_enter_ar_and_a_reload_keeps_the_drive(chromium, source):  # noqa: F811
    page = open_xr_page(chromium, source.url)
    assert page.page.locator("#enter-ar").is_visible()  # the emulated Quest 3 has passthrough
    page.set_headset(HEAD_AT)
    page.page.click("#enter-ar")
    page.wait_for("() => window.xrtk.state.session === 'immersive-ar' && window.xrtk.state.sent > 2")
    f = frame_where(source, lambda f: f.head is not None and f.left is not None, "tracking in AR")
    np.testing.assert_allclose(f.head.pose.position, (0, 0, 0), atol=1e-3)
    pid = page.state()["page"]
    assert source.health()["headsets"][0]["session"] == "immersive-ar" and source.health()["selected"] == pid
    # a reload is the same page (its id lives in the tab's sessionStorage): it drives again
    page.page.reload(wait_until="load")
    page.wait_for("() => window.xrtk.state.opened && window.xrtk.state.status && window.xrtk.state.driving")
    assert page.state()["page"] == pid
    page.enter_vr()
    f2 = frame_where(source, lambda g: g is not f and g.head is not None, "tracking after the reload", 60.0)
    assert source.health()["selected"] == pid and f2.head is not None
    # a duplicated tab (sessionStorage copied: the same page id) takes over; the old tab stops and says so
    dup = open_xr_page(chromium, source.url)
    dup.page.evaluate("(id) => sessionStorage.setItem('xrtk-page', id)", pid)
    dup.page.reload(wait_until="load")
    dup.wait_for("() => window.xrtk.state.opened && window.xrtk.state.driving")
    page.wait_for("() => window.xrtk.state.conn === 'replaced'")
    assert "opened again in another tab" in page.text_of("#message")
    dup.close()
    page.close()


def test_the_page_over_https_with_the_generated_certificate(chromium, webxr_config):  # noqa: F811
    src = WebXRSource(WebXRSettings(bind="127.0.0.1", port=0, tls=True, qr_code=False))
    src.connect()
    try:
        url = f"https://localhost:{src.port}/?token={src.server.token}"
        # the browser is told to take the self-signed certificate, as a user accepts it once
        page = open_xr_page(chromium, url, ignore_https_errors=True)
        assert page.page.evaluate("() => window.isSecureContext && location.protocol") == "https:"
        page.enter_vr()
        f = frame_where(src, lambda f: f.head is not None, "tracking over wss")
        assert f.source == "webxr" and src.health()["tls"] is True
        page.close()
    finally:
        src.close()
