"""One headset drives two robot pipelines: pipeline A (the synthetic operator, ``publish: {xr: arm}``)
and pipelines B1, B2 (``xr: {type: remote, key: arm}``) run their control loops at once in this
process, on loopback Zenoh (A listens on tcp/127.0.0.1 port 0, read back; B connect there; multicast
scouting off). The test waits (bounded) until both B loops drove their robot from fresh remote frames."""

from __future__ import annotations

import threading

import fakes
import pytest

from xrtk.devices import synthetic
from xrtk.errors import ConfigError
from xrtk.loop import ControlLoop
from xrtk.pipeline import build_pipeline, load_pipeline
from xrtk.plugins.remote import xr as rxr
from xrtk.plugins.remote.session import listening_endpoints, release_session, shared_session, zenoh_settings
from xrtk.registry import Registry

TIMEOUT_S = 30.0
OK_TICKS = 20


def _registry() -> Registry:
    reg = Registry()
    reg.register(synthetic, name="xrtk:synthetic", distribution="xrtk", version="test")
    reg.register(fakes, name="tests:fakes", distribution="tests", version="0")
    reg.register(rxr, name="xrtk:remote-xr", distribution="xrtk", version="test")
    return reg


def _run(loop: ControlLoop, errors: list) -> threading.Thread:
    def target():
        try:
            loop.run(None, install_signals=False)
        except BaseException as exc:  # noqa: BLE001 - reported by the test
            errors.append(exc)

    t = threading.Thread(target=target, daemon=True)
    t.start()
    return t


def test_one_published_headset_drives_two_robot_pipelines():
    reg = _registry()
    spec_a = load_pipeline(
        text=(
            "name: headset\nxr: {type: synthetic}\nrobot: {type: fake-robot}\npublish: {xr: arm}\n"
            "zenoh: {listen: [tcp/127.0.0.1:0]}\n"
        ),
        registry=reg,
    )
    pipe_a = build_pipeline(spec_a)
    assert isinstance(pipe_a.xr, rxr.PublishedXRSource)
    # hold A's shared session from here, so its port is known before the B pipelines are built
    session = shared_session(zenoh_settings(spec_a), pipe_a.ctx.pipeline_dir)
    endpoint = listening_endpoints(session)[0]
    done = threading.Event()
    ok = {}

    def counting(name: str):
        def on_tick(loop: ControlLoop) -> None:
            if loop.tick_input is not None and loop.tick_input.reason == "ok":
                ok[name] = ok.get(name, 0) + 1
            if len(ok) == 2 and min(ok.values()) >= OK_TICKS:
                done.set()

        return on_tick

    receivers = []
    for name in ("b1", "b2"):
        spec = load_pipeline(
            text=(
                f"name: {name}\nxr: {{type: remote, key: arm}}\nrobot: {{type: fake-robot}}\n"
                f"control: [{{type: sine, joint: j0}}]\nzenoh: {{connect: [{endpoint}]}}\n"
            ),
            registry=reg,
        )
        receivers.append(ControlLoop(build_pipeline(spec), on_tick=counting(name)))
    errors: list = []
    loops = [ControlLoop(pipe_a), *receivers]
    threads = [_run(loop, errors) for loop in loops]
    try:
        finished = done.wait(TIMEOUT_S)
    finally:
        for loop in loops:
            loop.stop("test done")
        for t in threads:
            t.join(timeout=TIMEOUT_S)
        release_session(session)
    assert not errors, errors
    assert finished, (ok, [loop.p.xr.health() for loop in receivers])
    for loop in receivers:
        (mode,) = loop.p.modes
        assert mode.updates >= OK_TICKS  # the robot was driven by the remote frames
        h = loop.p.xr.health()
        assert h["accepted"] > 1 and h["schema"]["dropped"] == dict.fromkeys(h["schema"]["dropped"], 0)
        assert loop.pacing()["sync"] == "xr"  # sync: auto ticks on the remote frames as they arrive
    sent = pipe_a.xr.health()["publish"]["sent"]
    assert all(sent >= loop.p.xr.health()["accepted"] for loop in receivers)  # every frame taken was sent
    assert all(not t.is_alive() for t in threads)


@pytest.mark.parametrize("section", ["publish: {xr: arm}", "publish: {}"])
def test_publish_without_a_name_or_with_one_is_checked(section):
    text = f"xr: {{type: synthetic}}\nrobot: {{type: fake-robot}}\n{section}\n"
    spec = load_pipeline(text=text, registry=_registry())
    if section.endswith("{}"):
        with pytest.raises(ConfigError, match=r"publish\.xr: field required"):
            build_pipeline(spec)
    else:
        assert isinstance(build_pipeline(spec).xr, rxr.PublishedXRSource)
