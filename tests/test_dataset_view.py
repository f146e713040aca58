"""``xrtk dataset view``: reading an episode, the playback clock, video frames, the robot model; no browser.

The page itself is checked in a real browser by tests/test_dataset_view_browser.py.
"""

from __future__ import annotations

import json
import select
import signal
import subprocess
import sys
import urllib.request
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))

from dataset_helpers import WAIT_S, decoded_frames, record_until
from test_console_token import address  # noqa: F401 - the fixture: a veth address in this namespace

RECORD_FRAMES = 20  # frames of the last episode before the recording stops


def record_robot_dataset(root: Path, episodes: int = 2, episode_s: float = 0.8) -> None:
    """Record ``episodes`` episodes of ``episode_s`` (the last one: RECORD_FRAMES frames) with the shipped
    ``record`` pipeline (the simulated dual UR5e driven by the arm IK, its head camera): a dataset whose
    robot is a shipped model. Stops on the recorder's progress."""
    from xrtk.loop import ControlLoop
    from xrtk.pipeline import build_pipeline, load_pipeline

    spec = load_pipeline(
        "record",
        [
            f"recorder.root={root}",
            f"recorder.episode_s={episode_s}",
            "recorder.keyboard=false",
            "recorder.progress=false",
        ],
    )

    def on_tick(loop) -> None:
        rec = loop.p.recorder
        if rec.episodes_begun >= episodes and rec.episode_frames >= RECORD_FRAMES:
            loop.stop("enough recorded")

    summary = ControlLoop(build_pipeline(spec), on_tick=on_tick).run(WAIT_S, install_signals=False)
    assert summary["stop_reason"] == "enough recorded", summary["stop_reason"]


@pytest.fixture(scope="module")
def datasets(tmp_path_factory):
    """The same recording as v3.0 and as its v2.1 export."""
    from xrtk.plugins.lerobot.export import export_v21

    base = tmp_path_factory.mktemp("view")
    record_robot_dataset(base / "v30")
    export_v21(base / "v30", base / "v21")
    return {"v3.0": base / "v30", "v2.1": base / "v21"}


@pytest.fixture(scope="module")
def fake_arm_dataset(tmp_path_factory):
    """A dataset of the tests' stand-in arm (joint_0 ...): no shipped robot model."""
    root = tmp_path_factory.mktemp("fake") / "ds"
    record_until(root, episodes=1, frames=5, episode_s=0, cameras=1)
    return root


@pytest.fixture(params=["v3.0", "v2.1"])
def dataset(request, datasets):
    from xrtk.plugins.lerobot.check import Dataset

    ds = Dataset(datasets[request.param])
    assert ds.version == request.param
    return ds


def test_an_episode_is_read_with_its_videos_and_plots(dataset):
    from xrtk.plugins.console.viewer_data import load_episode

    ep = load_episode(dataset, 1)
    assert ep.index == 1 and ep.length == dataset.episodes[1].length >= RECORD_FRAMES
    assert ep.state.shape == ep.action.shape == (ep.length, 16)
    assert ep.names[0] == "left_shoulder_pan_joint" and "right_gripper" in ep.names
    assert ep.task == "move both grippers through the workspace"
    assert [v.name for v in ep.videos] == ["head"] and ep.videos[0].path.is_file()
    assert ep.duration_s == pytest.approx(ep.length / 50)
    plots = {p.title: p for p in ep.plots()}
    assert list(plots)[:2] == ["observation.state", "action"]
    xr = plots["XR controllers, position (m, headset frame)"]
    assert xr.names == ("left.x", "left.y", "left.z", "right.x", "right.y", "right.z")
    assert (
        xr.values.shape == (ep.length, 6) and np.isfinite(xr.values).all()
    )  # the synthetic operator is tracked
    assert np.ptp(xr.values, axis=0).max() > 0.001  # and moves
    assert plots["XR grip and trigger"].names == ("left.grip", "left.trigger", "right.grip", "right.trigger")
    assert (plots["XR frame age at the tick (ms)"].values >= 0).all()
    assert np.array_equal(plots["action"].values, ep.action)


def test_without_xr_or_action_the_plots_are_what_was_recorded():
    from xrtk.plugins.console.viewer_data import Episode

    ep = Episode(0, 4, 50, "", ("a", "b"), np.zeros((4, 2)), None)
    assert [p.title for p in ep.plots()] == ["observation.state"]
    ep.xr = {"xr.time": np.array([[0, 2500], [0, -1], [0, 3000], [0, 1000]])}
    age = ep.plots()[-1]
    assert age.title == "XR frame age at the tick (ms)"
    assert np.isnan(age.values[1, 0]) and age.values[[0, 2, 3], 0].tolist() == [2.5, 3.0, 1.0]


def test_a_long_episode_is_plotted_from_evenly_spaced_frames():
    from xrtk.plugins.console.viewer_data import Plot, plot_points

    short = Plot("x", ("a",), np.arange(10.0)[:, None])
    t, v = plot_points(short, 50)
    assert t.tolist() == pytest.approx([k / 50 for k in range(10)]) and v[:, 0].tolist() == list(range(10))
    long = Plot("x", ("a", "b"), np.stack([np.arange(30_000.0), np.full(30_000, np.inf)], 1))  # 10 min
    t, v = plot_points(long, 50, limit=2000)
    assert len(t) == len(v) == 2000 and v.dtype == np.float32
    assert t[1] == pytest.approx(15 / 50) and v[1, 0] == 15 and np.isnan(v[:, 1]).all()


def test_feature_names_as_lerobot_and_other_writers_spell_them():
    from xrtk.plugins.console.viewer_data import feature_names

    assert feature_names({"names": ["a", "b"]}, 2, "state") == ("a", "b")
    assert feature_names({"names": {"motors": ["a", "b"]}}, 2, "state") == ("a", "b")
    assert feature_names({"names": None}, 2, "state") == ("state_0", "state_1")
    assert feature_names({"names": ["a"]}, 2, "state") == ("state_0", "state_1")  # not one per element


def test_absent_xr_sections_are_gaps_in_the_plots(datasets):
    from xrtk.plugins.console.viewer_data import load_episode
    from xrtk.plugins.lerobot.check import Dataset

    ep = load_episode(Dataset(datasets["v3.0"]), 0)
    ep.xr["xr.status"] = ep.xr["xr.status"].copy()
    ep.xr["xr.status"][:5, 1] = 0  # the left controller lost for 5 frames
    xr = next(p for p in ep.plots() if p.title.startswith("XR controllers"))
    assert np.isnan(xr.values[:5, :3]).all() and np.isfinite(xr.values[5:, :3]).all()
    assert np.isfinite(xr.values[:, 3:]).all()


def test_an_episode_out_of_range_is_a_one_line_error(datasets):
    from xrtk.errors import XrtkError
    from xrtk.plugins.console.viewer_data import load_episode
    from xrtk.plugins.lerobot.check import Dataset

    ds = Dataset(datasets["v2.1"])
    for k in (2, -1):
        with pytest.raises(XrtkError) as e:
            load_episode(ds, k)
        assert str(e.value) == f"{ds.root} has episodes 0..1; no episode {k}"


def test_frame_at_maps_time_to_the_frame_on_the_grid():
    from xrtk.plugins.console.viewer_data import Episode

    ep = Episode(0, 10, 50, "", ("a",), np.zeros((10, 1)), None)
    assert [ep.frame_at(t) for t in (-1.0, 0.0, 0.0199, 0.02, 0.1, 0.18, 0.5)] == [0, 0, 0, 1, 5, 9, 9]
    assert ep.frame_at(3 / 50) == 3  # a slider value of k / fps is frame k (float rounding)


def test_a_mobile_base_is_driven_along_its_recorded_velocities():
    from xrtk.plugins.console.viewer_data import Episode

    names = ("arm", "base_vx", "base_vy", "base_wz")
    fixed = Episode(0, 3, 50, "", ("arm",), np.zeros((3, 1)), None)
    assert fixed.base_path() is None
    straight = Episode(0, 51, 50, "", names, np.tile([0.0, 1.0, 0.0, 0.0], (51, 1)), None)
    assert np.allclose(straight.base_path()[[0, 25, 50]], [[0, 0, 0], [0.5, 0, 0], [1.0, 0, 0]])
    # a quarter turn at 1 m/s and pi/2 rad/s in 1 s: a quarter circle of radius 2/pi
    turn = Episode(0, 51, 50, "", names, np.tile([0.0, 1.0, 0.0, np.pi / 2], (51, 1)), None)
    end = turn.base_path()[50]
    assert np.allclose(end, [2 / np.pi, 2 / np.pi, np.pi / 2], atol=1e-4)  # the chords of 50 steps


def test_playback_plays_pauses_seeks_and_stops_at_the_end():
    from xrtk.plugins.console.viewer_data import Playback

    pb = Playback(2.0)
    assert not pb.playing and pb.time(100.0) == 0.0
    pb.play(100.0)
    assert pb.time(100.5) == pytest.approx(0.5)
    pb.pause(101.0)
    assert not pb.playing and pb.time(150.0) == pytest.approx(1.0)
    pb.seek(0.25, 150.0)
    assert pb.time(151.0) == pytest.approx(0.25)  # paused: scrubbing only moves the time
    pb.play(151.0)
    pb.seek(1.5, 151.2)  # scrubbing while playing: plays on from there
    assert pb.time(151.4) == pytest.approx(1.7)
    assert pb.time(160.0) == 2.0 and not pb.playing  # the end: stops there
    pb.play(161.0)  # play at the end starts over
    assert pb.time(161.5) == pytest.approx(0.5)
    pb.set_speed(2.0, 161.5)
    assert pb.time(162.0) == pytest.approx(1.5)
    pb.seek(-3.0, 162.0)
    assert pb.time(162.0) == 0.0
    pb.seek(99.0, 162.0)
    assert pb.time(162.0) == 2.0


def test_playback_loops():
    from xrtk.plugins.console.viewer_data import Playback

    pb = Playback(2.0, loop=True)
    pb.play(0.0)
    assert pb.time(5.0) == pytest.approx(1.0) and pb.playing


def test_video_frames_by_seek_equal_the_sequential_decode(dataset):
    from xrtk.plugins.console.viewer_data import VideoReader, load_episode

    ep = load_episode(dataset, 1)
    ref = ep.videos[0]
    frames = decoded_frames(ref.path, ref.t_from, ref.t_from + ep.length / ep.fps, ep.fps)
    assert len(frames) == ep.length
    assert any(not np.array_equal(f, frames[0]) for f in frames)  # the video moves
    reader = VideoReader(ref, ep.fps)
    try:
        order = [0, 1, 2, 10, 9, ep.length - 1, 3, 4, 4, ep.length - 2, 0, ep.length // 2 + 1]
        for k in order:
            assert np.array_equal(reader.frame(k), frames[k]), k
        assert np.array_equal(reader.frame(ep.length + 5), frames[-1])  # past the end: the last frame
        assert np.array_equal(reader.frame(5), frames[5])
    finally:
        reader.close()


def test_joint_match_by_name_keeps_the_rest_of_the_model_at_home():
    from xrtk.plugins.console.viewer_data import JointMatch

    m = JointMatch(("b", "x", "a"), ("a", "b", "c"), np.array([1.0, 2.0, 3.0]))
    assert m.matched == 2 and m.missing == ("c",)
    assert m.vector(np.array([20.0, 99.0, 10.0])).tolist() == [10.0, 20.0, 3.0]
    assert m.vector(np.array([np.nan, 0.0, 10.0])).tolist() == [10.0, 2.0, 3.0]  # NaN: stays at rest


def test_the_robot_model_comes_from_the_dataset_or_the_options(datasets, fake_arm_dataset):
    from xrtk.errors import XrtkError
    from xrtk.plugins.console.viewer import robot_model
    from xrtk.plugins.lerobot.check import Dataset

    ds = Dataset(datasets["v2.1"])
    desc = robot_model(ds)
    assert desc.name == "dual_ur5e" and desc.urdf and Path(desc.urdf).is_file()
    assert robot_model(ds, robot="mobile_dual_arm").name == "mobile_dual_arm"
    assert robot_model(ds, pipeline="default").name == "dual_ur5e"
    with pytest.raises(XrtkError, match=r"--robot 'nope' is not a shipped robot model \(dual_ur5e, "):
        robot_model(ds, robot="nope")
    fake = fake_arm_dataset
    with pytest.raises(XrtkError) as e:
        robot_model(Dataset(fake))
    msg = str(e.value)
    assert "its robot 'fake_arm' is not a shipped robot model" in msg and "--robot SCENE or --pipeline" in msg
    assert "\n" not in msg


def test_the_viewer_draws_the_frame_at_the_slider(datasets):
    """The viewer on a real viser server, drawn by hand (no drawing thread, no browser)."""
    import viser

    from xrtk.plugins.console.viewer import DatasetViewer, robot_model
    from xrtk.plugins.lerobot.check import Dataset

    ds = Dataset(datasets["v3.0"])
    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    try:
        v = DatasetViewer(ds, robot_model(ds), server, episode=1)
        assert v.draw_once() == 0 and v.shown_frame == 0
        img0 = v.images["head"].image.copy()
        assert img0.shape == (240, 424, 3) and img0.std() > 5  # a picture, not the blank placeholder
        links0 = [h.position.copy() for h in v.robot.links]
        assert "frame **0** / " in v.status.content
        last = v.episode.length - 1
        v.playback.seek(last / ds.fps, 0.0)
        assert v.draw_once() == last and f"frame **{last}** / {last}" in v.status.content
        assert float(np.abs(v.images["head"].image.astype(int) - img0).mean()) > 0
        assert max(float(np.abs(h.position - p).max()) for h, p in zip(v.robot.links, links0)) > 1e-4
        assert v.draw_once() == last and v.draws == 2  # the same frame is not drawn again
        # the operator: the recorded head and controllers, through the recorded frame mapping
        meta = json.loads((ds.root / "meta/xrtk.json").read_text())["frame_mapping"]
        assert np.array_equal(v.mapping.rotation, meta["rotation"])
        for name in ("head", "left", "right"):
            p = v.episode.xr[f"xr.{name}.pose"][last].astype(float)
            assert v.operator[name].visible
            assert np.allclose(v.operator[name].position, np.array(meta["rotation"]) @ p[:3], atol=1e-6)
        assert v.base is None  # the dual UR5e stands still
        v.base = np.tile([0.5, -0.25, np.pi / 2], (v.episode.length, 1))  # as a mobile base's path would
        v.playback.seek(0.0, 0.0)
        v.draw_once()
        for r in (v.robot, v.ghost):
            assert np.allclose(r.root.position, [0.5, -0.25, 0.0])
            assert np.allclose(r.root.wxyz, [np.cos(np.pi / 4), 0, 0, np.sin(np.pi / 4)])
        v.pick.value = next(o for o in v.pick.options if o.startswith("0: "))  # the episode picker
        assert v.episode.index == 0 and v.draw_once() == 0
        v._on_play(None)  # the Play button
        assert v.playback.playing
        v.draw_once()
        assert v.play.label == "Pause"
        v._on_play(None)
        assert not v.playback.playing
        v.draw_once()
        assert v.play.label == "Play"
        v.show_ghost.value = False
        assert not v.ghost.visible
        v.stop()
    finally:
        server.stop()


def test_beyond_loopback_the_viewer_needs_its_token(datasets):
    import http.client
    from urllib.parse import urlsplit

    from xrtk.plugins.console.viewer import ViewerOptions, robot_model, serve, token_for
    from xrtk.plugins.lerobot.check import Dataset

    assert token_for("127.0.0.1") == token_for("::1") == token_for("localhost") == ""
    assert len(token_for("0.0.0.0")) >= 24 and token_for("0.0.0.0") != token_for("0.0.0.0")
    assert token_for("192.0.2.7") and token_for("127.0.0.1", "given") == "given"
    ds = Dataset(datasets["v3.0"])
    v = serve(ds, robot_model(ds), ViewerOptions(port=0, token="s3cret-token"))  # the gate, on loopback
    try:
        u = urlsplit(v.url)
        assert u.query == "token=s3cret-token" and u.hostname == "127.0.0.1"

        def get(path: str, cookie: str = "") -> http.client.HTTPResponse:
            c = http.client.HTTPConnection(u.hostname, u.port, timeout=WAIT_S)
            c.request("GET", path, headers={"Cookie": cookie} if cookie else {})
            r = c.getresponse()
            r.body = r.read()
            c.close()
            return r

        assert get("/").status == 403 and get("/?token=wrong").status == 403
        r = get("/?token=s3cret-token")
        assert r.status == 303 and r.getheader("Location") == "/"
        cookie = r.getheader("Set-Cookie").split(";")[0]
        page = get("/", cookie)
        assert page.status == 200 and b"<html" in page.body.lower()
        assert v.gate.refused == 2
    finally:
        v.close()


def test_a_port_in_use_behind_the_gate_is_a_one_line_error(datasets):
    import socket

    from xrtk.errors import XrtkError
    from xrtk.plugins.console.viewer import ViewerOptions, robot_model, serve
    from xrtk.plugins.lerobot.check import Dataset

    ds = Dataset(datasets["v3.0"])
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        with pytest.raises(XrtkError, match=rf"^cannot serve the viewer on 127.0.0.1:{port}: "):
            serve(ds, robot_model(ds), ViewerOptions(port=port, token="t"))


def _viewer_process(*args: str) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "xrtk.cli", "dataset", "view", *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def _line(stream, timeout: float = WAIT_S) -> str:
    """One line of a child's output, waiting at most ``timeout`` (empty at EOF)."""
    ready, _, _ = select.select([stream], [], [], timeout)
    assert ready, f"no output within {timeout} s"
    return stream.readline()


def test_xrtk_dataset_view_serves_until_ctrl_c(datasets):
    with _viewer_process(str(datasets["v2.1"]), "--port", "0", "--episode", "1") as p:
        try:
            line = ""
            while not line.startswith("viewer: "):
                line = _line(p.stdout)
                assert line, p.stderr.read()
            url = line.split(" ", 1)[1].strip()
            assert url.startswith("http://127.0.0.1:") and url.endswith("/")
            with urllib.request.urlopen(url, timeout=WAIT_S) as r:
                assert r.status == 200 and b"<html" in r.read().lower()
            p.send_signal(signal.SIGINT)
            assert p.wait(timeout=WAIT_S) == 0
        finally:
            if p.poll() is None:
                p.kill()


def test_bound_beyond_loopback_the_command_prints_the_token_and_refuses_without_it(datasets, address):  # noqa: F811
    """``--bind`` a veth address of the test's own namespace (the console's fixture, tests/test_console_token.py)."""
    import http.client
    from urllib.parse import urlsplit

    with _viewer_process(str(datasets["v3.0"]), "--bind", address, "--port", "0") as p:
        try:
            line = ""
            while not line.startswith("viewer: "):
                line = _line(p.stdout)
                assert line, p.stderr.read()
            u = urlsplit(line.split(" ", 1)[1].strip())
            assert u.hostname == address and u.query.startswith("token=") and len(u.query) >= 30

            def status(target: str) -> int:
                c = http.client.HTTPConnection(address, u.port, timeout=WAIT_S)
                c.request("GET", target)
                code = c.getresponse().status
                c.close()
                return code

            assert status("/") == 403 and status("/?token=nope") == 403
            assert status(f"/?{u.query}") == 303
            p.send_signal(signal.SIGTERM)
            assert p.wait(timeout=WAIT_S) == 0
        finally:
            if p.poll() is None:
                p.kill()


@pytest.mark.parametrize(
    ("args", "error"),
    [
        (["{tmp}/nothing"], "xrtk: error: no dataset at {tmp}/nothing (folder does not exist)"),
        (["{v21}", "--episode", "7"], "xrtk: error: {v21} has episodes 0..1; no episode 7"),
        (["{v21}", "--robot", "r2d2"], "xrtk: error: {v21}: --robot 'r2d2' is not a shipped robot model"),
        (["{v21}", "--port", "70000"], "xrtk: error: --port 70000: not a port (0..65535; 0 = any free port)"),
        (
            ["{fake}", "--robot", "dual_ur5e"],
            (
                "xrtk: error: {fake}: the dataset's joints (joint_0, joint_1, joint_2, joint_3, ...) name none of "
                "the joints of robot 'dual_ur5e'; name its model with --robot or --pipeline"
            ),
        ),
        (["{fake}"], "xrtk: error: {fake}: its robot 'fake_arm' is not a shipped robot model"),
    ],
)
def test_bad_input_is_a_one_line_error(datasets, fake_arm_dataset, tmp_path, args, error):
    fill = {"tmp": str(tmp_path), "v21": str(datasets["v2.1"]), "fake": str(fake_arm_dataset)}
    args = [a.format(**fill) for a in args]
    with _viewer_process(*args, *([] if "--port" in args else ["--port", "0"])) as p:
        out, err = p.communicate(timeout=WAIT_S)
    assert p.returncode == 2
    assert "viewer:" not in out
    assert len(err.strip().splitlines()) == 1 and err.startswith(error.format(**fill)), err


def test_the_command_is_listed():
    out = subprocess.run(
        [sys.executable, "-m", "xrtk.cli", "dataset", "view", "--help"],
        capture_output=True,
        text=True,
        timeout=WAIT_S,
        check=True,
    ).stdout
    for option in ("--episode", "--port", "--bind", "--robot", "--pipeline"):
        assert option in out
