"""The remote schema and the ``zenoh:`` section: checks on receipt, versions, settings -> zenoh.Config."""

from __future__ import annotations

import numpy as np
import pytest

from xrtk.errors import ConfigError
from xrtk.pipeline import load_pipeline
from xrtk.plugins.remote import schema
from xrtk.plugins.remote.session import (
    ZenohSettings,
    close_session,
    listening_endpoints,
    open_session,
    zenoh_settings,
)
from xrtk.settings import from_dict
from xrtk.types import RobotDescription


def _command(**kw) -> schema.Command:
    fields = {"epoch": 1, "position": schema.pack(np.zeros(3))} | kw
    return schema.Stamper("op").stamp(schema.Command(**fields))


def test_a_command_round_trips_with_its_envelope():
    codec = schema.Codec(schema.Command, schema.Release)
    msg = codec.decode(codec.encode(_command()))
    assert isinstance(msg, schema.Command)
    assert (msg.v, msg.seq, msg.sender, msg.epoch) == (schema.SCHEMA_VERSION, 1, "op", 1)
    assert schema.unpack(msg.position, 3).tolist() == [0.0, 0.0, 0.0]
    assert codec.report()["dropped"] == dict.fromkeys(schema.DROP_REASONS, 0)


@pytest.mark.parametrize(
    ("payload", "reason"),
    [
        (b"garbage", "malformed"),
        (b"", "malformed"),
        (b"\x81\xa4kind\xa7command", "version"),  # {"kind": "command"}: no version at all
        ("other-version", "version"),
        ("nan", "invalid"),
        ("inf-base", "invalid"),
        ("short-buffer", "invalid"),
        ("negative-epoch", "invalid"),
        ("missing-field", "malformed"),
        ("wrong-type", "malformed"),
        ("state-on-command-key", "kind"),
    ],
)
def test_bad_messages_are_dropped_and_counted_by_reason(payload, reason):
    codec = schema.Codec(schema.Command)
    enc = codec.encode
    made = {
        "other-version": lambda: enc(_command(v=schema.SCHEMA_VERSION + 1)),
        "nan": lambda: enc(_command(position=schema.pack(np.array([0.0, np.nan])))),
        "inf-base": lambda: enc(_command(base_velocity=schema.pack(np.array([0.0, np.inf, 0.0])))),
        "short-buffer": lambda: enc(_command(position=b"\x00" * 7)),
        "negative-epoch": lambda: enc(_command(epoch=-1)),
        "missing-field": lambda: schema.msgspec.msgpack.encode({"kind": "command", "v": 1, "epoch": 1}),
        "wrong-type": lambda: schema.msgspec.msgpack.encode(
            {"kind": "command", "v": 1, "epoch": "one", "position": b""}
        ),
        "state-on-command-key": lambda: enc(schema.State(position=b"", velocity=b"")),
    }
    buf = made[payload]() if isinstance(payload, str) else payload
    assert codec.decode(buf) is None
    assert codec.dropped[reason] == 1
    assert sum(codec.dropped.values()) == 1


def test_another_version_is_refused_with_a_message_naming_both_versions():
    codec = schema.Codec(schema.Command)
    codec.decode(codec.encode(_command(v=7)))
    assert "schema v7" in codec.last_error and f"speaks v{schema.SCHEMA_VERSION}" in codec.last_error


def test_freshness_keeps_only_newer_messages_per_sender_and_refuses_old_ones():
    now = [10_000_000_000]
    fresh = schema.Freshness(max_age_s=0.5, clock=lambda: now[0])
    a = [schema.Command(epoch=0, position=b"", seq=i, sent_ns=now[0], sender="a") for i in (1, 2, 3)]
    assert fresh.accept(a[1]) and not fresh.accept(a[0]) and not fresh.accept(a[1]) and fresh.accept(a[2])
    b = schema.Command(epoch=0, position=b"", seq=1, sent_ns=now[0] - 600_000_000, sender="b")
    assert not fresh.accept(b)  # 0.6 s old


def test_a_description_travels_with_its_urdf_text(tmp_path):
    urdf = tmp_path / "r.urdf"
    urdf.write_text("<robot name='r'/>")
    desc = RobotDescription("r", ("a", "b"), np.zeros(2), np.ones(2), np.ones(2), urdf=str(urdf))
    codec = schema.Codec(schema.Description)
    msg = codec.decode(codec.encode(schema.description_message(desc, 50.0)))
    assert isinstance(msg, schema.Description) and msg.urdf_text == "<robot name='r'/>"
    back = schema.robot_description(msg, "/x/r.urdf", {})
    assert back.joint_names == ("a", "b") and back.urdf == "/x/r.urdf" and back.upper.tolist() == [1, 1]


def test_settings_become_a_zenoh_config_and_refuse_bad_values():
    s = from_dict(ZenohSettings, {"connect": ["tcp/127.0.0.1:7447"], "key_prefix": "lab"})
    items = dict(s.config_items())
    assert items["scouting/multicast/enabled"] is False  # the default: off
    assert items["connect/endpoints"] == ["tcp/127.0.0.1:7447"] and items["mode"] == "peer"
    s.config()  # Zenoh accepts every item
    for bad, words in (
        ({"connect": ["127.0.0.1:7447"]}, "not an endpoint"),
        ({"mode": "client", "listen": ["tcp/127.0.0.1:1"]}, "a client listens on nothing"),
        ({"listen": ["tls/127.0.0.1:1"]}, "tls/ and quic/ endpoints need tls"),
        ({"key_prefix": "a/*"}, "not a plain key"),
        ({"tls": {"cert": "c.pem"}}, "cert and key together"),
    ):
        with pytest.raises(ConfigError, match=words):
            from_dict(ZenohSettings, bad)


def test_tls_and_credentials_files_reach_the_config(tmp_path):
    (tmp_path / "cred").write_text("robot:secret\n")
    s = from_dict(
        ZenohSettings,
        {
            "listen": ["tls/127.0.0.1:0"],
            "tls": {"root_ca": "ca.pem", "cert": "c.pem", "key": "k.pem"},
            "credentials_file": "cred",
            "users_file": "users",
        },
    )
    items = dict(s.config_items(tmp_path))
    assert items["transport/link/tls/root_ca_certificate"] == str(tmp_path / "ca.pem")
    assert items["transport/link/tls/listen_private_key"] == str(tmp_path / "k.pem")
    assert (items["transport/auth/usrpwd/user"], items["transport/auth/usrpwd/password"]) == (
        "robot",
        "secret",
    )
    assert items["transport/auth/usrpwd/dictionary_file"] == str(tmp_path / "users")
    (tmp_path / "cred").write_text("no colon\n")
    with pytest.raises(ConfigError, match="user:password"):
        s.config_items(tmp_path)


def test_the_pipeline_section_is_validated_with_its_location():
    text = "xr: {type: synthetic}\nrobot: {type: kinematic}\nzenoh:\n  mode: router\n"
    spec = load_pipeline(text=text, source="p.yaml")
    with pytest.raises(ConfigError, match=r"p.yaml:4:\d+ zenoh.mode"):
        zenoh_settings(spec)
    with pytest.raises(ConfigError, match="expected a mapping of Zenoh settings"):
        load_pipeline(text="xr: {type: synthetic}\nrobot: {type: kinematic}\nzenoh: 3\n", source="p.yaml")
    plain = load_pipeline(text="xr: {type: synthetic}\nrobot: {type: kinematic}\n", source="p.yaml")
    assert zenoh_settings(plain) == ZenohSettings()


def test_a_listener_on_port_0_reads_its_port_back():
    session = open_session(from_dict(ZenohSettings, {"listen": ["tcp/127.0.0.1:0"]}))
    try:
        (endpoint,) = listening_endpoints(session)
        assert endpoint.startswith("tcp/127.0.0.1:") and not endpoint.endswith(":0")
    finally:
        close_session(session)
    close_session(session)  # twice is fine
