"""The robot as its URDF visuals in a viser scene, seen in a real browser (tests/browser.py)."""

from __future__ import annotations

import browser
import numpy as np
import pytest
import viser
from browser import changed, foreground, open_page

from xrtk.plugins.console import robot3d
from xrtk.robots.models import get_scene

chromium = browser.chromium  # the fixture


@pytest.mark.parametrize("scene", ["dual_ur5e", "g1_upper_body", "allegro_hand", "shadow_hand"])
def test_every_shipped_scene_has_visuals_on_frames_of_its_model(scene):
    d = get_scene(scene).description
    visuals = robot3d.link_visuals(d.urdf)
    assert visuals and all(len(v.mesh.faces) for v in visuals)
    model = robot3d.KinematicModel.of(d)
    model.frame_ids(sorted({v.link for v in visuals}))  # every link is a frame of the model


def test_show_sends_only_a_new_finite_joint_vector():
    d = get_scene("dual_ur5e").description
    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    try:
        robot = robot3d.Robot3D(server, d)
        q = d.home_position()
        assert robot.show(q)
        assert not robot.show(q.copy())
        bad = q.copy()
        bad[0] = np.nan
        assert not robot.show(bad)
        assert robot.show(q + 0.1)
    finally:
        server.stop()


def test_the_browser_draws_the_robot_and_its_motion(chromium):
    d = get_scene("dual_ur5e").description
    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    try:
        robot = robot3d.Robot3D(server, d)
        robot3d.Robot3D.ghost(server, d).show(d.home_position())
        server.initial_camera.position = (2.2, -1.6, 1.6)
        server.initial_camera.look_at = (0.0, 0.0, 0.9)
        q = d.home_position()
        robot.show(q)
        page = open_page(chromium, f"http://127.0.0.1:{server.get_port()}/")
        before = page.wait_canvas(lambda img: foreground(img) > 20_000)
        robot.show(q + 0.5)
        page.wait_canvas(lambda img: changed(before, img) > 2_000)
        assert page.external == []
        page.close()
    finally:
        server.stop()
