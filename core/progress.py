"""Progress for long commands: the title at once, then a bar on a terminal or plain lines otherwise.

Usage::

    with Progress("xrtk bench record", total=4, unit="segment") as bar:
        for seg in segments:
            run(seg)
            bar.advance(note=f"{seg.name} done")

On a TTY the bar redraws one line in place (carriage return); on a pipe or file it prints one
plain line per step, at most every ``min_interval_s``, so logs stay readable. Output goes to
stderr so ``--json`` output on stdout stays clean.
"""

from __future__ import annotations

import sys
import time
from typing import IO

from typing_extensions import Self


class Progress:
    """A minimal progress reporter (no dependency): ``advance()`` per step, ``note()`` for text."""

    def __init__(
        self,
        title: str,
        total: int | None = None,
        unit: str = "step",
        stream: IO[str] | None = None,
        min_interval_s: float = 1.0,
        clock=time.monotonic,
    ):
        self.title = title
        self.total = total
        self.unit = unit
        self.stream = stream if stream is not None else sys.stderr
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self.done = 0
        self.min_interval_s = min_interval_s
        self._clock = clock
        self._t0 = clock()
        self._last_line = float("-inf")
        self._drawn = False

    def __enter__(self) -> Self:
        self._write(f"{self.title} ...\n")
        return self

    def __exit__(self, *exc: object) -> None:
        if self.tty and self._drawn:
            self._write("\n")

    def advance(self, n: int = 1, note: str = "") -> None:
        """Record ``n`` more steps done and show it."""
        self.done += n
        self._show(note, force=self.total is not None and self.done >= self.total)

    def note(self, text: str) -> None:
        """Show a status text without advancing (rate-limited on a pipe)."""
        self._show(text, force=False)

    def _show(self, note: str, force: bool) -> None:
        now = self._clock()
        elapsed = now - self._t0
        if self.tty:
            self._write("\r" + self._line(elapsed, note, bar=True) + "\x1b[K")
            self._drawn = True
            return
        if force or now - self._last_line >= self.min_interval_s:
            self._last_line = now
            self._write(self._line(elapsed, note, bar=False) + "\n")

    def _line(self, elapsed: float, note: str, bar: bool) -> str:
        if self.total:
            frac = min(1.0, self.done / self.total)
            count = f"{self.done}/{self.total} {self.unit}s"
            head = f"[{'#' * int(frac * 20):<20}] {count}" if bar else f"  {count} ({frac:.0%})"
        else:
            head = f"  {self.done} {self.unit}s"
        tail = f" - {note}" if note else ""
        return f"{head}, {elapsed:.0f} s{tail}"

    def _write(self, text: str) -> None:
        try:
            self.stream.write(text)
            self.stream.flush()
        except (BrokenPipeError, ValueError):  # a closed pipe or stream must not end the command
            pass
