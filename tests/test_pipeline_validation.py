"""Pipeline validation names the file, line, column, dotted path and what was expected."""

from __future__ import annotations

import textwrap

import pytest

from xrtk.errors import ConfigError
from xrtk.pipeline import build_pipeline, load_pipeline

GOOD = """\
name: test
rate_hz: 50
xr:
  type: synthetic
robot:
  type: fake-robot
  joints: 3
control:
  - type: sine
    joint: j1
"""


def errors_of(text: str, registry, overrides=None) -> list[str]:
    with pytest.raises(ConfigError) as exc:
        load_pipeline("p.yaml", overrides, registry, text=textwrap.dedent(text))
    return exc.value.issues


def test_good_pipeline_loads(fake_registry):
    spec = load_pipeline("p.yaml", None, fake_registry, text=GOOD)
    assert spec.rate_hz == 50
    assert spec.robot.settings.joints == 3
    assert spec.control[0].settings.joint == "j1"
    pipe = build_pipeline(spec)
    assert pipe.modes[0].owned_joints == ("j1",)


def test_unknown_type_lists_choices(fake_registry):
    (msg,) = errors_of(GOOD.replace("type: fake-robot", "type: ur9"), fake_registry)
    assert msg.startswith("p.yaml:6:9 robot.type: unknown robot 'ur9'; choose one of: fake-robot")


def test_unknown_field_points_at_the_key(fake_registry):
    (msg,) = errors_of(GOOD.replace("  joints: 3", "  joints: 3\n  prot: /dev/ttyUSB0"), fake_registry)
    assert msg.startswith("p.yaml:8:3 robot.prot: unknown field 'prot'; choose one of: gain, joints, port")


def test_wrong_value_type(fake_registry):
    (msg,) = errors_of(GOOD.replace("joints: 3", "joints: three"), fake_registry)
    assert msg == "p.yaml:7:11 robot.joints: expected an integer, got 'three'"


def test_missing_field(fake_registry):
    text = GOOD.replace("xr:\n  type: synthetic\n", "xr:\n  rate_hz: 90\n")
    (msg,) = errors_of(text, fake_registry)
    assert msg.startswith("p.yaml:4:3 xr.type: field required")
    assert "synthetic" in msg


def test_missing_section(fake_registry):
    (msg,) = errors_of(GOOD.split("robot:")[0], fake_registry)
    assert msg.startswith("p.yaml:1:1 robot: field required")


def test_every_error_is_reported_at_once(fake_registry):
    text = (
        GOOD.replace("joints: 3", "joints: 3.5")
        .replace("joint: j1", "joint: 7")
        .replace("rate_hz: 50", "rate_hz: 0")
    )
    issues = errors_of(text, fake_registry)
    assert len(issues) == 3
    assert any(i.startswith("p.yaml:2:10 rate_hz:") for i in issues)
    assert any(i.startswith("p.yaml:7:11 robot.joints:") for i in issues)
    assert any(i.startswith("p.yaml:10:12 control[0].joint: expected a string") for i in issues)


def test_bounds_from_metadata(fake_registry):
    (msg,) = errors_of(GOOD.replace("joints: 3", "joints: 0"), fake_registry)
    assert msg == "p.yaml:7:11 robot.joints: must be >= 1, got 0"


def test_unknown_top_level_key(fake_registry):
    (msg,) = errors_of(GOOD + "recorde:\n  type: x\n", fake_registry)
    assert msg.startswith("p.yaml:11:1 recorde: unknown field 'recorde'; choose one of:")


def test_yaml_syntax_error_has_position(fake_registry):
    (msg,) = errors_of(GOOD.replace("  joints: 3", "  joints: [3"), fake_registry)
    assert msg.startswith("p.yaml:")
    assert "YAML syntax error" in msg


def test_duplicate_key(fake_registry):
    (msg,) = errors_of(GOOD.replace("  joints: 3", "  joints: 3\n  joints: 4"), fake_registry)
    assert msg == "p.yaml:8:3 robot.joints: duplicate key 'joints'"


def test_set_override_changes_values_and_is_validated(fake_registry):
    spec = load_pipeline(
        "p.yaml", ["robot.joints=5", "control[0].amplitude=0.25", "rate_hz=30"], fake_registry, text=GOOD
    )
    assert (
        spec.robot.settings.joints == 5 and spec.control[0].settings.amplitude == 0.25 and spec.rate_hz == 30
    )
    (msg,) = errors_of(GOOD, fake_registry, overrides=["robot.joints=many"])
    assert msg == "--set robot.joints robot.joints: expected an integer, got 'many'"


def test_set_override_bad_path(fake_registry):
    (msg,) = errors_of(GOOD, fake_registry, overrides=["control[3].joint=j0"])
    assert "control[3]" in msg and "does not exist" in msg


def test_two_modes_claiming_one_joint_are_refused(fake_registry):
    text = GOOD + "  - type: sine\n    name: again\n    joint: j1\n"
    spec = load_pipeline("p.yaml", None, fake_registry, text=text)
    with pytest.raises(ConfigError) as exc:
        build_pipeline(spec)
    (msg,) = exc.value.issues
    assert (
        msg
        == "p.yaml:11:5 control[1]: control mode 'again' claims joint 'j1' already owned by control mode 'sine'"
    )


def test_a_mode_claiming_many_owned_joints_is_one_line_naming_them(fake_registry):
    from xrtk.pipeline import _claim_joints

    class Wide:
        name, owned_joints = "wide", ("j0", "j1", "j2", "j9")

    owner = {"j0": "first", "j1": "first", "j2": "second"}
    desc = build_pipeline(load_pipeline("p.yaml", None, fake_registry, text=GOOD)).robot.description
    assert _claim_joints(Wide(), desc, owner) == [
        "joint 'j9' not of robot 'fake'; it has: j0, j1, j2",
        "control mode 'wide' claims 2 joints (j0, j1) already owned by control mode 'first'",
        "control mode 'wide' claims joint 'j2' already owned by control mode 'second'",
    ]


def test_mode_on_a_joint_the_robot_lacks(fake_registry):
    spec = load_pipeline("p.yaml", None, fake_registry, text=GOOD.replace("joint: j1", "joint: elbow"))
    with pytest.raises(
        ConfigError, match=r"p.yaml:9:5 control\[0\]: robot 'fake' has no joint 'elbow'; it has: j0, j1"
    ):
        build_pipeline(spec)


def test_frame_mapping_section(fake_registry):
    text = GOOD + "frame_mapping:\n  rotation: [[1, 0, 0], [0, 1, 0], [0, 0, -1]]\n"
    (msg,) = errors_of(text, fake_registry)
    assert msg.startswith("p.yaml:12:13 frame_mapping.rotation: not a proper rotation matrix")


@pytest.mark.parametrize(
    "value", ["[[1, 0], [0, 1]]", "[1, 0, 0]", "[[1, 0, 0], [0, 1], [0, 0, 1]]", "[[a, b, c]]"]
)
def test_a_wrong_shaped_rotation_is_one_line_without_numpy_words(fake_registry, value):
    (msg,) = errors_of(GOOD, fake_registry, overrides=[f"frame_mapping.rotation={value}"])
    assert msg.startswith(
        "--set frame_mapping.rotation frame_mapping.rotation: expected a 3x3 matrix (3 rows of 3"
    )
    assert "reshape" not in msg and "array" not in msg


def test_set_of_a_new_section_points_at_the_set_not_at_the_file(fake_registry):
    (msg,) = errors_of(GOOD, fake_registry, overrides=["nosuch.section=1"])
    assert msg.startswith("--set nosuch.section nosuch: unknown field 'nosuch'; choose one of: name,")
    (msg,) = errors_of(GOOD, fake_registry, overrides=["robot.extra.deep=1"])
    assert msg.startswith("--set robot.extra.deep robot.extra: unknown field 'extra'")


def test_set_with_broken_yaml_is_one_line(fake_registry):
    (msg,) = errors_of(GOOD, fake_registry, overrides=["robot.port=[unclosed"])
    assert msg == (
        "--set robot.port=[unclosed: value is not valid YAML: expected ',' or ']', "
        "but got '<stream end>' at column 10"
    )


def test_a_settings_error_naming_its_field_points_at_that_field(fake_registry):
    (msg,) = errors_of(GOOD + "safety:\n  estop_button: left.nose\n", fake_registry)
    assert msg.startswith("p.yaml:12:17 safety.estop_button: 'left.nose' is not a button; choose one of:")


@pytest.mark.parametrize(
    ("value", "hint"),
    [
        ("none", "; write null for no button"),
        ("''", "; write null for no button"),
        ("left_primary", "; write left.primary"),
    ],
)
def test_an_old_button_spelling_says_what_to_write(fake_registry, value, hint):
    (msg,) = errors_of(GOOD + f"safety:\n  estop_button: {value}\n", fake_registry)
    assert msg.startswith(
        f"p.yaml:12:17 safety.estop_button: {value.strip(chr(39))!r} is not a button; choose one of:"
    )
    assert msg.endswith(
        "left.primary, left.secondary, left.menu, left.axis_click, right.primary, right.secondary, "
        f"right.menu, right.axis_click{hint}"
    )


def test_a_button_claimed_twice_is_refused_once_per_button_where_it_is_written(fake_registry):
    text = (
        GOOD
        + "    pause_button: right.primary\n"
        + "recorder: {type: fake-recorder, start_stop_button: left.menu}\n"
        + "safety: {rearm_button: right.primary}\n"
    )
    with pytest.raises(ConfigError) as exc:
        build_pipeline(load_pipeline("p.yaml", None, fake_registry, text=text))
    assert exc.value.issues == [
        (
            "p.yaml:12:52 recorder.start_stop_button: button left.menu is claimed by safety.estop_button and "
            "recorder.start_stop_button; give each its own button (or null)"
        ),
        (
            "p.yaml:11:19 control[0].pause_button: button right.primary is claimed by safety.rearm_button and "
            "control[0].pause_button; give each its own button (or null)"
        ),
    ]
    freed = text.replace(
        "safety: {rearm_button: right.primary}", "safety: {estop_button: null, rearm_button: null}"
    )
    pipe = build_pipeline(load_pipeline("p.yaml", None, fake_registry, text=freed))
    assert pipe.modes[0].claimed_buttons()[0].owner == "pause_button"


def test_validate_lists_who_owns_which_button(fake_registry, tmp_path, capsys):
    import argparse

    from xrtk.runcmd import cmd_validate

    path = tmp_path / "p.yaml"
    path.write_text(GOOD + "    pause_button: right.primary\n", encoding="utf-8")
    assert cmd_validate(argparse.Namespace(pipeline=str(path), overrides=[], registry=fake_registry)) == 0
    out = capsys.readouterr().out
    assert "  button     left.menu: safety.estop_button (latches the emergency stop)\n" in out
    assert "  button     left.primary: safety.rearm_button" in out
    assert "  button     right.primary: control[0].pause_button (pauses)\n" in out


def test_a_disabled_safety_layer_claims_no_button(fake_registry):
    text = GOOD + "recorder: {type: fake-recorder, start_stop_button: left.menu}\nsafety: {enabled: false}\n"
    pipe = build_pipeline(load_pipeline("p.yaml", None, fake_registry, text=text))
    assert [(str(c.button), c.owner) for c in pipe.buttons] == [("left.menu", "recorder.start_stop_button")]


def test_loop_section(fake_registry):
    spec = load_pipeline("p.yaml", ["loop.start_timeout_s=2.5"], fake_registry, text=GOOD)
    assert (
        spec.loop.start_timeout_s == 2.5
        and load_pipeline("p.yaml", None, fake_registry, text=GOOD).loop.start_timeout_s == 5
    )
    (msg,) = errors_of(GOOD, fake_registry, overrides=["loop.start_timeout_s=-1"])
    assert msg == "--set loop.start_timeout_s loop.start_timeout_s: must be >= 0.0, got -1.0"


def test_shipped_pipelines_validate():
    from xrtk.pipeline import shipped_pipelines

    shipped = shipped_pipelines()
    assert "default" in shipped
    for name in shipped:
        load_pipeline(name)  # raises on any issue
