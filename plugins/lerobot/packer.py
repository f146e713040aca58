"""The packer thread: the clock's items become rows and ring slots for the writer process.

For each :class:`~.clock.GridFrames` item it packs state, action and the XR stream into a row
(:mod:`.features`), counts tracking loss and XR data that cannot be stored, copies the camera
images into a shared-memory ring slot (numpy copies release the GIL) and sends the slot's number
(:class:`~.messages.Frame`); a full ring means the row goes alone and the images are dropped
(:class:`~.messages.FrameWithoutImages`, counted).

It owns the writer client: it starts a new writer process when one dies (its episode is lost,
earlier ones are committed), configures it once the camera sizes are known, and tallies its replies
(episodes saved, discarded, interrupted; the counters of the saved ones). Failures end at most the
episode in progress: they are reported to the :class:`~.clock.EpisodeClock`, which ends the loop's
side and stops recording when they repeat.
"""

from __future__ import annotations

import collections
import logging
import queue
import threading
import time
from dataclasses import dataclass, field
from typing import IO, Any

import numpy as np

from xrtk.errors import DeviceError
from xrtk.interfaces import RecordSample
from xrtk.plugins.lerobot import features as feat
from xrtk.plugins.lerobot import layout
from xrtk.plugins.lerobot import messages as m
from xrtk.plugins.lerobot.client import WriterClient, WriterGone, lock_folder, release_lock
from xrtk.plugins.lerobot.clock import Begin, DiscardEpisode, EndEpisode, EpisodeClock, GridFrames, Shutdown
from xrtk.plugins.lerobot.controls import ProgressLine
from xrtk.plugins.lerobot.target import DatasetTarget, Opened
from xrtk.types import INPUT_HANDS

log = logging.getLogger("xrtk.recorder")

STALL_S = 30.0  # close(): the writer is stopped after this long without progress


class PolledQueue:
    """A FIFO whose ``put`` never wakes a thread; the consumer polls, right after the control ticks.

    Waking the packer from the control thread (``queue.SimpleQueue``) let it preempt the tick and
    made ``add()`` p99 several times longer on a 2-core machine. Instead the consumer sleeps until
    just after the next expected ``add()`` (the last stage of a tick: the tick is over by then),
    so packing, and the encoding it triggers, run in the gap between ticks.
    """

    def __init__(self, period_ns: int, after_ns: int = 300_000):
        self._d: collections.deque = collections.deque()
        self.period_ns = max(1, int(period_ns))
        self.after_ns = after_ns
        self.last_put_ns = 0  # monotonic ns of the last add() (written by the control thread)

    def put(self, item: Any) -> None:
        self._d.append(item)

    def qsize(self) -> int:
        return len(self._d)

    def get(self, timeout: float) -> Any:
        deadline = time.monotonic_ns() + int(timeout * 1e9)
        while True:
            try:
                return self._d.popleft()
            except IndexError:
                pass
            now = time.monotonic_ns()
            if now >= deadline:
                raise queue.Empty
            last = self.last_put_ns
            if last and now - last < 10 * self.period_ns:
                wake = last + ((now - last) // self.period_ns + 1) * self.period_ns + self.after_ns
            else:
                wake = now + 5_000_000
            time.sleep(max(0.0, min(wake, deadline) - now) / 1e9)


def new_counters() -> dict[str, int]:
    return dict.fromkeys(layout.COUNTERS, 0)


@dataclass
class PackerEpisode:
    """The packer's view of the episode it is handing to the writer."""

    gen: int = 0  # the clock's number for the episode (queue items and writer replies carry it)
    skip: bool = True  # no episode to feed (none yet, or it ended early): its remaining items are dropped
    counters: dict[str, int] = field(default_factory=new_counters)
    frames: int = 0


class Packer:
    """Packs samples for the writer process and keeps it running (see the module docstring)."""

    def __init__(self, target: DatasetTarget, clock: EpisodeClock, inbox: PolledQueue, ui: ProgressLine):
        self.target, self.clock, self.inbox, self.ui = target, clock, inbox, ui
        s = target.s
        self.record_body, self.tracking_timeout_s = s.record_body, s.tracking_timeout_s
        self.min_frames, self.ring_slots = s.min_frames, s.queue_frames
        self.episode = PackerEpisode()
        self.client: WriterClient | None = None
        self.shapes: list[tuple[int, int]] | None = None
        self.layout: Any = None  # the writer's RowLayout once configured
        self.thread: threading.Thread | None = None
        self.closing = False
        self.frames_sent = 0  # GridFrames items handled (ever)
        self.writer_episode: int | None = None  # the episode the writer holds (recording or committing)
        self.writer_gen: int | None = None  # the recorder's number of that episode
        self.episode_index = 0  # of the episode in progress, or the next one
        self.rows_known = 0  # episodes in the dataset as far as the writer's replies tell
        self.current_task = ""
        self.totals: dict[str, int] = {
            "episodes_saved": 0,
            "frames_saved": 0,
            "episodes_discarded": 0,
            "episodes_interrupted": 0,
            **new_counters(),
        }
        self.saved: list[m.Saved] = []
        self._logged: set[str] = set()
        self._handlers: dict[type, Any] = {
            GridFrames: self.on_frames,
            Begin: self.on_begin,
            EndEpisode: self.on_end,
            DiscardEpisode: self.on_discard,
        }
        self._replies: dict[type, Any] = {
            m.Started: self._started,
            m.Saved: self._saved,
            m.Discarded: self._discarded,
            m.Interrupted: self._writer_interrupted,
            m.WriteFailed: self._write_failed,
        }

    # -- lifecycle (connect / close) --------------------------------------------------------------
    def spawn_writer(self, lock_fh: IO[str], opened: Opened) -> None:
        """The first writer process (it takes over the folder's lock); configured at once on append."""
        self.episode_index = self.rows_known = opened.next_episode
        self.shapes = opened.shapes
        self.client = WriterClient.spawn(self.target.writer_cfg(), lock_fh)
        if self.shapes is not None:
            self._configure()

    def start(self) -> None:
        self.thread = threading.Thread(target=self._run, name="xrtk-recorder-packer", daemon=True)
        self.thread.start()

    def kill_writer(self) -> None:
        """A failed connect: the writer process goes."""
        if self.client is not None:
            self.client.kill()
            self.client.close()
            self.client = None

    def shutdown(self) -> None:
        """Let the packer hand over what is queued and the writer finish; bounded by STALL_S without progress."""
        self.closing = True
        self.inbox.put(Shutdown())
        self._wait_thread()
        self._finish_writer()

    def _wait_thread(self) -> None:
        """Join the thread while it (or the writer it waits for) makes progress; at most STALL_S without."""
        t = self.thread
        last: Any = None
        since = time.monotonic()
        while t is not None and t.is_alive():
            t.join(0.1)
            client = self.client
            mark = (self.inbox.qsize(), self.frames_sent, client.progress() if client is not None else None)
            if mark != last:
                last, since = mark, time.monotonic()
            elif time.monotonic() - since > STALL_S:
                log.error(
                    "recorder: the writer made no progress for %.0f s at shutdown; stopping it", STALL_S
                )
                return

    def _finish_writer(self) -> None:
        """After the thread: make sure the writer process ends, committing what it has if the thread failed."""
        client = self.client
        if client is None:
            return
        thread_done = self.thread is None or not self.thread.is_alive()
        if thread_done:
            client.end_input()  # EOF: a writer still holding an episode (the packer died) commits it
        if not thread_done or not client.wait(STALL_S):
            log.error("recorder: the writer process did not finish; killing it")
            client.kill()
            if self.thread is not None:
                self.thread.join(5.0)
        if thread_done:
            try:
                self._on_replies(client.poll())
            except WriterGone:
                pass
        client.close()

    @property
    def writer_backlog(self) -> int:
        """Ring slots handed to the writer process that it has not finished with (``queue_frames`` = full)."""
        client = self.client
        if client is None:
            return 0
        consumed = client.progress()[0]
        return max(0, client.produced - consumed) if consumed >= 0 else 0

    # -- the thread ---------------------------------------------------------------------------------
    def _run(self) -> None:
        try:
            while self._serve_one():
                pass
        except BaseException as exc:
            log.debug("recorder: packer thread stopped", exc_info=True)
            self.clock.fail(f"the packer thread stopped ({type(exc).__name__}: {exc})")

    def _serve_one(self) -> bool:
        """Handle one queue item (or poll the writer); False once shut down."""
        try:
            item = self.inbox.get(timeout=0.25)
        except queue.Empty:
            item = None
        if isinstance(item, Shutdown):
            self._close_writer()
            return False
        try:
            self._poll_writer()
            if item is not None:
                self.handle(item)
        except WriterGone as exc:
            self._writer_gone(str(exc))
        except Exception as exc:  # noqa: BLE001 - ends the episode in progress only
            self._packing_failed(exc)
        return True

    def handle(self, item: Begin | GridFrames | EndEpisode | DiscardEpisode) -> None:
        self._handlers[type(item)](item)

    def on_begin(self, item: Begin) -> None:
        self.episode = ep = PackerEpisode(gen=item.gen, skip=bool(self.clock.failed))
        if ep.skip:
            return
        if self.client is None:
            self._restart_writer()
        if self.client is None:  # it could not be started: recording has stopped
            ep.skip = True
            return
        if self.layout is None:
            self.shapes = [tuple(item.sample.images[c].image.shape[:2]) for c in self.target.cameras]  # type: ignore[misc]
            self._configure()
        assert self.client is not None
        self.client.send(m.Start(item.task, item.gen))
        self.current_task = item.task

    def on_end(self, item: EndEpisode) -> None:
        if self._stops(item.gen):
            counters = {**self.episode.counters, "frames": item.frames, "interrupted": item.interrupted}
            self._send(m.End(counters, self.min_frames))

    def on_discard(self, item: DiscardEpisode) -> None:
        if self._stops(item.gen):
            self._send(m.Discard())

    def _stops(self, gen: int) -> bool:
        """Whether episode ``gen`` is the one being fed (it is not any more)."""
        ep = self.episode
        if ep.skip or gen != ep.gen or self.clock.failed:
            return False
        ep.skip = True
        return True

    def on_frames(self, item: GridFrames) -> None:
        try:
            ep = self.episode
            if ep.skip or item.gen != ep.gen or self.clock.failed:
                return
            values = self.values(item.sample, item.n)
            self.ship(item.k, item.n, values, item.sample.images)
            ep.frames = item.k + item.n
            c = ep.counters
            dropped = c["dropped_frames"] + self.clock.queue_drops
            self.ui.frame(
                self.episode_index, ep.frames, c, dropped, self.totals["episodes_saved"], self.clock.task
            )
        finally:
            self.frames_sent += 1

    def values(self, sample: RecordSample, n: int) -> dict[str, np.ndarray]:
        """The row of one sample held by ``n`` grid frames (robot and XR features); counts tracking loss
        and XR data that cannot be stored."""
        values = self._robot_values(sample)
        problems: list[str] = []
        values.update(feat.pack_xr(sample.frame, sample.stamp_ns, self.record_body, problems))
        c = self.episode.counters
        c["repeated_frames"] += n - 1
        status, age_us = values["xr.status"], values["xr.time"][1]
        if age_us < 0 or age_us > self.tracking_timeout_s * 1e6:
            c["tracking_lost_frames"] += n
        elif status[6] == INPUT_HANDS and not (
            status[3]
            and status[4]
            and values["xr.left_hand.state"][0] > 0.5
            and values["xr.right_hand.state"][0] > 0.5
        ):
            c["hand_tracking_lost_frames"] += n
        if problems:
            c["invalid_xr_frames"] += n
            if "invalid_xr" not in self._logged:
                self._logged.add("invalid_xr")
                log.warning(
                    "recorder: XR data that cannot be stored (%s): stored as absent, counted in "
                    "xrtk/invalid_xr_frames (logged once)",
                    "; ".join(problems[:3]),
                )
        return values

    def _robot_values(self, sample: RecordSample) -> dict[str, np.ndarray]:
        """State, velocity and action (the command: the loop's read-only copy); a base appends its 3 values."""
        st, cmd = sample.state, sample.command
        if not self.target.base:
            return {
                "observation.state": st.position,
                "observation.velocity": st.velocity,
                "action": cmd.position,
            }
        zeros = np.zeros(3)
        bv = st.base_velocity if st.base_velocity is not None else zeros
        base_cmd = cmd.base_velocity if cmd.base_velocity is not None else zeros
        return {
            "observation.state": np.concatenate([st.position, bv]),
            "observation.velocity": np.concatenate([st.velocity, zeros]),
            "action": np.concatenate([cmd.position, base_cmd]),
        }

    def ship(self, k: int, n: int, values: dict[str, np.ndarray], images: dict[str, Any]) -> None:
        """Row and images into a ring slot and the slot to the writer (a full ring: the row alone, images dropped)."""
        client, c = self.client, self.episode.counters
        assert client is not None
        slot = client.take_slot()
        if slot is None:
            rowf = np.zeros(self.layout.nf)
            rowi = np.zeros(self.layout.ni, dtype=np.int64)
            self.layout.fill(rowf, rowi, values)
            c["dropped_frames"] += 1
            client.send(m.FrameWithoutImages(k, n, rowf, rowi))
            return
        ring = client.ring
        assert ring is not None
        ring.rowf(slot)[:] = 0
        ring.rowi(slot)[:] = 0
        self.layout.fill(ring.rowf(slot), ring.rowi(slot), values)
        missing = 0
        for i, cam in enumerate(self.target.cameras):
            vf = images.get(cam)
            if vf is None:
                missing |= 1 << i
                continue
            img, dst = vf.image, ring.image(slot, i)
            if img.shape != dst.shape:
                import cv2

                img = cv2.resize(np.ascontiguousarray(img[..., :3]), (dst.shape[1], dst.shape[0]))
            np.copyto(dst, img)
        if missing:
            c["missing_camera_frames"] += n
        client.send(m.Frame(k, n, slot, missing))

    # -- failures -----------------------------------------------------------------------------------
    def _packing_failed(self, exc: Exception) -> None:
        """An exception in the packer: the writer commits what it has of the episode, the clock ends it."""
        ep = self.episode
        if not ep.skip and self.client is not None:
            ep.skip = True
            try:
                self._send(m.End({**ep.counters, "frames": 0, "interrupted": True}, self.min_frames))
            except WriterGone as gone:
                self._writer_gone(str(gone))
                return
        self.clock.episode_failed(
            f"packing failed: {type(exc).__name__}: {exc}: the episode ends here (saved as "
            "interrupted; earlier episodes are not touched)",
            ep.gen,
            exc=exc,
        )

    def _writer_gone(self, how: str) -> None:
        """The writer process died: its episode is lost (earlier ones are committed); start a new writer."""
        client, self.client = self.client, None
        self.layout = None
        if client is not None:
            client.kill()
            client.close()
        self.writer_episode = None
        if self.closing:
            log.error("recorder: the writer process died at shutdown (%s)", how)
            return
        self.episode.skip = True
        self.clock.episode_failed(
            f"the writer process died: {how}: the episode it was writing is lost, and any it had not "
            "finished committing (earlier episodes are not touched); starting a new writer process",
            self.episode.gen,
        )
        if not self.clock.failed:
            self._restart_writer()
        kept = self.episode_index - self.rows_known
        if kept > 0:
            log.warning(
                "recorder: %d episode(s) the writer had finished are kept after all: it died after their "
                "commit point, and the commit was completed before the new writer started",
                kept,
            )
        self.rows_known = max(self.rows_known, self.episode_index)

    def _restart_writer(self) -> None:
        if self.closing:
            return
        try:
            lock_fh = lock_folder(self.target.root)
            try:
                self.episode_index = self.target.recover()  # drops the lost episode's files
                self.client = WriterClient.spawn(self.target.writer_cfg(), lock_fh)
            finally:
                release_lock(lock_fh)
            if self.shapes is not None:
                self._configure()
        except (DeviceError, WriterGone, OSError) as exc:
            self.clock.fail(f"cannot start a new writer process: {exc}")

    # -- the writer ---------------------------------------------------------------------------------
    def _send(self, msg: m.ToWriter) -> None:
        assert self.client is not None
        self.client.send(msg)

    def _configure(self) -> None:
        """Create the ring and tell the writer the full feature set (needs the camera shapes)."""
        from xrtk.plugins.lerobot.writer import RowLayout

        client, shapes = self.client, self.shapes
        assert client is not None and shapes is not None
        features = self.target.features(shapes)
        lay = RowLayout(features)
        spec = client.create_ring(self.ring_slots, lay.nf, lay.ni, shapes)
        client.send(m.Configure(features, self.target.video_keys, self.target.meta(), spec))
        self.layout = lay

    def _close_writer(self) -> None:
        """Tell the writer to finish, and wait for it (shutdown() bounds the wait)."""
        try:
            client = self.client
            if client is None:
                return
            client.send(m.Close())
            while True:
                replies = client.poll(0.2)
                self._on_replies(replies)
                if any(isinstance(r, m.Closed) for r in replies):
                    return
        except WriterGone as exc:
            self._writer_gone(str(exc))
        except Exception:
            log.exception("recorder: error while closing the writer")

    def _poll_writer(self) -> None:
        if self.client is not None:
            self._on_replies(self.client.poll())

    def _on_replies(self, replies: list[m.Reply]) -> None:
        for r in replies:
            handler = self._replies.get(type(r))
            if handler is not None:  # Closed (and Ready) need no handling here
                handler(r)

    def _started(self, r: m.Started) -> None:
        self.writer_episode = self.episode_index = r.episode_index
        self.writer_gen = r.gen
        self.ui.started(r.episode_index, self.current_task)

    def _released(self, gen: int | None) -> None:
        """The writer is done with episode ``gen`` (its commit may end after the next episode started)."""
        if gen is None or gen == self.writer_gen:
            self.writer_episode = None

    def _saved(self, r: m.Saved) -> None:
        self._released(r.gen)
        self.rows_known += 1
        self.saved.append(r)
        t = self.totals
        t["episodes_saved"] += 1
        t["frames_saved"] += r.length
        t["episodes_interrupted"] += int(r.interrupted)
        for name, v in r.counters.items():
            t[name] = t.get(name, 0) + int(v)
        self.episode_index = max(self.episode_index, r.episode_index + 1)
        if not r.interrupted:
            self.clock.succeeded()
        self.ui.saved(r)

    def _discarded(self, r: m.Discarded) -> None:
        self._released(r.gen)
        self.totals["episodes_discarded"] += 1
        self.ui.discarded(r)

    def _writer_interrupted(self, r: m.Interrupted) -> None:
        """The writer process hit an exception in an episode: it saved what it had (or could not)."""
        result = r.result
        if isinstance(result, m.Saved):
            self._saved(result)
            what = f"saved as interrupted with {result.length} frames"
        else:
            self._released(result.gen)
            what = f"lost ({result.reason})"
        gen = self.episode.gen if result.gen is None else result.gen
        if gen == self.episode.gen:
            self.episode.skip = True
        index = "?" if result.episode_index is None else result.episode_index
        self.clock.episode_failed(
            f"the writer process failed: {r.why}: episode {index} {what}; earlier episodes are not touched",
            gen,
        )

    def _write_failed(self, r: m.WriteFailed) -> None:
        self.ui.end_line()
        self.clock.fail(f"cannot write the dataset at {self.target.root}: {r.why}")
