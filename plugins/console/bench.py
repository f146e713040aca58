"""``xrtk bench console``: the control loop's tick time with the console open in a headless browser
vs without, in one run, and how soon an E-stop click latches the e-stop in the loop.

One loop runs the default pipeline (or ``--pipeline``) throughout. Segments rotate: without a
console (the loop's ``on_tick`` only collects tick times), with the console attached but no page,
and with one headless chromium page showing it (collected from the moment the page shows the robot,
so the page's start-up is not counted), round after round, so slow drift of a loaded machine falls
on every side alike. The middle case separates the console's own cost in the loop's process from
the browser's (a software-rendered page takes CPU from the loop on a 2-core machine). Targets: tick p99 with the page within 1.1x of without; E-stop click to latch <= 300 ms.
"""

from __future__ import annotations

import os
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from xrtk.hookspecs import Benchmark, hookimpl

P99_TARGET = 1.1
ESTOP_TARGET_MS = 300.0
#: generous: a software-rendered page on a loaded machine is slow to start and to answer
PAGE_TIMEOUT_MS = 180_000


PHASES = ("none", "console", "page")
CASES = {
    "none": "no console",
    "console": "console attached, no page open",
    "page": "console open in 1 headless page",
}


class _Ticks:
    """``on_tick`` collecting each tick's duration (the loop's own measurement) per phase while ``on``."""

    def __init__(self) -> None:
        self.on = False
        self.samples: dict[str, list[int]] = {p: [] for p in PHASES}
        self.phase = "none"
        self._total = 0

    def __call__(self, loop: Any) -> None:
        total = loop.tick_hist.total_ns
        dt, self._total = total - self._total, total
        if self.on:
            self.samples[self.phase].append(dt)


def _renice_browser(niceness: int) -> int:
    """Lower the priority of this process's chromium descendants (the page's renderer, GPU process);
    returns how many. The page stands for a second screen, often another computer."""
    children: dict[int, list[int]] = {}
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        children.setdefault(int(fields[1]), []).append(int(stat.parent.name))
    todo, n = [os.getpid()], 0
    while todo:
        for pid in children.get(todo.pop(), []):
            todo.append(pid)
            try:
                if "chrom" in Path(f"/proc/{pid}/comm").read_text():
                    os.setpriority(os.PRIO_PROCESS, pid, niceness)
                    n += 1
            except OSError:
                pass
    return n


def _row(case: str, ns: list[int], base_p99: float | None) -> dict[str, Any]:
    a = np.asarray(ns, float) / 1e3
    p99 = float(np.percentile(a, 99)) if a.size else float("nan")
    return {
        "case": case,
        "ticks": int(a.size),
        "median_us": round(float(np.median(a)), 1) if a.size else "-",
        "p99_us": round(p99, 1),
        "max_us": round(float(a.max()), 1) if a.size else "-",
        "vs_baseline": round(p99 / base_p99, 3) if base_p99 else 1.0,
    }


def _wait(cond: Any, timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > deadline:
            raise TimeoutError(f"bench console: timed out waiting for {what}")
        time.sleep(0.001)


def _estop_latency(console: Any, page: Any, clicks: int) -> tuple[list[float], list[float]]:
    """Per click on E-stop (a mouse click at the button, as a person makes it): seconds to the loop's
    gate latching, and the xrtk share of them (the console receiving it to the gate latching)."""
    gate, total, share = console.loop.gate, [], []
    for _ in range(clicks):
        box = page.get_by_role("button", name="E-stop", exact=True).bounding_box()
        t0 = time.monotonic_ns()
        page.mouse.click(box["x"] + box["width"] / 2, box["y"] + box["height"] / 2)
        _wait(lambda: gate.estopped, 60, "the e-stop")
        t1 = time.monotonic_ns()
        total.append((t1 - t0) / 1e9)
        share.append((t1 - console.last_action_ns["estop"]) / 1e9)
        page.get_by_role("button", name="Re-arm", exact=True).click()
        _wait(lambda: not gate.estopped, 60, "the re-arm")
    return total, share


def run(args: Any) -> dict[str, Any]:
    from xrtk.loop import ControlLoop
    from xrtk.pipeline import ConsoleSettings, build_pipeline, load_pipeline
    from xrtk.plugins.console.headless import launch
    from xrtk.plugins.console.server import Console
    from xrtk.stats import machine_description

    spec = load_pipeline(args.pipeline, args.overrides)
    ticks = _Ticks()
    loop = ControlLoop(build_pipeline(spec), on_tick=ticks)
    error: list[BaseException] = []

    def run_loop() -> None:
        try:
            loop.run(None, install_signals=False)
        except BaseException as exc:  # noqa: BLE001 - reported below
            error.append(exc)

    thread = threading.Thread(target=run_loop, name="bench-loop", daemon=True)
    thread.start()
    rounds = max(1, round(args.duration / (len(PHASES) * args.segment_s)))
    latency: list[float] = []
    share: list[float] = []
    try:
        _wait(lambda: loop.ticks > 0 or error, 60, "the loop's first tick")
        with launch() as browser:
            for k in range(rounds):
                for phase in PHASES:
                    console = page = None
                    if phase != "none":
                        console = Console(loop, ConsoleSettings(port=0))
                        url = console.start()
                    if phase == "page":
                        page = browser.new_page(viewport={"width": 1280, "height": 800})
                        page.set_default_timeout(PAGE_TIMEOUT_MS)
                        page.goto(url, wait_until="load", timeout=PAGE_TIMEOUT_MS)
                        page.wait_for_function(
                            "() => { const e = document.querySelector('[data-xrtk=ticks]'); return e && +e.textContent > 0 }",
                            timeout=PAGE_TIMEOUT_MS,
                        )
                        if args.browser_nice:
                            _renice_browser(args.browser_nice)
                    ticks.phase, ticks.on = phase, True
                    end = time.monotonic() + args.segment_s
                    _wait(
                        lambda end=end: time.monotonic() >= end or error, args.segment_s + 60, "the segment"
                    )
                    ticks.on = False
                    if page is not None and k == rounds - 1:
                        latency, share = _estop_latency(console, page, args.clicks)
                    if page is not None:
                        page.close()
                    if console is not None:
                        console.stop()
    finally:
        loop.stop("bench done")
        thread.join(60)
    if error:
        raise error[0]
    base = _row(CASES["none"], ticks.samples["none"], None)
    rows = [base] + [_row(CASES[p], ticks.samples[p], base["p99_us"]) for p in PHASES[1:]]
    page_row = rows[-1]
    lat_ms = np.asarray(latency) * 1e3
    for case, values in (("E-stop click -> latched", latency), ("  of which console -> latched", share)):
        ms = np.asarray(values) * 1e3
        if ms.size:
            rows.append(
                {
                    "case": f"{case} ({ms.size} clicks)",
                    "ticks": "-",
                    "median_us": round(float(np.median(ms)) * 1e3, 1),
                    "p99_us": round(float(np.percentile(ms, 99)) * 1e3, 1),
                    "max_us": round(float(ms.max()) * 1e3, 1),
                    "vs_baseline": "-",
                }
            )
    ratio = page_row["vs_baseline"]
    tick_ok = ratio <= P99_TARGET
    estop_ok = bool(lat_ms.size) and float(lat_ms.max()) <= ESTOP_TARGET_MS
    notes = [
        (
            f"pipeline {spec.name} at {spec.rate_hz:g} Hz; {rounds} round(s) of {len(PHASES)} segments of "
            f"{args.segment_s:g} s ({', '.join(CASES.values())}); browser niceness {args.browser_nice}"
        ),
        f"tick p99 with the page / without: {ratio:.2f}x (target <= {P99_TARGET}x) -> {'met' if tick_ok else 'missed'}",
        (
            f"E-stop click to latch: max {float(lat_ms.max()):.0f} ms (target <= {ESTOP_TARGET_MS:.0f} ms) -> "
            f"{'met' if estop_ok else 'missed'}"
            if lat_ms.size
            else "E-stop latency: not measured"
        ),
    ]
    return {
        "rows": rows,
        "columns": list(rows[0]),
        "notes": notes,
        "machine": machine_description(),
        "p99_ratio": ratio,
        "exit_code": 0 if tick_ok and estop_ok else 1,
    }


def add_arguments(p: Any) -> None:
    from xrtk.runcmd import add_set_argument

    p.add_argument("pipeline", nargs="?", help="pipeline to run (default: the default pipeline)")
    add_set_argument(p)
    p.add_argument(
        "--duration", type=float, default=60.0, help="seconds measured in all (half with the page)"
    )
    p.add_argument("--segment-s", type=float, default=10.0, dest="segment_s", help="length of one segment")
    p.add_argument("--clicks", type=int, default=5, help="E-stop clicks timed in the last page segment")
    p.add_argument(
        "--browser-nice",
        type=int,
        default=0,
        dest="browser_nice",
        help="run the page's chromium processes at this niceness (default 0: as the loop; a page on "
        "another computer takes nothing from the robot PC)",
    )


@hookimpl
def xrtk_benchmarks() -> list[Benchmark]:
    return [
        Benchmark(
            "console",
            "control loop p99 tick time with the operator console open in a headless browser vs without; E-stop click latency",
            run,
            add_arguments,
        )
    ]
