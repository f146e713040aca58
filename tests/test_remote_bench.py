"""``xrtk bench remote`` runs briefly on loopback and gives its rows and targets (no figure is asserted:
timing targets are the benchmark's business, not the tests')."""

from __future__ import annotations

import argparse
import json

import pytest

from xrtk.plugins.remote import bench


def _args(*argv: str) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    bench.add_arguments(parser)
    return parser.parse_args(list(argv))


def _check_rows(rows: list[dict]) -> None:
    for row in rows:
        assert {"case", "median_us", "p99_us", "vs_baseline"} <= row.keys()
        assert row["median_us"] > 0 and row["p99_us"] >= row["median_us"] and row["n"] >= 1
    json.dumps(rows)  # what --json writes


def test_the_fanout_and_video_cases_give_rows_and_a_target_line():
    result = bench.run(
        _args(
            "--cases", "fanout,video", "--frames", "30", "--subscribers", "1,2", "--video-seconds", "1",
            "--video-width", "320", "--video-height", "128",
        )
    )  # fmt: skip
    cases = [r["case"] for r in result["rows"]]
    assert cases[:2] == [
        "xr fan-out: publisher per frame, 1 subscriber",
        "xr fan-out: publisher per frame, 2 subscribers",
    ]
    assert any(c.startswith("video 320x128@30: local") for c in cases)
    assert any("forwarded" in c for c in cases)
    _check_rows(result["rows"])
    assert any(
        n.startswith("target: XR fan-out to 2 subscribers") and n.endswith(("(met)", "(MISSED)"))
        for n in result["notes"]
    )
    assert any(n.startswith("video forward added latency") for n in result["notes"])


def test_the_round_trip_case_drives_a_served_robot():
    result = bench.run(_args("--cases", "round-trip", "--commands", "30"))
    cases = [r["case"] for r in result["rows"]]
    assert cases == [
        "round trip: write -> applied -> state, one process",
        "round trip: write -> applied -> state, over Zenoh",
        "round trip: Zenoh echo alone (no robot, no serve loop)",
    ]
    _check_rows(result["rows"])
    (target,) = [n for n in result["notes"] if n.startswith("target: added round trip p99")]
    assert target.endswith(("(met)", "(MISSED)"))


@pytest.mark.parametrize(
    ("argv", "message"), [(["--cases", "fast"], "unknown case"), (["--subscribers", "0"], "1..16")]
)
def test_bad_options_are_refused_with_a_clear_line(argv, message, capsys):
    with pytest.raises(SystemExit):
        _args(*argv)
    assert message in capsys.readouterr().err
