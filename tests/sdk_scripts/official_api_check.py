"""Checks every function of the official ``xrobotoolkit_sdk`` module against known headset values.

Written only against the official module's API (../shared/spec/xrobotoolkit-sdk-api.md) and the
standard library, so the same unchanged file runs with the real ``xrobotoolkit-sdk`` wheel (beside
``xrtk pc-service``) and with xrtk's compat module (``xrtk sdk-run``)::

    python official_api_check.py EXPECTED.json [--timeout 30] [--out RESULT.json]
    xrtk sdk-run official_api_check.py EXPECTED.json [--timeout 30] [--out RESULT.json]

EXPECTED.json (written by tests/sdk_scripts/scenario.py) holds ``functions`` (each getter's name ->
the value it must return once the headset's messages arrived), ``device_id``, ``control_json`` and
``bytes_hex``. The flow: ``init()``; read all 36 getters until every value matches (a headset
streams the same messages over and over, and an SDK applies one message section by section, so a
read may see a message half applied) or ``--timeout`` seconds pass; check each value's type and
shape (lists of floats, bools, ints; 26 hand joints, 24 body joints, one row per tracker); send
``device_control_json(device_id, control_json)`` and ``send_bytes_to_device(device_id, bytes)``
(both must return 0; the caller checks the headset received them), and an invalid JSON, which must
raise RuntimeError; ``close()``. The result is one JSON object, ``{"ok": ..., "failed": [...],
"checks": {name: {"ok", "got", "expected"}}, ...}``, written to ``--out`` and printed as the
last line of stdout (the official module prints its own log lines to stdout too, without newlines:
read ``--out``). Exit code 0 when every check passed, 1 when one failed, 2 for bad arguments.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time

import xrobotoolkit_sdk as xrt

#: every getter of the official module -> the shape of its value
GETTERS = {
    "get_headset_pose": "floats:7",
    "get_left_controller_pose": "floats:7",
    "get_right_controller_pose": "floats:7",
    "get_left_trigger": "float",
    "get_right_trigger": "float",
    "get_left_grip": "float",
    "get_right_grip": "float",
    "get_left_menu_button": "bool",
    "get_right_menu_button": "bool",
    "get_left_axis": "floats:2",
    "get_right_axis": "floats:2",
    "get_left_axis_click": "bool",
    "get_right_axis_click": "bool",
    "get_X_button": "bool",
    "get_Y_button": "bool",
    "get_A_button": "bool",
    "get_B_button": "bool",
    "get_time_stamp_ns": "int",
    "get_left_hand_tracking_state": "rows:26x7",
    "get_right_hand_tracking_state": "rows:26x7",
    "get_left_hand_is_active": "int",
    "get_right_hand_is_active": "int",
    "is_body_data_available": "bool",
    "get_body_joints_pose": "rows:24x7",
    "get_body_joints_velocity": "rows:24x6",
    "get_body_joints_acceleration": "rows:24x6",
    "get_body_joints_timestamp": "ints:24",
    "get_body_timestamp_ns": "int",
    "num_motion_data_available": "int",
    "get_motion_tracker_pose": "rows:nx7",
    "get_motion_tracker_velocity": "rows:nx6",
    "get_motion_tracker_acceleration": "rows:nx6",
    "get_motion_tracker_serial_numbers": "strs:n",
    "get_motion_timestamp_ns": "int",
}
SENDERS = ("device_control_json", "send_bytes_to_device")
LIFECYCLE = ("init", "close")


def _is_float(v) -> bool:
    return isinstance(v, float)


def _is_int(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _close(a: float, b: float) -> bool:
    return math.isfinite(a) and abs(a - b) <= 1e-9 * max(1.0, abs(b))


def shape_problem(kind: str, value, n: int) -> str:
    """Why ``value`` does not have the shape ``kind`` (empty: it has); ``n`` is the tracker count."""
    if kind == "float":
        return "" if _is_float(value) else f"not a float: {type(value).__name__}"
    if kind == "bool":
        return "" if isinstance(value, bool) else f"not a bool: {type(value).__name__}"
    if kind == "int":
        return "" if _is_int(value) else f"not an int: {type(value).__name__}"
    what, _, dims = kind.partition(":")
    if not isinstance(value, list):
        return f"not a list: {type(value).__name__}"
    if what in ("floats", "ints", "strs"):
        count = n if dims == "n" else int(dims)
        ok = {"floats": _is_float, "ints": _is_int, "strs": lambda v: isinstance(v, str)}[what]
        if len(value) != count or not all(ok(v) for v in value):
            return f"expected a list of {count} {what}, got {value!r:.120}"
        return ""
    rows, width = dims.split("x")
    count = n if rows == "n" else int(rows)
    if len(value) != count:
        return f"expected {count} rows, got {len(value)}"
    for i, row in enumerate(value):
        if not isinstance(row, list) or len(row) != int(width) or not all(_is_float(v) for v in row):
            return f"row {i}: expected a list of {width} floats, got {row!r:.120}"
    return ""


def same(got, want) -> bool:
    """Equal values: floats within 1e-9 (relative above 1), everything else exactly, nested lists too."""
    if isinstance(want, bool) or isinstance(got, bool):
        return type(got) is type(want) and got == want
    if isinstance(want, float) or isinstance(got, float):
        return isinstance(got, (int, float)) and _close(float(got), float(want))
    if isinstance(want, list):
        return isinstance(got, list) and len(got) == len(want) and all(same(g, w) for g, w in zip(got, want))
    return got == want


def read_all() -> dict:
    return {name: getattr(xrt, name)() for name in GETTERS}


def check_values(values: dict, expected: dict) -> dict:
    n = expected.get("num_motion_data_available", 0)
    checks = {}
    for name, kind in GETTERS.items():
        got = values[name]
        if name not in expected:
            checks[name] = {"ok": False, "got": got, "expected": None, "problem": "no expected value"}
            continue
        problem = shape_problem(kind, got, n) or ("" if same(got, expected[name]) else "wrong value")
        checks[name] = {"ok": not problem, "got": got, "expected": expected[name], "problem": problem}
    return checks


def wait_for_values(expected: dict, timeout: float) -> tuple[dict, int]:
    """Reads until every getter matches or ``timeout`` s pass; (the last read's checks, reads)."""
    deadline = time.monotonic() + timeout
    reads = 0
    while True:
        checks = check_values(read_all(), expected)
        reads += 1
        if all(c["ok"] for c in checks.values()) or time.monotonic() >= deadline:
            return checks, reads
        time.sleep(0.02)  # the API is poll-only: nothing to wait on but the next read


def call(name: str, *args) -> dict:
    try:
        return {"returned": getattr(xrt, name)(*args)}
    except Exception as exc:  # noqa: BLE001 - the check reports whatever the module raises
        return {"raised": type(exc).__name__, "message": str(exc)[:200]}


def send_checks(exp: dict) -> dict:
    dev, blob = exp["device_id"], bytes.fromhex(exp["bytes_hex"])
    out = {}
    for name, args in (
        ("device_control_json", (dev, exp["control_json"])),
        ("send_bytes_to_device", (dev, blob)),
    ):
        r = call(name, *args)
        ok = "returned" in r and _is_int(r["returned"]) and r["returned"] == 0
        out[name] = {"ok": ok, "got": r, "expected": {"returned": 0}}
    r = call("device_control_json", dev, "{not json")
    out["device_control_json(invalid)"] = {
        "ok": r.get("raised") == "RuntimeError",
        "got": r,
        "expected": {"raised": "RuntimeError"},
    }
    return out


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="official_api_check.py", description=__doc__.splitlines()[0])
    ap.add_argument("expected", help="JSON file: functions, device_id, control_json, bytes_hex")
    ap.add_argument("--timeout", type=float, default=30.0, help="seconds to wait for the values (30)")
    ap.add_argument("--out", help="write the result JSON here too")
    args = ap.parse_args(argv)
    try:
        with open(args.expected, encoding="utf-8") as f:
            exp = json.load(f)
        functions = exp["functions"]
        missing = [k for k in ("device_id", "control_json", "bytes_hex") if k not in exp]
        if missing:
            raise KeyError(", ".join(missing))
    except (OSError, ValueError, KeyError, TypeError) as exc:
        print(
            f"official_api_check: cannot read {args.expected}: {type(exc).__name__}: {exc}", file=sys.stderr
        )
        return 2
    t0 = time.monotonic()
    xrt.init()
    try:
        checks, reads = wait_for_values(functions, args.timeout)
        checks.update(send_checks(exp))
    finally:
        xrt.close()
    failed = [name for name, c in checks.items() if not c["ok"]]
    result = {
        "ok": not failed,
        "failed": failed,
        "reads": reads,
        "seconds": round(time.monotonic() - t0, 3),
        "module": getattr(xrt, "__file__", None) or xrt.__name__,
        "functions_called": len(GETTERS) + len(SENDERS) + len(LIFECYCLE),
        "checks": checks,
    }
    text = json.dumps(result)
    if args.out:
        with open(args.out, "w", encoding="utf-8") as f:
            f.write(text)
    print("\n" + text, flush=True)
    return 0 if not failed else 1


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
