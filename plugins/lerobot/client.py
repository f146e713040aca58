"""The recorder's side of the writer process: start it, hand it the dataset lock, feed it, notice its death.

The messages both ways are the typed ones of :mod:`.messages`. Used by the recorder's packer thread
only (and by ``close()`` once that thread has stopped). Every way the process can go away (it
exited, was killed, its pipes broke) surfaces as :class:`WriterGone`.
"""

from __future__ import annotations

import fcntl
import os
import signal
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import IO, Any

from xrtk.errors import DeviceError
from xrtk.plugins.lerobot.messages import Ready, Reply, RingSpec, Setup, ToWriter
from xrtk.plugins.lerobot.writer import Ring

LOCK_NAME = ".xrtk.lock"
READY_TIMEOUT_S = 60.0


class WriterGone(Exception):
    """The writer process has exited or its pipes broke; the message says how."""


def lock_folder(root: Path) -> IO[str]:
    """Take the dataset folder's lock (one recorder per folder); DeviceError if another holds it."""
    fh = open(root / LOCK_NAME, "a+")
    try:
        fcntl.flock(fh.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        fh.close()
        raise DeviceError(f"recorder: another recorder is writing to {root}") from None
    return fh


def release_lock(fh: IO[str] | None) -> None:
    if fh is None or fh.closed:
        return
    try:
        fcntl.flock(fh.fileno(), fcntl.LOCK_UN)
    finally:
        fh.close()


class WriterClient:
    """One writer process (``python -m xrtk.plugins.lerobot.writer``) and its pipes and ring."""

    def __init__(self, proc: subprocess.Popen, conn_out: Any, conn_in: Any):
        self.proc, self._out, self._in = proc, conn_out, conn_in
        self.ring: Ring | None = None
        self.produced = 0  # ring slots handed out
        self.replies = 0  # messages received (progress, for close())
        self._eof = False

    @classmethod
    def spawn(cls, cfg: dict[str, Any], lock_fh: IO[str]) -> WriterClient:
        """Start the process, send it ``cfg`` (:class:`~.messages.Setup`), hand over the lock (``cfg["lock"]``)
        and wait until it is :class:`~.messages.Ready`."""
        from multiprocessing.connection import Connection

        r1, w1 = os.pipe()  # recorder -> writer
        r2, w2 = os.pipe()  # writer -> recorder
        try:
            proc = subprocess.Popen(
                [sys.executable, "-m", "xrtk.plugins.lerobot.writer", str(r1), str(w2)],
                pass_fds=(r1, w2),
                env=dict(os.environ),
                stdin=subprocess.DEVNULL,
            )
        except OSError:
            for fd in (w1, r2):
                os.close(fd)
            raise
        finally:
            os.close(r1)
            os.close(w2)
        client = cls(proc, Connection(w1, readable=False), Connection(r2, writable=False))
        try:
            client._handshake(cfg, lock_fh)
        except BaseException:
            client.kill()
            client.close()
            raise
        return client

    def _handshake(self, cfg: dict[str, Any], lock_fh: IO[str]) -> None:
        self.send(Setup(cfg))
        release_lock(lock_fh)  # the writer takes it (and keeps it even if this process dies)
        if not self._in.poll(READY_TIMEOUT_S):
            raise DeviceError(f"recorder: the writer process did not start within {READY_TIMEOUT_S:.0f} s")
        try:
            msg = self._in.recv()
        except (EOFError, OSError):
            raise DeviceError(
                f"recorder: the writer process failed to start ({self.exit_description()})"
            ) from None
        if not isinstance(msg, Ready):
            raise DeviceError(f"recorder: the writer process failed to start: {getattr(msg, 'why', msg)}")

    # -- talking -----------------------------------------------------------------------------------
    def send(self, msg: ToWriter) -> None:
        try:
            self._out.send(msg)
        except OSError as exc:
            raise WriterGone(f"{self.exit_description()}; {exc.strerror or exc}") from None

    def poll(self, timeout: float = 0.0) -> list[Reply]:
        """The replies that have arrived (waiting up to ``timeout`` for the first); WriterGone once none can."""
        msgs: list[Reply] = []
        try:
            while not self._eof and self._in.poll(timeout):
                timeout = 0.0
                msgs.append(self._in.recv())
        except (EOFError, OSError):
            self._eof = True
        self.replies += len(msgs)
        if self._eof and not msgs:
            raise WriterGone(self.exit_description())
        return msgs

    # -- the ring ----------------------------------------------------------------------------------
    def create_ring(self, nslots: int, nf: int, ni: int, shapes: list[tuple[int, int]]) -> RingSpec:
        """A new shared-memory ring; returns its spec for the writer's :class:`~.messages.Configure`."""
        shm = "/dev/shm" if os.path.isdir("/dev/shm") else None
        fd, path = tempfile.mkstemp(prefix=f"xrtk-rec-{os.getpid()}-", dir=shm)
        os.close(fd)
        os.unlink(path)
        if self.ring is not None:
            self.ring.close()
        self.ring = Ring(path, nslots, nf, ni, shapes, create=True)
        self.produced = 0
        return self.ring.spec()

    def take_slot(self) -> int | None:
        """The next free ring slot, or None when the writer has not caught up (the ring is full)."""
        ring = self.ring
        if ring is None or self.produced - int(ring.consumed[0]) >= ring.nslots:
            return None
        self.produced += 1
        return self.produced - 1

    def progress(self) -> tuple[int, int, int]:
        """Changes while the writer works: slots consumed, replies received, steps of its commits done."""
        ring = self.ring
        consumed = ring.consumed if ring is not None else None
        work = ring.work if ring is not None else None
        return (
            int(consumed[0]) if consumed is not None else -1,
            self.replies,
            int(work[0]) if work is not None else -1,
        )

    # -- the process -------------------------------------------------------------------------------
    @property
    def alive(self) -> bool:
        return self.proc.poll() is None

    def end_input(self) -> None:
        """Close the pipe to the writer: it commits the episode in progress (interrupted) and exits."""
        try:
            self._out.close()
        except OSError:
            pass

    def wait(self, timeout: float) -> bool:
        try:
            self.proc.wait(timeout)
            return True
        except subprocess.TimeoutExpired:
            return False

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(5)

    def exit_description(self) -> str:
        try:
            code = self.proc.wait(1.0)
        except subprocess.TimeoutExpired:
            return "its pipe closed"
        if code < 0:
            try:
                return f"killed by {signal.Signals(-code).name}"
            except ValueError:
                return f"killed by signal {-code}"
        return f"exit code {code}"

    def close(self) -> None:
        for c in (self._out, self._in):
            try:
                c.close()
            except OSError:
                pass
        if self.ring is not None:
            try:
                os.unlink(self.ring.path)  # normally the writer unlinked it once attached
            except OSError:
                pass
            self.ring.close()
            self.ring = None


def remove_stale_rings() -> None:
    """Shared-memory rings of recorders that died before their writer attached (file name holds the pid)."""
    base = Path("/dev/shm")
    if not base.is_dir():
        return
    for p in base.glob("xrtk-rec-*"):
        try:
            pid = int(p.name.split("-")[2])
        except (IndexError, ValueError):
            continue
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            try:
                p.unlink()
            except OSError:
                pass
        except PermissionError:
            pass
