"""``xrtk bench webxr``'s table and verdicts from given latencies (the run itself needs a browser and a
minute or more: the benchmark is run by hand, docs/benchmarks.md), and its options."""

from __future__ import annotations

import numpy as np
import pytest

from xrtk.devices.webxr import bench


def results(track_web_ms, track_app_ms, drawn_ms, decoded_app_ms):
    ns = lambda ms: np.asarray(ms, dtype=float).astype(np.int64) * 1_000_000  # noqa: E731
    web = {"codec": "h264", "decoded": 10, "drawnXR": 10, "notDrawn": 0, "errors": 0}
    return {
        "tracking_webxr": {"latency_ns": ns(track_web_ms)},
        "tracking_app": {"latency_ns": ns(track_app_ms)},
        "video_webxr": {
            "drawn_ns": ns(drawn_ms),
            "decoded_ns": ns(drawn_ms) // 2,
            "received_ns": ns(drawn_ms) // 4,
            "page": web,
        },
        "video_app": {"decoded_ns": ns(decoded_app_ms)},
    }


def test_rows_have_the_benchmark_columns_and_the_ratios():
    rows, notes = bench.rows_and_notes(results([1] * 99 + [2], [1] * 100, [12] * 100, [8] * 100))
    assert [set(r) >= {"case", "median_us", "p99_us", "vs_baseline"} for r in rows] == [True] * len(rows)
    web, app = rows[0], rows[1]
    assert web["median_us"] == 1000 and app["vs_baseline"] == ""
    assert rows[2]["vs_baseline"] == 1.5 and rows[2]["n"] == 100
    assert notes[0].startswith("target tracking p99 <= 3000 us: met")
    assert "met (1.5x at the median)" in notes[1]


def test_missed_targets_say_so():
    _, notes = bench.rows_and_notes(results([1] * 90 + [5] * 10, [1] * 100, [13] * 100, [8] * 100))
    assert "MISSED" in notes[0] and "(5000.0 us)" in notes[0]
    assert "MISSED (1.625x at the median)" in notes[1]


@pytest.mark.parametrize("bad", [["--frames", "5"], ["--seconds", "-1"]])
def test_bad_options_are_one_line_errors(bad, capsys):
    from xrtk.cli import main

    with pytest.raises(SystemExit) as exc:
        main(["bench", "webxr", *bad])
    assert exc.value.code == 2
    assert bad[0] in capsys.readouterr().err
