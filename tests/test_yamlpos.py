"""``--set PATH=VALUE`` overrides: what they create, what they refuse, where later errors point."""

from __future__ import annotations

import pytest

from xrtk.errors import ConfigError
from xrtk.yamlpos import Location, apply_override, load_yaml

TEXT = "xr: {type: synthetic}\ncontrol:\n  - type: sine\n    joint: j0\n"


def located():
    return load_yaml(TEXT, "p.yaml")


def test_an_override_replaces_a_value_and_points_at_the_option():
    ld = located()
    apply_override(ld, "control[0].joint=j1")
    assert ld.data["control"][0]["joint"] == "j1"
    assert ld.locate(("control", 0, "joint")) == Location("--set control[0].joint")
    assert str(ld.locate(("control", 0, "type"))) == "p.yaml:3:11"  # the rest still points at the file


def test_a_missing_section_is_made_and_located_at_the_option():
    ld = located()
    apply_override(ld, "safety.max_xr_age_s=0.2")
    assert ld.data["safety"] == {"max_xr_age_s": 0.2}
    assert ld.key_location(("safety",)) == Location("--set safety.max_xr_age_s")
    apply_override(ld, "video.sources=[]")
    assert ld.data["video"] == {"sources": []} and ld.locate(("video",)) == Location("--set video.sources")


def test_a_replaced_mapping_forgets_the_files_locations_inside_it():
    ld = located()
    apply_override(ld, "xr={type: replay}")
    assert ld.data["xr"] == {"type": "replay"}
    assert ld.locate(("xr", "type")) == Location("--set xr")


def test_negative_indices_count_from_the_end():
    ld = located()
    apply_override(ld, "control[-1].joint=j2")
    assert ld.data["control"][0]["joint"] == "j2"


@pytest.mark.parametrize(
    "assignment, message",
    [
        ("rate_hz", "--set rate_hz: expected PATH=VALUE, e.g. --set rate_hz=60"),
        ("=3", "--set =3: empty path"),
        ("control[3].joint=j1", "--set control[3].joint=j1: control[3] does not exist"),
        ("control[1]=x", "--set control[1]=x: control[1] does not exist"),
        ("control.name=x", "--set control.name=x: control.name does not exist"),
        ("xr.type.deep=x", "--set xr.type.deep=x: xr.type.deep does not exist"),
        ("robot.arms[0]=x", "--set robot.arms[0]=x: robot.arms[0] does not exist"),  # made empty: no [0]
    ],
)
def test_a_path_that_cannot_be_set_is_one_line_naming_it(assignment, message):
    with pytest.raises(ConfigError) as exc:
        apply_override(located(), assignment)
    assert str(exc.value) == message
