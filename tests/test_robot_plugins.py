"""Every robot backend is listed; hardware adapters say what is missing without importing their SDK."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

ADAPTERS = {
    "ur": ("rtde_control", "ur"),
    "arx-r5": ("arx_r5_sdk", "arx"),
    "r1-lite": ("roslibpy", "r1lite"),
    "dynamixel-head": ("dynamixel_sdk", "dynamixel"),
}


@pytest.fixture(scope="module")
def listing():
    out = subprocess.run(
        [sys.executable, "-m", "xrtk.cli", "list-plugins", "--json", "--kind", "robot"],
        capture_output=True,
        text=True,
        check=True,
    )
    return {p["name"]: p for p in json.loads(out.stdout)}


def test_all_backends_listed_and_active(listing):
    assert set(listing) >= {"mujoco", "kinematic", *ADAPTERS}
    assert all(
        listing[n]["status"] == "active" for n in listing if n in ADAPTERS or n in ("mujoco", "kinematic")
    )


@pytest.mark.parametrize("name", sorted(ADAPTERS))
def test_adapter_reports_missing_sdk_and_extra(listing, name):
    module, extra = ADAPTERS[name]
    p = listing[name]
    try:
        __import__(module)
        installed = True
    except ImportError:
        installed = False
    if installed:
        pytest.skip(f"{module} is installed here")
    assert module in p["missing"] and p["install"] == f'pip install "xrtk[{extra}]"'


def test_adapter_modules_do_not_import_their_sdk():
    code = (
        "import sys, xrtk.robots.ur, xrtk.robots.arx_r5, xrtk.robots.r1_lite, xrtk.robots.dynamixel_head, "
        "xrtk.robots.mujoco, xrtk.robots.kinematic; "
        "print(sorted(m for m in ('rtde_control','rtde_receive','arx_r5_sdk','roslibpy','dynamixel_sdk','mujoco',"
        "'meshcat','viser') if m in sys.modules))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"
