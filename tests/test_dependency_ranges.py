"""constraints-lowest.txt pins exactly the floors pyproject.toml states (CI's second environment runs
the suite with them), and the ranges admit lerobot 0.4.4's (docs/ecosystem.md, "Installing beside
LeRobot")."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest
from packaging.requirements import Requirement
from packaging.specifiers import SpecifierSet
from packaging.version import Version

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - CI runs 3.11
    tomllib = pytest.importorskip("tomli")

ROOT = Path(__file__).resolve().parents[1]
#: lerobot 0.4.4's own requirements on what xrtk needs too (its wheel's METADATA), and the version pip
#: picks for both together (`pip install --dry-run xrtk-*.whl lerobot==0.4.4`, 2026-12-24)
LEROBOT_044 = {
    "av": (SpecifierSet(">=15.0.0,<16.0.0"), "15.1.0"),
    "opencv-python-headless": (SpecifierSet(">=4.9.0,<4.13.0"), "4.11.0.86"),
    "torch": (SpecifierSet(">=2.2.1,<2.11.0"), "2.10.0"),
}


def project() -> dict:
    return tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]


def requirements(lines: list[str]) -> dict[str, Requirement]:
    """The requirements that apply to this interpreter, by name."""
    out = {}
    for line in lines:
        req = Requirement(line)
        if req.marker is None or req.marker.evaluate({"extra": ""}):
            out[req.name.lower()] = req
    return out


def lowest_pins() -> dict[str, Version]:
    pins = {}
    for line in (ROOT / "constraints-lowest.txt").read_text().splitlines():
        line = line.split("#", 1)[0].strip()
        if line:
            req = Requirement(line)
            (spec,) = req.specifier
            assert spec.operator == "==", f"constraints-lowest.txt pins with ==: {line}"
            pins[req.name.lower()] = Version(spec.version)
    return pins


def floor(req: Requirement) -> Version:
    (low,) = [Version(s.version) for s in req.specifier if s.operator == ">="]
    return low


def test_lowest_pins_are_the_floors_of_pyproject():
    deps = requirements(project()["dependencies"])
    pins = lowest_pins()
    assert {"av", "opencv-python-headless", "numpy"} <= set(pins)
    for name, version in pins.items():
        assert name in deps, f"{name} is pinned in constraints-lowest.txt but not a dependency"
        assert floor(deps[name]) == version, f"{name}: pyproject says {deps[name]}, lowest pin {version}"


def test_the_ranges_admit_lerobot_044s():
    deps = requirements(project()["dependencies"] + project()["optional-dependencies"]["dex"])
    for name, (theirs, picked) in LEROBOT_044.items():
        ours = deps[name].specifier
        assert not any(s.operator in ("==", "===", "~=") for s in ours), f"{name} is not a range: {ours}"
        assert picked in ours and picked in theirs, f"{name}: ours {ours}, lerobot's {theirs}"
