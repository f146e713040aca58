"""`xrtk bench control` runs end to end on tiny sizes (no timing is asserted: only that it works)."""

from __future__ import annotations

import argparse

from xrtk.plugins.ik.bench import add_arguments, run


def test_bench_control_smoke():
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    result = run(parser.parse_args(["--ticks", "40", "--rounds", "1", "--hand-frames", "25", "--no-dex"]))
    cases = [r["case"] for r in result["rows"]]
    assert "arms: placo called directly (baseline)" in cases and "arms: arm-ik backend placo" in cases
    assert any(c.startswith("hand vector: fast") for c in cases)
    for row in result["rows"]:
        assert row["median_us"] > 0 and row["p99_us"] >= row["median_us"]
        if row["case"].startswith("arms"):
            assert float(row["error"].split()[0]) < 1.0  # mm: every backend tracked the recorded targets
    assert result["columns"][0] == "case" and result["machine"]
