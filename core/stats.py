"""Latency histograms with bounded memory, for per-stage timing in the loop and benchmarks."""

from __future__ import annotations

import math
import os
import platform
import threading

import numpy as np


def machine_description() -> str:
    """CPU model, core count, OS and Python version, for benchmark reports."""
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as fh:
            for line in fh:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    return f"{cpu}, {os.cpu_count()} cores, {platform.system()} {platform.release()}, Python {platform.python_version()}"


class LatencyHistogram:
    """Log-spaced histogram of durations in nanoseconds (100 ns .. 100 s, ~2 % bucket width).

    ``add`` costs a list append (a tenth of a microsecond: it runs several times per control tick);
    the samples are binned in batches of :attr:`BATCH` (vectorised) and whenever a figure is read.
    Percentiles are accurate to a bucket's width. Memory is fixed whatever the run length.
    ``counts``, ``count``, ``total_ns`` and ``max_ns`` read (and assign) the binned figures, so
    histograms merge by adding them.
    """

    LO_NS = 100.0
    HI_NS = 100e9
    PER_DECADE = 120
    BATCH = 512

    def __init__(self) -> None:
        self._n_buckets = int(math.log10(self.HI_NS / self.LO_NS) * self.PER_DECADE) + 2
        self._counts = np.zeros(self._n_buckets, dtype=np.int64)
        self._count = 0
        self._total_ns = 0
        self._max_ns = 0
        self._pending: list[float] = []
        self._binning = threading.Lock()
        self._scale = self.PER_DECADE / math.log(10.0)
        self._log_lo = math.log(self.LO_NS)

    def add(self, ns: float) -> None:
        p = self._pending
        p.append(ns)
        if len(p) >= self.BATCH:
            self._bin()

    def _bin(self) -> None:
        """Move the pending samples into the buckets (a sample added meanwhile, from another thread,
        stays pending: only the first ``n`` are taken and deleted)."""
        with self._binning:
            p = self._pending
            n = len(p)
            if not n:
                return
            a = np.array(p[:n], dtype=float)
            del p[:n]
            i = (np.log(np.maximum(a, self.LO_NS)) - self._log_lo) * self._scale + 1
            i = np.where(a <= self.LO_NS, 0, np.minimum(i.astype(np.int64), self._n_buckets - 1))
            self._counts += np.bincount(i, minlength=self._n_buckets)
            self._count += n
            self._total_ns += int(a.astype(np.int64).sum())
            self._max_ns = max(self._max_ns, int(a.max()))

    def _binned(self, name: str) -> int:
        if self._pending:
            self._bin()
        return getattr(self, name)

    def _set(self, name: str, value: int) -> None:
        if self._pending:
            self._bin()
        setattr(self, name, value)

    count = property(lambda self: self._binned("_count"), lambda self, v: self._set("_count", v))
    total_ns = property(lambda self: self._binned("_total_ns"), lambda self, v: self._set("_total_ns", v))
    max_ns = property(lambda self: self._binned("_max_ns"), lambda self, v: self._set("_max_ns", v))

    @property
    def counts(self) -> np.ndarray:
        """Samples per bucket (a copy; assigning sets them, so ``h.counts += other.counts`` merges)."""
        if self._pending:
            self._bin()
        return self._counts.copy()

    @counts.setter
    def counts(self, value: np.ndarray) -> None:
        if len(value) != self._n_buckets:
            raise ValueError(f"counts: expected {self._n_buckets} buckets, got {len(value)}")
        if self._pending:
            self._bin()
        self._counts = np.array(value, dtype=np.int64)

    def _edge(self, i: int) -> float:
        return self.LO_NS * 10 ** ((i - 0.5) / self.PER_DECADE) if i > 0 else self.LO_NS

    def percentile(self, q: float) -> float:
        """The q-th percentile (0..100) in ns (bucket midpoint); 0 when empty."""
        if self.count == 0:
            return 0.0
        target = q / 100.0 * self.count
        c = np.cumsum(self.counts)
        i = int(np.searchsorted(c, max(target, 1), side="left"))
        return min(self._edge(i), float(self.max_ns)) if i > 0 else self.LO_NS

    def summary_us(self) -> dict[str, float]:
        if not self.count:
            return {"count": 0, "mean_us": 0.0, "p50_us": 0.0, "p99_us": 0.0, "max_us": 0.0}
        return {
            "count": self.count,
            "mean_us": round(self.total_ns / self.count / 1e3, 2),
            "p50_us": round(self.percentile(50) / 1e3, 2),
            "p99_us": round(self.percentile(99) / 1e3, 2),
            "max_us": round(self.max_ns / 1e3, 2),
        }


def percentiles_us(samples_ns: list[int] | np.ndarray) -> dict[str, float]:
    """Exact median/p99/mean of a sample list in microseconds (for benchmarks)."""
    a = np.asarray(samples_ns, dtype=float) / 1e3
    if a.size == 0:
        return {"n": 0, "median_us": 0.0, "p99_us": 0.0, "mean_us": 0.0}
    return {
        "n": int(a.size),
        "median_us": round(float(np.median(a)), 2),
        "p99_us": round(float(np.percentile(a, 99)), 2),
        "mean_us": round(float(a.mean()), 2),
    }


def format_table(
    rows: list[dict],
    columns: list[str] | None = None,
    max_width: int | None = None,
    wrap: tuple[str, ...] = (),
) -> str:
    """A plain-text table of dict rows (for benchmark and summary output).

    With ``max_width``, the ``wrap`` columns (default: the last) wrap onto continuation lines so that
    every line fits, the widest narrowed first, none below 12 characters.
    """
    import itertools
    import textwrap

    if not rows:
        return "(no rows)"
    columns = columns or list(dict.fromkeys(k for r in rows for k in r))
    cells = [[str(r.get(c, "")) for c in columns] for r in rows]
    widths = [max(len(c), *(len(row[i]) for row in cells)) for i, c in enumerate(columns)]
    flexible = [i for i, c in enumerate(columns) if c in wrap] or [len(columns) - 1]
    while max_width is not None and sum(widths) + 2 * (len(widths) - 1) > max_width:
        i = max(flexible, key=lambda j: widths[j])
        if widths[i] <= max(12, len(columns[i])):
            break
        widths[i] -= 1

    def lines(row: list[str]) -> list[str]:
        parts = [textwrap.wrap(v, w) if len(v) > w else [v] for v, w in zip(row, widths)]
        return [
            "  ".join(v.ljust(w) for v, w in zip(vals, widths)).rstrip()
            for vals in itertools.zip_longest(*parts, fillvalue="")
        ]

    sep = "  ".join("-" * w for w in widths)
    return "\n".join([*lines(list(columns)), sep, *(ln for row in cells for ln in lines(row))])
