"""``xrtk bench safety``: runs, gives the rows and the targets (no timing is asserted)."""

from __future__ import annotations

from types import SimpleNamespace

import pytest

from xrtk.errors import ConfigError
from xrtk.plugins import safety_bench


def test_bench_rows_and_deterministic_targets():
    result = safety_bench.run(SimpleNamespace(rounds=1, seconds=2.0))
    rows = {r["case"]: r for r in result["rows"]}
    assert set(rows) == {
        "apply, limiter off",
        "apply, limiter braking",
        "apply, limiter ruckig",
        "Ruckig.update alone (16 joints)",
    }
    for r in rows.values():
        assert r["median_us"] > 0 and r["p99_us"] >= r["median_us"] and r["vs_baseline"]
    ruckig, braking = rows["apply, limiter ruckig"], rows["apply, limiter braking"]
    assert ruckig["lag_mrad"] < 0.05 * braking["lag_mrad"]  # no lag; the braking curve trails
    assert braking["overshoot_mrad"] <= 1e-6 < ruckig["overshoot_mrad"]  # and the price of no lag
    assert ruckig["motion_dev_mrad"] < 0.5 * braking["motion_dev_mrad"]  # closer to the operator's motion
    notes = result["notes"]
    assert len(notes) == 3 and all(n.startswith("target: ") for n in notes)
    assert notes[1].endswith(": met") and notes[2].endswith(": met")  # lag and limits: not timing


@pytest.mark.parametrize("bad", [{"rounds": 0, "seconds": 2.0}, {"rounds": 1, "seconds": 1.0}])
def test_bench_arguments_are_checked(bad):
    with pytest.raises(ConfigError):
        safety_bench.run(SimpleNamespace(**bad))
