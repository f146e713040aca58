"""Every setting of the control modes, nested ones included (arm-ik's per-arm ``arms.<side>`` and their
``elbow``/``links``, hand's ``hands.<side>``), is a dataclass field with a ``doc``: ``xrtk describe``
lists them from these."""

from __future__ import annotations

import dataclasses
import typing

import pytest

from xrtk.plugins.base_teleop import BaseSettings
from xrtk.plugins.hand.mode import HandModelSettings, HandSettings
from xrtk.plugins.head_gimbal import HeadGimbalSettings
from xrtk.plugins.ik.mode import ArmIKSettings, ArmSettings, LinkTaskSettings


def nested_settings(tp) -> list[type]:
    """The settings dataclasses inside a field's type (``X``, ``X | None``, ``list[X]``, ``dict[str, X]``);
    a parsed type (``Button``, one value with a ``parse``) is not settings."""
    if callable(getattr(tp, "parse", None)):
        return []
    if dataclasses.is_dataclass(tp):
        return [tp]
    return [c for arg in typing.get_args(tp) for c in nested_settings(arg)]


def walk(cls, prefix: str = "") -> list[tuple[str, dataclasses.Field, type]]:
    hints = typing.get_type_hints(cls)
    out = []
    for f in dataclasses.fields(cls):
        out.append((prefix + f.name, f, hints[f.name]))
        for sub in nested_settings(hints[f.name]):
            out += walk(sub, f"{prefix}{f.name}.")
    return out


@pytest.mark.parametrize("cls", [ArmIKSettings, HandSettings, HeadGimbalSettings, BaseSettings])
def test_every_setting_has_a_doc(cls):
    missing = [path for path, f, _ in walk(cls) if not f.metadata.get("doc")]
    assert not missing, missing


def test_nested_settings_are_dataclasses():
    paths = {path: tp for path, _f, tp in walk(ArmIKSettings)}
    assert nested_settings(paths["arms"]) == [ArmSettings]
    assert nested_settings(paths["arms.elbow"]) == [LinkTaskSettings]
    assert nested_settings(paths["arms.links"]) == [LinkTaskSettings]
    assert "arms.elbow.weight" in paths and "arms.links.frame" in paths
    hand = {path: tp for path, _f, tp in walk(HandSettings)}
    assert nested_settings(hand["hands"]) == [HandModelSettings]
