"""The Playwright driver (a node process) runs with libuv's io_uring off (plugins/console/headless.py)."""

from __future__ import annotations

import os
from pathlib import Path

import browser


def _children(pid: int) -> list[int]:
    out = []
    for task in Path(f"/proc/{pid}/task").iterdir():
        kids = (task / "children").read_text().split()
        out += [int(k) for k in kids]
    return out


def test_the_driver_runs_without_io_uring():
    with browser.launch():
        drivers = [c for c in _children(os.getpid()) if b"node" in Path(f"/proc/{c}/cmdline").read_bytes()]
        assert drivers, "no Playwright driver among this process's children"
        env = Path(f"/proc/{drivers[0]}/environ").read_bytes().split(b"\0")
        assert b"UV_USE_IO_URING=0" in env
