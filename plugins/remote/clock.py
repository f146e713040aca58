"""The other side's clock: how old a stamp taken on another machine is, on this machine's clock.

Every stamp in xrtk is ``time.monotonic_ns()`` of the process that took it; two machines' monotonic
clocks share no origin (and two processes on one machine do, which this module does not assume).
A receiver therefore measures the offset between the sender's clock and its own, NTP-style, over the
Zenoh link itself:

* the sender answers queries on ``KEY/clock`` (:class:`ClockServer`) with its clock reading ``t2``
  (and its publisher id);
* the receiver (:class:`ClockProbe`) stamps ``t1`` before the query and ``t3`` when the reply
  arrives, every ``period_s``.

The reply was stamped somewhere between ``t1`` and ``t3`` on our clock, so the offset
``theta = sender_clock - our_clock`` lies in ``[t2 - t3, t2 - t1]`` (:class:`LinkClock`). The samples of
a short window (``window`` probes: the two clocks drift apart by tens of ppm, so a window of a few
seconds drifts by well under 0.1 ms) are intersected: ``theta`` in ``[max(t2 - t3), min(t2 - t1)]``.

A sender's stamp ``s`` becomes ``s - theta_hi`` on our clock (:meth:`LinkClock.to_local`), the
*earliest* moment it can have been, so an age computed from it is never younger than the true age:
the watchdog errs on the side of holding. It is older than the truth by at most the width of the
interval (:attr:`LinkClock.uncertainty_ns`, at most the shortest round trip of the window: about
0.1 ms on loopback, 1-3 ms over Wi-Fi). Until the first reply arrives the receiver knows nothing
(:attr:`LinkClock.synced` is False) and must not call anything fresh.
"""

from __future__ import annotations

import collections
import logging
import threading
import time
from collections.abc import Callable
from typing import Any

from xrtk.plugins.remote.schema import Codec, Message, Stamper
from xrtk.plugins.remote.session import undeclare_all

log = logging.getLogger("xrtk.remote.clock")

Clock = Callable[[], int]


class ClockReply(Message, tag="clock"):
    """What a :class:`ClockServer` answers: the envelope's ``sender`` is the publisher's id (the one its
    frames carry), ``now_ns`` its clock reading."""

    now_ns: int


class LinkClock:
    """The offset interval between one sender's clock and ours, from the probes of a window."""

    def __init__(self, window: int = 8):
        self._samples: collections.deque[tuple[int, int]] = collections.deque(maxlen=max(1, window))
        self.rtt_ns = 0  # round trip of the newest sample
        self.min_rtt_ns = 0  # shortest round trip of the window
        self.samples = 0

    def add(self, t1: int, t2: int, t3: int) -> bool:
        """One probe: sent at ``t1`` and answered at ``t3`` (our clock), stamped ``t2`` by the sender.
        A reply before its query (``t3 < t1``) is refused (False)."""
        if t3 < t1:
            return False
        self._samples.append((t2 - t3, t2 - t1))
        self.rtt_ns = t3 - t1
        self.min_rtt_ns = min(hi - lo for lo, hi in self._samples)
        self.samples += 1
        return True

    @property
    def synced(self) -> bool:
        return bool(self._samples)

    @property
    def interval_ns(self) -> tuple[int, int]:
        """(lo, hi) bounds of ``sender_clock - our_clock``; the intersection of the window's samples
        (when drift made it empty, the newest sample alone)."""
        lo = max(s[0] for s in self._samples)
        hi = min(s[1] for s in self._samples)
        return (lo, hi) if lo <= hi else self._samples[-1]

    @property
    def uncertainty_ns(self) -> int:
        """How much older than the truth an age computed by :meth:`to_local` may be."""
        lo, hi = self.interval_ns
        return hi - lo

    def to_local(self, remote_ns: int) -> int:
        """The sender's stamp ``remote_ns`` on our clock, the earliest it can have been (ages from it
        are never too young). Requires :attr:`synced`."""
        return remote_ns - self.interval_ns[1]

    def summary(self) -> dict[str, Any]:
        if not self.synced:
            return {"synced": False, "samples": self.samples}
        lo, hi = self.interval_ns
        return {
            "synced": True,
            "samples": self.samples,
            "offset_us": round((lo + hi) / 2e3, 1),
            "uncertainty_us": round((hi - lo) / 1e3, 1),
            "rtt_us": round(self.rtt_ns / 1e3, 1),
        }


class ClockServer:
    """Answers clock probes on ``key`` with ``(publisher, clock())`` (the sender side)."""

    def __init__(self, session: Any, key: str, stamper: Stamper, clock: Clock = time.monotonic_ns):
        self._stamper = stamper
        self._clock = clock
        self._codec = Codec(ClockReply, name=key)
        self._queryable = session.declare_queryable(key, self._answer)
        self.key = key

    def _answer(self, query: Any) -> None:
        try:
            reply = self._stamper.stamp(ClockReply(now_ns=self._clock()))
            query.reply(query.key_expr, self._codec.encode(reply))
        except Exception as exc:  # noqa: BLE001 - a probe that cannot be answered is the prober's loss
            log.debug("clock reply on %s failed: %s", self.key, exc)

    def undeclare(self) -> None:
        q, self._queryable = self._queryable, None
        undeclare_all([q])


class ClockProbe:
    """Probes the senders on ``key`` every ``period_s`` from its own thread (once :meth:`start` ed);
    one :class:`LinkClock` per publisher id (:meth:`clock`)."""

    def __init__(
        self,
        session: Any,
        key: str,
        clock: Clock = time.monotonic_ns,
        period_s: float = 0.5,
        window: int = 8,
        timeout_s: float = 1.0,
    ):
        self._session = session
        self.key = key
        self._clock = clock
        self.period_s = period_s
        self.timeout_s = timeout_s
        self._window = window
        self._clocks: dict[str, LinkClock] = {}
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._synced = threading.Condition(self._lock)
        self.probes = 0
        self._codec = Codec(ClockReply, name=key)
        self._thread = threading.Thread(target=self._run, name=f"xrtk-clock-{key}", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def clock(self, publisher: str) -> LinkClock | None:
        """The link clock of ``publisher`` (None before its first reply)."""
        return self._clocks.get(publisher)

    def wait_synced(self, publisher: str, timeout_s: float) -> bool:
        """Block until ``publisher`` answered a probe (for tests and start-up), at most ``timeout_s``."""
        with self._synced:
            return self._synced.wait_for(lambda: publisher in self._clocks, timeout_s)

    def probe(self) -> int:
        """One probe round (blocking up to ``timeout_s``); returns the replies accepted."""
        self.probes += 1
        t1 = self._clock()
        accepted = 0
        try:
            replies = self._session.get(self.key, timeout=self.timeout_s)
            for reply in replies:
                t3 = self._clock()
                accepted += self._accept(reply, t1, t3)
        except Exception as exc:  # noqa: BLE001 - a session closing under us ends the probing
            if not self._stop.is_set():
                log.debug("clock probe on %s failed: %s", self.key, exc)
        return accepted

    def _accept(self, reply: Any, t1: int, t3: int) -> int:
        ok = reply.ok  # None for an error reply
        r = None if ok is None else self._codec.decode(ok.payload.to_bytes())
        return int(isinstance(r, ClockReply) and self.add(r.sender, t1, r.now_ns, t3))

    def add(self, publisher: str, t1: int, t2: int, t3: int) -> bool:
        """One probe of ``publisher`` (see :meth:`LinkClock.add`); what :meth:`probe` does with a reply."""
        with self._synced:
            lc = self._clocks.get(publisher)
            if lc is None:
                if len(self._clocks) >= 64:  # bounded: forget the oldest publisher
                    self._clocks.pop(next(iter(self._clocks)))
                lc = self._clocks[publisher] = LinkClock(self._window)
            added = lc.add(t1, t2, t3)
            self._synced.notify_all()
        return added

    def _run(self) -> None:
        while not self._stop.is_set():
            self.probe()
            self._stop.wait(self.period_s)

    def undeclare(self) -> None:
        """Stop probing (the probe thread ends)."""
        self._stop.set()
        if self._thread.is_alive() and threading.current_thread() is not self._thread:
            self._thread.join(timeout=self.timeout_s + 1.0)

    def summary(self) -> dict[str, Any]:
        with self._lock:
            clocks = {p: c.summary() for p, c in self._clocks.items()}
        return {"probes": self.probes, "replies": self._codec.report(), "publishers": clocks}


class SenderFollower:
    """Follows one sender on a key at a time: messages of another sender are refused until the current
    one was silent for ``switch_after_s`` (then the newcomer is followed: a restarted publisher gets a
    new id), and of the followed sender only ever newer ``seq`` are accepted."""

    def __init__(self, switch_after_s: float):
        self.switch_after_ns = int(switch_after_s * 1e9)
        self.sender = ""
        self.last_seq = 0
        self._seen_ns = 0

    def check(self, sender: str, seq: int, now_ns: int) -> str:
        """'' when the message may be taken (call :meth:`accepted` once it is), else why not:
        ``other_publisher`` or ``stale``. A switch to a new sender returns '' and resets ``last_seq``."""
        if sender != self.sender:
            if self.sender and now_ns - self._seen_ns <= self.switch_after_ns:
                return "other_publisher"
            if self.sender:
                log.info("sender %s replaces %s", sender, self.sender)
            self.sender, self.last_seq = sender, 0
        if seq <= self.last_seq:
            return "stale"
        return ""

    def accepted(self, seq: int, now_ns: int) -> None:
        self.last_seq, self._seen_ns = seq, now_ns


class LinkReceiver:
    """What the receiving ends of the link share (the ``remote`` XR and video sources): a subscriber on
    ``key`` whose payloads go to :meth:`receive` with their arrival time, a :class:`ClockProbe` on
    ``key/clock``, and the pipeline's shared session (``connect``) or the caller's (``attach``).
    Subclasses set the annotated attributes in their constructor."""

    key: str
    drops: Any  # KindCounter
    settings: Any  # with clock_period_s
    _zenoh: Any  # ZenohSettings
    _ctx: Any  # BuildContext | None
    _clock: Clock
    probe: ClockProbe | None = None
    _session: Any = None
    _subscriber: Any = None

    def connect(self) -> None:
        from xrtk.plugins.remote import session as zs

        self._session = zs.shared_session(self._zenoh, zs.base_dir(self._ctx))
        try:
            self.attach(self._session)
        except BaseException:
            self.close()  # a device whose connect() failed is never closed by the loop
            raise
        log.info("%s: receiving %s (%s)", type(self).__name__, self.key, self._zenoh.endpoints())

    def attach(self, session: Any) -> None:
        """Start receiving on ``session`` (which the caller keeps open)."""
        period = self.settings.clock_period_s
        self.probe = ClockProbe(session, f"{self.key}/clock", self._clock, period)
        self.probe.start()
        self._subscriber = session.declare_subscriber(self.key, self._on_sample)

    def _on_sample(self, sample: Any) -> None:
        try:
            self.receive(sample.payload.to_bytes(), self._clock())
        except Exception as exc:  # noqa: BLE001 - one bad message must not stop the subscriber
            self.drops.add("internal_error", f"{type(exc).__name__}: {exc}", exc_info=exc)

    def receive(self, payload: bytes, now_ns: int) -> Any:
        raise NotImplementedError

    def close(self) -> None:
        from xrtk.plugins.remote import session as zs

        sub, probe, self._subscriber, self.probe = self._subscriber, self.probe, None, None
        undeclare_all([sub, probe])  # None ones are skipped
        session, self._session = self._session, None
        zs.release_session(session)
