"""The operator gate: once per tick, the XR frame and its age become one frozen :class:`TickInput`.

It is the only place that decides whether the control modes may use this tick's frame:

* ``waiting``: no frame has ever arrived (not a fault: nothing is counted);
* ``stale``: the newest frame is older than ``max_xr_age_s``, or the source lost its headset after
  frames had arrived (the XR watchdog; counted once per loss as ``watchdog_holds``);
* ``estop``: the emergency stop is latched (its button latches it; it re-arms only after the e-stop
  button was released and the re-arm button is pressed with both grips open);
* ``ok``: the modes get the frame.

It also turns buttons into edge events (pressed / released this tick), computed from the newest
usable frame even while the e-stop is latched (so a recording can still be stopped), and never
from a stale one (a link drop is not a button release). ``reset`` is True on the tick the frame
stops being usable, so every mode drops its engagement and motion resumes only on a fresh clutch.

Age is ``clock() - frame.recv_ns`` on the monotonic clock (``time.monotonic_ns`` unless a test
injects one): sources stamp ``recv_ns`` from that same clock when a message arrives.

Lifetime: a TickInput is immutable and may be kept; the frame in it is the source's object, handed
to every tick until a newer one arrives, with read-only arrays (sources freeze them): nobody writes
into it, so a consumer that keeps data past the tick keeps the frame object itself.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from operator import attrgetter
from typing import Any

from xrtk.buttons import NAMES, SPELLINGS, Button
from xrtk.types import XRFrame

#: every button, in the order of ``SPELLINGS`` (left's NAMES, then right's)
ORDERED = tuple(Button.parse(s) for s in SPELLINGS)
ALL_BUTTONS = frozenset(ORDERED)
REASONS = ("ok", "waiting", "stale", "estop")
_NO_BUTTONS: frozenset[Button] = frozenset()
_READ = attrgetter(*NAMES)  # one controller's button values, in NAMES order (one C call)
_UP = (False,) * len(NAMES)  # a missing controller holds nothing


@dataclass(frozen=True, slots=True)
class TickInput:
    """What one tick may use of the operator's input."""

    frame: XRFrame | None  # what the control modes get (None: they write nothing, the robot holds)
    newest: XRFrame | None  # the newest frame received (the recorder keeps it even while holding)
    age_s: float  # age of ``newest`` (inf before the first frame)
    reason: str  # one of REASONS: why ``frame`` is None, or "ok"
    pressed: frozenset[Button] = frozenset()  # buttons that went down this tick
    released: frozenset[Button] = frozenset()  # buttons that went up this tick
    reset: bool = False  # the frame just stopped being usable: modes drop their engagement

    @property
    def estopped(self) -> bool:
        return self.reason == "estop"


@dataclass(frozen=True, slots=True)
class GateSettings:
    """The gate's part of the pipeline's ``safety:`` section."""

    enabled: bool = True
    max_xr_age_s: float = 0.1
    estop_button: Button | None = None
    rearm_button: Button | None = None


class OperatorGate:
    """Produces one :class:`TickInput` per :meth:`step`; counts watchdog holds and e-stops."""

    def __init__(self, settings: GateSettings, clock: Callable[[], int] = time.monotonic_ns):
        self.s = settings
        self.clock = clock
        self.estopped = False
        self._held = _NO_BUTTONS
        self._raw: tuple | None = (_UP, _UP)  # the button values _held was made from (None: recompute)
        self._forgot = False  # the next usable frame's buttons are a baseline, not edges
        self._usable = False
        self._seen_frame = False
        self._lost = False
        self._estop_request = False  # set from any thread (request_estop), applied by the next step()
        self._rearm_request = False
        self.counters = {
            "watchdog_holds": 0,
            "estops": 0,
            "estop_ticks": 0,
            "stale_ticks": 0,
            "waiting_ticks": 0,
        }

    @property
    def seen_frame(self) -> bool:
        """Whether any frame has arrived (before that, ticks are *waiting*)."""
        return self._seen_frame

    def age_s(self, frame: XRFrame | None) -> float:
        """Seconds since ``frame`` was received (inf for None)."""
        return float("inf") if frame is None else (self.clock() - frame.recv_ns) / 1e9

    def fresh(self, frame: XRFrame | None) -> bool:
        """Whether ``frame`` is young enough for the modes (any frame when the safety layer is off)."""
        return frame is not None and self._young(self.age_s(frame))

    def _young(self, age_s: float) -> bool:
        return not self.s.enabled or age_s <= self.s.max_xr_age_s

    def forget_buttons(self) -> None:
        """A new operator: the next usable frame's buttons are where they are, not presses or releases."""
        self._forgot, self._raw = True, None

    def request_estop(self) -> None:
        """Latch the e-stop at the next :meth:`step`, as the e-stop button does (safe from any thread:
        it only sets a flag; an operator console calls it)."""
        self._estop_request = True

    def request_rearm(self) -> None:
        """Re-arm at the next :meth:`step`, unless the e-stop button is held (safe from any thread).
        Motion resumes only on a fresh clutch: the tick that latched reset every mode."""
        self._rearm_request = True

    def _apply_requests(self) -> None:
        """Requests from other threads: a re-arm first, so an e-stop asked for at once wins."""
        if self._rearm_request:
            self._rearm_request = False
            if self.s.estop_button is None or self.s.estop_button not in self._held:
                self.estopped = False
        if self._estop_request:
            self._estop_request = False
            if not self.estopped:
                self.estopped = True
                self.counters["estops"] += 1

    def step(self, frame: XRFrame | None) -> TickInput:
        """The tick input for ``frame`` (the source's newest frame, or None)."""
        if self._estop_request or self._rearm_request:
            self._apply_requests()
        age = self.age_s(frame)
        if frame is None and not self._seen_frame:
            self.counters["waiting_ticks"] += 1
            return self._finish(None, frame, age, "waiting", _NO_BUTTONS, _NO_BUTTONS)
        self._seen_frame = True
        if frame is None or not self._young(age):
            self.counters["stale_ticks"] += 1
            if not self._lost:
                self._lost = True
                self.counters["watchdog_holds"] += 1
            return self._finish(None, frame, age, "stale", _NO_BUTTONS, _NO_BUTTONS)
        self._lost = False
        held, pressed, released = self._edges(frame)
        if self.s.enabled and self._update_estop(frame, held, pressed):
            self.counters["estop_ticks"] += 1
            return self._finish(None, frame, age, "estop", pressed, released)
        return self._finish(frame, frame, age, "ok", pressed, released)

    def _edges(self, frame: XRFrame) -> tuple[frozenset[Button], frozenset[Button], frozenset[Button]]:
        """(held, pressed, released) for a usable frame; cheap when no button changed (most ticks)."""
        left, right = frame.left, frame.right
        raw = (_UP if left is None else _READ(left), _UP if right is None else _READ(right))
        if raw == self._raw:
            return self._held, _NO_BUTTONS, _NO_BUTTONS
        held = frozenset(b for b, down in zip(ORDERED, raw[0] + raw[1]) if down)
        before = held if self._forgot else self._held
        self._held, self._raw, self._forgot = held, raw, False
        return held, held - before, before - held

    def _finish(
        self, usable: Any, newest: Any, age: float, reason: str, pressed: Any, released: Any
    ) -> TickInput:
        reset = self._usable and usable is None
        self._usable = usable is not None
        return TickInput(usable, newest, age, reason, pressed, released, reset)

    def _update_estop(self, frame: XRFrame, held: frozenset[Button], pressed: frozenset[Button]) -> bool:
        """Latch while the e-stop button is held; once it is released, a re-arm press with both grips open re-arms."""
        estop, rearm = self.s.estop_button, self.s.rearm_button
        if estop is not None and estop in held:
            if not self.estopped:
                self.estopped = True
                self.counters["estops"] += 1
            return True
        if not self.estopped:
            return False
        grips_open = all(c is None or c.grip < 0.5 for c in (frame.left, frame.right))
        if rearm is not None and rearm in pressed and grips_open:
            self.estopped = False
        return self.estopped

    def report(self) -> dict[str, Any]:
        return {**self.counters, "estopped": self.estopped}
