"""Tracking JSON -> XRFrame: every section, the app's number forms, fixtures, and every bad-input case."""

from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np
import pytest
from xrtk.devices.xrobotoolkit.decode import TrackingDecoder
from xrtk.devices.xrobotoolkit.emulator import full_frame
from xrtk.devices.xrobotoolkit.encode import envelope, format_r, tracking_object, tracking_payload
from xrtk.types import BODY_JOINT_COUNT, HAND_JOINT_COUNT

FIXTURES = Path(__file__).resolve().parents[1].parent / "shared" / "fixtures" / "xrobotoolkit"

needs_fixtures = pytest.mark.skipif(not FIXTURES.is_dir(), reason="shared/fixtures/xrobotoolkit not present")

POSE = "0.1,-0.2,0.3,0,0,0,1"


def wrap(obj: dict | str) -> bytes:
    inner = obj if isinstance(obj, str) else json.dumps(obj, separators=(",", ":"))
    return envelope("Tracking", inner).encode()


def decode(obj, dec: TrackingDecoder | None = None):
    dec = dec or TrackingDecoder()
    return dec.decode_payload(wrap(obj), 123), dec


# ---- a full packet, every field ---------------------------------------------------------------


def test_full_packet_every_field_round_trips():
    src = full_frame(2.5)
    payload = tracking_payload(src)
    assert 12_000 < len(payload) < 20_000
    msg = TrackingDecoder().decode_payload(payload, 777)
    assert msg.kind == "tracking"
    f = msg.frame
    tol = 1e-6  # poses travel as float32 text
    assert f.recv_ns == 777 and f.source == "pico" and f.seq == 1
    assert f.device_stamp_ns == src.device_stamp_ns
    assert f.predict_time_us == pytest.approx(src.predict_time_us)
    assert f.input_mode == src.input_mode and f.app_focus is True
    assert np.allclose(f.head.pose.to_array(), src.head.pose.to_array(), atol=tol) and f.head.status == 3
    for side in ("left", "right"):
        a, b = f.controller(side), src.controller(side)
        assert np.allclose(a.pose.to_array(), b.pose.to_array(), atol=tol)
        assert (
            np.allclose(a.axis, b.axis)
            and a.grip == pytest.approx(b.grip)
            and a.trigger == pytest.approx(b.trigger)
        )
        assert (a.primary, a.secondary, a.menu, a.axis_click) == (
            b.primary,
            b.secondary,
            b.menu,
            b.axis_click,
        )
        ha, hb = f.hand(side), src.hand(side)
        assert ha.poses.shape == (HAND_JOINT_COUNT, 7) and np.allclose(ha.poses, hb.poses, atol=tol)
        assert (
            (ha.flags == 15).all()
            and np.allclose(ha.radii, 0.008)
            and ha.active
            and ha.scale == 1.0
            and ha.fresh
        )
    assert f.body.poses.shape == (BODY_JOINT_COUNT, 7) and np.allclose(f.body.poses, src.body.poses, atol=tol)
    for name in ("linear_velocity", "linear_acceleration", "angular_velocity", "angular_acceleration"):
        assert np.allclose(getattr(f.body, name), getattr(src.body, name), atol=1e-12), name
    assert (f.body.timestamps == src.body.timestamps).all()
    assert list(f.trackers) == list(src.trackers) and len(f.trackers) == 3
    for sn, t in src.trackers.items():
        g = f.trackers[sn]
        assert g.serial == sn and np.allclose(g.pose.to_array(), t.pose.to_array(), atol=tol)
        assert np.allclose(g.velocity, t.velocity, atol=1e-6) and np.allclose(
            g.acceleration, t.acceleration, atol=1e-6
        )


def test_decoded_arrays_are_writable():
    f = TrackingDecoder().decode_payload(tracking_payload(full_frame()), 1).frame
    f.left.pose.position += 1.0  # a control mode may transform in place
    f.left_hand.poses[0, 0] = 5.0


def test_number_forms_the_app_writes():
    obj = {
        "predictTime": 15.0,
        "appState": {"focus": False},
        "Head": {"pose": "-0,0.5,-7.012766E-05,-0,0,0,1", "status": 1},
        "Controller": {
            "left": {
                "axisX": -0.0,
                "axisY": 1.0,
                "axisClick": True,
                "grip": 1.0,
                "trigger": 0.0,
                "primaryButton": True,
                "secondaryButton": False,
                "menuButton": True,
                "pose": "1E-05,2.5E+00,-3,0.0,0.0,0.0,1.0",
            },
            "right": {
                "axisX": 0.200000002980232,
                "axisY": 0.0,
                "axisClick": False,
                "grip": 0.0,
                "trigger": 1.0,
                "primaryButton": False,
                "secondaryButton": True,
                "menuButton": False,
                "pose": POSE,
            },
        },
        "timeStampNs": 1733287634681000000,
        "Input": 2,
    }
    msg, _ = decode(obj)
    f = msg.frame
    assert np.array_equal(f.head.pose.position, [0.0, 0.5, -7.012766e-05])
    assert np.allclose(f.left.pose.position, [1e-5, 2.5, -3.0])
    assert f.left.primary and f.left.menu and f.left.axis_click and not f.left.secondary
    assert f.right.secondary and f.right.trigger == 1.0 and f.right.axis[0] == pytest.approx(0.2)
    assert f.input_mode == 2 and f.app_focus is False and f.predict_time_us == 15.0
    assert f.left_hand is None and f.body is None and f.trackers == {}


def test_format_r_matches_csharp_round_trip_style():
    assert format_r(-7.012766e-05) == "-7.012766E-05"
    assert format_r(-0.0) == "-0"
    assert format_r(0.9945185) == "0.9945185"
    assert format_r(1.0) == "1"
    assert format_r(0.2) == "0.2"


def test_sections_switched_off():
    msg, _ = decode({"predictTime": 0.0, "appState": {"focus": True}, "timeStampNs": 5, "Input": 0})
    f = msg.frame
    assert msg.kind == "tracking" and f.head is None and f.left is None and f.right is None
    assert f.left_hand is None and f.body is None and not f.trackers and f.device_stamp_ns == 5
    msg, _ = decode({"Head": {"pose": POSE, "status": 3}})
    assert msg.frame.head is not None and msg.frame.left is None


def test_section_switched_back_on_moves_to_the_end_of_the_object():
    obj = {
        "predictTime": 1.0,
        "timeStampNs": 9,
        "Input": 1,
        "appState": {"focus": True},
        "Head": {"pose": POSE, "status": 3},
    }
    msg, _ = decode(obj)
    assert msg.frame.head is not None and msg.frame.device_stamp_ns == 9


def hand_side(pose: str = POSE, n: int = HAND_JOINT_COUNT, count: int | None = None, s: float = 15.0) -> dict:
    return {
        "isActive": 1,
        "count": n if count is None else count,
        "scale": 1.0,
        "HandJointLocations": [{"p": pose, "s": s, "r": 0.01} for _ in range(n)],
    }


def test_stale_hand_data_is_marked_not_fresh():
    dec = TrackingDecoder()
    a = dec.decode_payload(wrap({"Hand": {"leftHand": hand_side(), "rightHand": hand_side()}}), 100).frame
    moved = hand_side("0.2,-0.2,0.3,0,0,0,1")
    b = dec.decode_payload(wrap({"Hand": {"leftHand": hand_side(), "rightHand": moved}}), 200).frame
    assert a.left_hand.fresh and a.right_hand.fresh
    assert not b.left_hand.fresh and b.left_hand.updated_ns == 100  # repeated: stale since t=100
    assert b.right_hand.fresh and b.right_hand.updated_ns == 200


def test_stale_hand_reuses_a_copy_of_the_previous_numbers():
    dec = TrackingDecoder()
    side = hand_side("0.1,0.2,0.3,0,0,0.6,0.8")
    a = dec.decode_payload(wrap({"Hand": {"leftHand": side}}), 1).frame.left_hand
    b = dec.decode_payload(wrap({"Hand": {"leftHand": side}}), 2).frame.left_hand
    assert not b.fresh and np.array_equal(a.poses, b.poses) and (b.flags == 15).all()
    b.poses[:] = 9.0  # a consumer transforming its frame in place
    c = dec.decode_payload(wrap({"Hand": {"leftHand": side}}), 3).frame.left_hand
    assert np.allclose(c.poses[0], [0.1, 0.2, 0.3, 0, 0, 0.6, 0.8]) and not c.fresh and c.updated_ns == 1


def test_motion_entries_past_len_are_ignored():
    joints = [{"p": POSE, "va": "1,2,3,4,5,6", "wva": "6,5,4,3,2,1", "sn": f"SN{i}"} for i in range(3)]
    msg, _ = decode({"Motion": {"joints": joints, "len": 2}})
    f = msg.frame
    assert list(f.trackers) == ["SN0", "SN1"]
    assert np.array_equal(f.trackers["SN0"].velocity, [1, 2, 3, 4, 5, 6])
    assert np.array_equal(f.trackers["SN0"].acceleration, [6, 5, 4, 3, 2, 1])


def test_body_va_wva_meaning():
    joints = [{"p": POSE, "t": i, "va": "1,2,3,4,5,6", "wva": "7,8,9,10,11,12"} for i in range(24)]
    f = decode({"Body": {"joints": joints}})[0].frame
    assert np.array_equal(f.body.linear_velocity[0], [1, 2, 3]) and np.array_equal(
        f.body.linear_acceleration[0], [4, 5, 6]
    )
    assert np.array_equal(f.body.angular_velocity[5], [7, 8, 9]) and np.array_equal(
        f.body.angular_acceleration[5], [10, 11, 12]
    )
    assert list(f.body.timestamps) == list(range(24))


def test_untracked_hand_joints_keep_their_flags_and_get_identity():
    side = hand_side()
    side["HandJointLocations"][3] = {"p": "0,0,0,0,0,0,0", "s": 0.0, "r": 0.0}
    dec = TrackingDecoder()
    f = dec.decode_payload(wrap({"Hand": {"leftHand": side}}), 1).frame
    assert (
        f.left_hand is not None
        and f.left_hand.flags[3] == 0
        and np.array_equal(f.left_hand.poses[3, 3:], [0, 0, 0, 1])
    )
    assert dec.bad.snapshot() == {}


def test_other_functions_and_time_test():
    dec = TrackingDecoder()
    assert dec.decode_payload(b"timeTest").kind == "timeTest"
    m = dec.decode_payload(envelope("GetCameraParam", '{"resolution":"2048x1536"}').encode())
    assert (
        m.kind == "function"
        and m.function == "GetCameraParam"
        and json.loads(m.value)["resolution"] == "2048x1536"
    )
    assert dec.functions == {"GetCameraParam": 1}


def test_data_collection_line_decodes_without_envelope():
    line = json.dumps(tracking_object(full_frame()), separators=(",", ":"))
    f = TrackingDecoder().decode_tracking(line)
    assert f is not None and f.body is not None and len(f.trackers) == 3


# ---- the shared fixtures (from the official demo) ---------------------------------------------


@needs_fixtures
def test_fixture_head():
    head = json.loads((FIXTURES / "sample_unitydemo_head.json").read_text())
    f = decode({"Head": head})[0].frame
    assert f.head.status == 1
    assert np.allclose(f.head.pose.to_array(), [float(x) for x in head["pose"].split(",")])


@needs_fixtures
def test_fixture_controller_older_schema_without_axis_click():
    ctrl = json.loads((FIXTURES / "sample_unitydemo_controller.json").read_text())
    f = decode({"Controller": ctrl})[0].frame
    assert f.left.axis_click is False  # absent in this schema: default
    assert f.left.axis.tolist() == [0.2, 0.3] and f.left.grip == 0.5 and f.left.trigger == 0.2
    assert f.left.primary and f.left.secondary and not f.left.menu
    assert np.allclose(f.right.pose.to_array(), [float(x) for x in ctrl["right"]["pose"].split(",")])


@needs_fixtures
def test_fixture_hand():
    hand = json.loads((FIXTURES / "sample_unitydemo_hand.json").read_text())
    dec = TrackingDecoder()
    f = decode({"Hand": hand}, dec)[0].frame
    for side, key in (("left", "leftHand"), ("right", "rightHand")):
        h = f.hand(side)
        assert h is not None, dec.bad.snapshot()
        want = np.array([[float(x) for x in j["p"].split(",")] for j in hand[key]["HandJointLocations"]])
        assert np.allclose(h.poses, want) and (h.flags == 15).all() and (h.radii == 0).all() and h.active


@needs_fixtures
def test_fixture_legacy_head_zero_quaternion_is_dropped_as_untracked():
    legacy = json.loads((FIXTURES / "sample_readme_head_legacy.json").read_text())
    dec = TrackingDecoder()
    msg = decode({"Head": legacy, "timeStampNs": legacy["timeStampNs"]}, dec)[0]
    assert msg.kind == "tracking" and msg.frame.head is None  # "0,0,0,0,-0,0,0": no orientation at all
    assert msg.frame.device_stamp_ns == 1732613222842776064
    assert dec.bad.snapshot() == {"untracked": 1}


# ---- bad input: each case counted, logged once, dropped ---------------------------------------


def test_invalid_utf8(caplog):
    dec = TrackingDecoder()
    with caplog.at_level(logging.WARNING, "xrtk.xrobotoolkit"):
        for _ in range(3):
            assert dec.decode_payload(b'{"functionName":"Tracking","value":"\xff\xfe"}').kind == "bad"
    assert dec.bad.get("utf8") == 3
    assert sum("UTF-8" in r.getMessage() for r in caplog.records) == 1  # logged once


def test_json_that_does_not_parse(caplog):
    dec = TrackingDecoder()
    with caplog.at_level(logging.WARNING, "xrtk.xrobotoolkit"):
        assert dec.decode_payload(b'{"functionName":"Tracking","value":"{\\"Head\\":').kind == "bad"
        assert dec.decode_payload(b"not json at all").kind == "bad"
        assert dec.decode_payload(wrap('{"Head": {"pose": ')).kind == "bad"
    assert dec.bad.get("json") == 3
    assert len([r for r in caplog.records if "not JSON" in r.getMessage()]) == 1


def test_value_that_is_an_object_instead_of_a_string():
    dec = TrackingDecoder()
    payload = json.dumps(
        {"functionName": "Tracking", "value": {"Head": {"pose": POSE, "status": 3}}}
    ).encode()
    assert dec.decode_payload(payload).kind == "bad"
    assert dec.bad.get("envelope") == 1


def test_section_of_the_wrong_type_is_refused():
    dec = TrackingDecoder()
    assert dec.decode_payload(wrap({"Head": "yes"})).kind == "bad"
    assert dec.decode_payload(wrap({"Controller": {"left": {"grip": "full"}}})).kind == "bad"
    assert dec.bad.get("json") == 2


@pytest.mark.parametrize(
    "pose,kind",
    [
        ("NaN,0,0,0,0,0,1", "nonfinite"),
        ("0,Infinity,0,0,0,0,1", "nonfinite"),
        ("0,0,0,0,0,0,-inf", "nonfinite"),
        ("0,0,0,0,0,0", "bad_number"),
        ("0,0,0,0,0,0,1,1", "bad_number"),
        ("0,0,zero,0,0,0,1", "bad_number"),
        ("", "bad_number"),
        ("0,0,0,0,0,0,1],[1", "bad_number"),
        ("true,0,0,0,0,0,1", "bad_number"),
        ("null,0,0,0,0,0,1", "bad_number"),
        ('"0",0,0,0,0,0,1', "bad_number"),
        ("0,0,0,0,0,0,{}", "bad_number"),
    ],
)
def test_bad_pose_strings_drop_only_their_section(pose, kind):
    dec = TrackingDecoder()
    obj = {
        "Head": {"pose": pose, "status": 3},
        "Controller": {"left": {"pose": POSE}, "right": {"pose": "0.5,0,0,0,0,0,1"}},
    }
    f = dec.decode_payload(wrap(obj)).frame
    assert f.head is None  # never a bad pose
    assert np.allclose(f.left.pose.position, [0.1, -0.2, 0.3]) and np.allclose(
        f.right.pose.position, [0.5, 0, 0]
    )
    assert dec.bad.snapshot() == {kind: 1}


def test_shifted_numbers_cannot_move_between_sections():
    dec = TrackingDecoder()
    obj = {"Controller": {"left": {"pose": "1,2,3,0,0,0,1,9"}, "right": {"pose": "0,0,0,0,0,1"}}}
    f = dec.decode_payload(wrap(obj)).frame
    assert f.left is None and f.right is None
    assert dec.bad.get("bad_number") == 2


def test_nan_in_body_velocity_drops_the_body_only():
    joints = [{"p": POSE, "t": 0, "va": "0,0,0,0,0,0", "wva": "0,0,0,0,0,0"} for _ in range(24)]
    joints[7]["va"] = "0,NaN,0,0,0,0"
    dec = TrackingDecoder()
    f = dec.decode_payload(wrap({"Head": {"pose": POSE}, "Body": {"joints": joints}})).frame
    assert f.body is None and f.head is not None and dec.bad.get("nonfinite") == 1


def test_non_unit_quaternions():
    dec = TrackingDecoder()
    obj = {
        "Head": {"pose": "0,0,0,0,0,0,1.5"},
        "Controller": {"left": {"pose": "0,0,0,0.5,0.5,0.5,0.5"}, "right": {"pose": "0,0,0,0.1,0,0,0.9"}},
    }
    f = dec.decode_payload(wrap(obj)).frame
    assert f.head is None and f.right is None and f.left is not None  # 0.5^2 * 4 = 1: unit
    assert dec.bad.get("bad_quaternion") == 2
    side = hand_side()
    side["HandJointLocations"][10]["p"] = "0,0,0,0,0,0,2"  # flags say valid: the whole hand goes
    f = dec.decode_payload(wrap({"Hand": {"rightHand": side, "leftHand": hand_side()}})).frame
    assert f.right_hand is None and f.left_hand is not None and dec.bad.get("bad_quaternion") == 3


@pytest.mark.parametrize("n,count", [(25, None), (27, None), (0, None), (26, 25)])
def test_wrong_hand_joint_counts(n, count):
    dec = TrackingDecoder()
    f = dec.decode_payload(
        wrap({"Hand": {"leftHand": hand_side(n=n, count=count), "rightHand": hand_side()}})
    ).frame
    assert f.left_hand is None and f.right_hand is not None and dec.bad.get("joint_count") == 1


@pytest.mark.parametrize("n", [23, 25, 0])
def test_wrong_body_joint_counts(n):
    dec = TrackingDecoder()
    joints = [{"p": POSE, "t": 0, "va": "0,0,0,0,0,0", "wva": "0,0,0,0,0,0"} for _ in range(n)]
    f = dec.decode_payload(wrap({"Head": {"pose": POSE}, "Body": {"joints": joints}})).frame
    assert f.body is None and f.head is not None and dec.bad.get("joint_count") == 1


def test_motion_len_beyond_its_joints():
    dec = TrackingDecoder()
    joints = [{"p": POSE, "va": "0,0,0,0,0,0", "wva": "0,0,0,0,0,0", "sn": "A"}]
    f = dec.decode_payload(wrap({"Motion": {"joints": joints, "len": 3}})).frame
    assert list(f.trackers) == ["A"] and dec.bad.get("joint_count") == 1


def test_hand_flags_out_of_range_or_nonfinite_scalars():
    dec = TrackingDecoder()
    f = dec.decode_payload(wrap({"Hand": {"leftHand": hand_side(s=-1.0)}})).frame
    assert f.left_hand is None and dec.bad.get("nonfinite") == 1
    f = dec.decode_payload(wrap({"Controller": {"left": {"pose": POSE, "grip": 1e309}}})).frame
    assert f is None or f.left is None  # 1e309 overflows to inf: dropped either way


def test_every_bad_case_is_logged_once_per_kind(caplog):
    dec = TrackingDecoder()
    with caplog.at_level(logging.INFO, "xrtk.xrobotoolkit"):
        for _ in range(5):
            dec.decode_payload(wrap({"Head": {"pose": "0,0,0,0,0,0,3"}}))
            dec.decode_payload(wrap({"Head": {"pose": "NaN,0,0,0,0,0,1"}}))
    assert dec.bad.snapshot() == {"bad_quaternion": 5, "nonfinite": 5}
    assert len(caplog.records) == 2
