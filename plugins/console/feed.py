"""The control loop's side of the console: a latest-value slot filled once per tick, and a request queue.

:class:`Feed` is the loop's ``on_tick`` callback. Each call it runs the requests queued by the
console's thread (episode actions: the recorder's API then runs on the loop thread), then publishes
one frozen :class:`Tick` into ``feed.latest`` by a single attribute assignment: no lock, nothing the
reader could hold up. A tick copies only the command's joint vector (the loop reuses that object);
the robot state and the gate's tick input are new objects every tick that nobody modifies, so they
are handed over as they are. The control modes' goals (:class:`~xrtk.capabilities.ShowsTargets`)
are asked for only when the console wants a new picture (``want_targets``), at its rate.
"""

from __future__ import annotations

import collections
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from xrtk.capabilities import ShowsTargets
from xrtk.operator import TickInput
from xrtk.types import RobotState

log = logging.getLogger("xrtk.console")


@dataclass(frozen=True, slots=True)
class Tick:
    """What one tick left for the console (read-only; ``command`` is a copy)."""

    index: int  # the loop's tick count after this tick
    stamp_ns: int  # monotonic ns when published
    tick_ns: int  # how long the tick took (the loop's own measurement)
    state: RobotState | None
    tick_input: TickInput | None
    command: np.ndarray  # joint targets after the safety layer (NaN: no new target)
    base_velocity: np.ndarray | None
    estopped: bool
    targets: dict[str, np.ndarray] = field(default_factory=dict)  # the modes' goals (4x4), by name


class Feed:
    """``on_tick`` of a :class:`~xrtk.loop.ControlLoop`: publishes :attr:`latest`, runs queued requests."""

    def __init__(self, modes: list[Any]):
        self.modes = [m for m in modes if isinstance(m, ShowsTargets)]
        self.latest: Tick | None = None
        self.want_targets = False  # set by the console's thread; the next tick asks the modes
        self._requests: collections.deque[tuple[str, Callable[[], Any]]] = collections.deque()
        self._targets: dict[str, np.ndarray] = {}
        self._total_ns = 0
        self.failed_requests = 0

    def request(self, name: str, action: Callable[[], Any]) -> None:
        """Run ``action`` on the loop thread after the next tick (any thread may call this)."""
        self._requests.append((name, action))

    def __call__(self, loop: Any) -> None:
        while self._requests:
            name, action = self._requests.popleft()
            try:
                action()
            except Exception as exc:  # noqa: BLE001 - a console request must never stop the loop
                self.failed_requests += 1
                log.error("console: %s failed: %s", name, exc)
        total = loop.tick_hist.total_ns
        tick_ns, self._total_ns = total - self._total_ns, total
        if self.want_targets:
            self.want_targets = False
            self._targets = self._goals()
        cmd = loop.command
        base = cmd.base_velocity
        self.latest = Tick(
            loop.ticks,
            time.monotonic_ns(),
            tick_ns,
            loop.state,
            loop.tick_input,
            cmd.position.copy(),
            None if base is None else np.array(base, dtype=float),
            bool(loop.gate.estopped),
            self._targets,
        )

    def _goals(self) -> dict[str, np.ndarray]:
        out: dict[str, np.ndarray] = {}
        for m in self.modes:
            try:
                out.update(m.targets())
            except Exception as exc:  # noqa: BLE001 - a display query must never stop the loop
                log.debug("console: %s.targets() failed: %s", type(m).__name__, exc)
        return out
