"""LatencyHistogram: fixed memory, percentiles within a bucket of the exact ones."""

from __future__ import annotations

import numpy as np
import pytest

from xrtk.stats import LatencyHistogram


def test_percentiles_within_a_bucket_of_the_exact_ones():
    rng = np.random.default_rng(8)
    samples = rng.lognormal(np.log(200e3), 0.6, size=5000)  # ns, around 200 us
    h = LatencyHistogram()
    for s in samples:
        h.add(float(s))
    assert h.count == len(samples) and h.max_ns == int(samples.max())
    for q in (50, 90, 99):
        assert h.percentile(q) == pytest.approx(np.percentile(samples, q), rel=0.03)
    assert len(h.counts) == h._n_buckets  # memory is fixed whatever the run length


def test_extremes_land_in_the_end_buckets():
    h = LatencyHistogram()
    for ns in (0, 50, 1e12):
        h.add(ns)
    assert h.counts[0] == 2 and h.counts[-1] == 1
    assert h.summary_us()["max_us"] == pytest.approx(1e9)


def test_histograms_merge_by_adding_counts():
    """What a benchmark merging runs does (plugins/lerobot/bench.py): the counts add bucket by bucket."""
    a, b = LatencyHistogram(), LatencyHistogram()
    for ns in (1e4, 2e4, 3e4):
        a.add(ns)
    for ns in (1e6, 2e6):
        b.add(ns)
    a.counts += b.counts
    a.count += b.count
    a.max_ns = max(a.max_ns, b.max_ns)
    assert a.counts.sum() == a.count == 5 and a.percentile(100) == pytest.approx(2e6, rel=0.03)
    with pytest.raises(ValueError, match="buckets"):
        a.counts = np.zeros(3)
