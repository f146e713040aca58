"""The render process: MuJoCo's offscreen cameras drawn in a process of their own, off the loop's GIL.

Rendering a stereo pair takes ~11 ms of CPU in software GL (EGL on llvmpipe); in the loop's process
it held the interpreter against the control loop, and under load the camera fell from 30 to 8-21
fps. So the backend hands rendering to a child process (:data:`CHILD` with the descriptors
FD_IN FD_OUT FD_SHM, started on the first ``render()``), as the recorder does with its writer:

- At start the parent sends the compiled model (MJB bytes) with :class:`Setup`; the child loads it,
  answers :class:`Ready`, and from then on owns the OpenGL context.
- Each picture is one :class:`Draw` request. Right before it the caller copies the simulation state
  (``qpos``, mocap poses: :class:`SharedFrame`) into shared memory, holding the backend's physics
  lock only for that copy (microseconds: the loop never waits on a render). The child applies the
  state, runs ``mj_fwdPosition``, renders each camera and puts it side by side into the shared
  image, and answers :class:`Drawn`; the parent copies that one contiguous image out (a plain
  copy, which numpy makes without holding the interpreter; ``np.concatenate`` of the views held
  it ~0.3-0.5 ms per 640x480 pair).
- Cameras moved in the model (``set_camera_ipd``) reach the child as :class:`MoveCameras`.
- The shared memory is an unlinked temporary file whose descriptor the child inherits, so nothing
  is left in ``/dev/shm`` however either process ends. The child exits when its pipe closes (the
  parent closed or died).

Errors: a renderer that cannot be made (no offscreen OpenGL) is answered per request as
:class:`Failed` with what to install; a child that died or hung is a :class:`xrtk.errors.DeviceError`
for that request, and the next request starts a new child.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from xrtk.errors import DeviceError

#: the child's command line (``-c``, not ``-m``: its messages must pickle as this module's classes)
CHILD = "import sys; from xrtk.robots.mujoco.render import main; sys.exit(main())"
START_TIMEOUT_S = 60.0  # importing mujoco and making a GL context in a fresh process, on a loaded machine


# -- messages (pickled over the pipes) -----------------------------------------------------------------
@dataclass(frozen=True)
class Setup:
    model: bytes  # the MJB of the parent's model
    max_views: int
    max_width: int
    max_height: int


@dataclass(frozen=True)
class Draw:
    seq: int
    cameras: tuple[int, ...]  # camera ids, drawn left to right
    width: int
    height: int


@dataclass(frozen=True)
class MoveCameras:
    cam_pos: np.ndarray
    cam_quat: np.ndarray


@dataclass(frozen=True)
class Ready:
    pid: int


@dataclass(frozen=True)
class Drawn:
    seq: int
    render_ns: int  # the child's time from request to pixels


@dataclass(frozen=True)
class Failed:
    seq: int  # -1: setup
    why: str


# -- the shared memory -----------------------------------------------------------------------------------
class SharedFrame:
    """The shared memory both processes map: the state vector, then room for ``max_views`` images.

    The state is ``qpos``, ``mocap_pos``, ``mocap_quat`` as float64; a draw of ``n`` cameras of
    ``width`` x ``height`` is the contiguous (height, n * width, 3) uint8 array at the start of the
    image area, the cameras side by side.
    """

    def __init__(self, fd: int, nq: int, nmocap: int, max_views: int, max_width: int, max_height: int):
        import mmap

        self.nq, self.nmocap = nq, nmocap
        self.max_views, self.max_width, self.max_height = max_views, max_width, max_height
        state_bytes = ((8 * (nq + 7 * nmocap) + 63) // 64) * 64
        size = state_bytes + max_views * max_width * max_height * 3
        if os.fstat(fd).st_size < size:
            os.ftruncate(fd, size)
        self.mm = mmap.mmap(fd, size)
        buf = np.frombuffer(self.mm, dtype=np.uint8)
        self.state = buf[: 8 * (nq + 7 * nmocap)].view(np.float64)
        self.images = buf[state_bytes:]

    @staticmethod
    def create() -> int:
        """A new unlinked file for the shared memory (in /dev/shm where there is one); its descriptor."""
        shm = "/dev/shm" if os.path.isdir("/dev/shm") else None
        fd, path = tempfile.mkstemp(prefix="xrtk-render-", dir=shm)
        os.unlink(path)
        return fd

    def publish(self, data: Any) -> None:
        """Copy the state ``data`` (an MjData) is in (the parent, under its physics lock)."""
        nq, nm = self.nq, self.nmocap
        self.state[:nq] = data.qpos
        if nm:
            self.state[nq : nq + 3 * nm] = data.mocap_pos.ravel()
            self.state[nq + 3 * nm :] = data.mocap_quat.ravel()

    def apply(self, data: Any) -> None:
        """Put the published state into ``data`` (the child)."""
        nq, nm = self.nq, self.nmocap
        data.qpos[:] = self.state[:nq]
        if nm:
            data.mocap_pos[:] = self.state[nq : nq + 3 * nm].reshape(nm, 3)
            data.mocap_quat[:] = self.state[nq + 3 * nm :].reshape(nm, 4)

    def image(self, n: int, width: int, height: int) -> np.ndarray:
        """The side-by-side image of a draw of ``n`` cameras of ``width`` x ``height``."""
        return self.images[: n * width * height * 3].reshape(height, n * width, 3)

    def close(self) -> None:
        self.state = self.images = None  # type: ignore[assignment]
        try:
            self.mm.close()
        except BufferError:  # a view still exported: the mapping goes with the process
            pass


# -- the parent's side -------------------------------------------------------------------------------------
class RenderProcess:
    """The child that renders ``model``'s cameras; used under the backend's render lock (one caller at a time)."""

    def __init__(self, mujoco: Any, model: Any):
        self._mj, self.model = mujoco, model
        self.proc: subprocess.Popen | None = None
        self._out: Any = None
        self._in: Any = None
        self.shared: SharedFrame | None = None
        self._seq = 0
        self.renders = 0

    @property
    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def start(self, timeout: float = START_TIMEOUT_S) -> None:
        """Spawn the child, send it the model and wait until it is :class:`Ready`."""
        from multiprocessing.connection import Connection

        mj, m = self._mj, self.model
        mjb = np.zeros(mj.mj_sizeModel(m), np.uint8)
        mj.mj_saveModel(m, None, mjb)
        views, gw, gh = max(1, m.ncam), m.vis.global_.offwidth, m.vis.global_.offheight
        fd = SharedFrame.create()
        r1, w1 = os.pipe()  # parent -> child
        r2, w2 = os.pipe()  # child -> parent
        try:
            self.shared = SharedFrame(fd, m.nq, m.nmocap, views, gw, gh)
            self.proc = subprocess.Popen(
                [sys.executable, "-c", CHILD, str(r1), str(w2), str(fd)],
                pass_fds=(r1, w2, fd),
                env=dict(os.environ),
                stdin=subprocess.DEVNULL,
            )
        except BaseException:
            for f in (w1, r2):
                os.close(f)
            raise
        finally:
            for f in (r1, w2, fd):
                os.close(f)
        self._out, self._in = Connection(w1, readable=False), Connection(r2, writable=False)
        try:
            try:
                self._out.send(Setup(mjb.tobytes(), views, gw, gh))
            except OSError:
                pass  # the child ended before reading it: its answer (or its exit) says why
            reply = self._receive(-1, timeout, "start")
            if not isinstance(reply, Ready):
                raise DeviceError(f"mujoco render process failed to start: {getattr(reply, 'why', reply)}")
        except BaseException:
            self.close()
            raise

    def move_cameras(self) -> None:
        """Tell the child where the model's cameras are now (after ``cam_pos`` / ``cam_quat`` changed)."""
        if self.alive:
            self._send(MoveCameras(self.model.cam_pos.copy(), self.model.cam_quat.copy()))

    def draw(self, cameras: tuple[int, ...], width: int, height: int, timeout: float) -> np.ndarray:
        """Render ``cameras`` of the published state: (height, width * len(cameras), 3) uint8, left to right."""
        assert self.shared is not None, "start() first"
        self._seq += 1
        self._send(Draw(self._seq, cameras, width, height))
        reply = self._receive(self._seq, timeout, "render")
        if isinstance(reply, Failed):
            raise DeviceError(reply.why)
        self.renders += 1
        return self.shared.image(len(cameras), width, height).copy()

    def _send(self, msg: Any) -> None:
        try:
            self._out.send(msg)
        except OSError as exc:
            self.close()
            raise DeviceError(f"mujoco render process is gone ({exc.strerror or exc})") from None

    def _receive(self, seq: int, timeout: float, what: str) -> Any:
        """The reply to request ``seq`` (replies to older, timed-out requests are skipped)."""
        end = time.monotonic() + timeout
        while True:
            try:
                if not self._in.poll(max(0.0, end - time.monotonic())):
                    self.close()
                    raise DeviceError(
                        f"mujoco render process: no {what} within {timeout:g} s (restarted on the next render)"
                    )
                reply = self._in.recv()
            except (EOFError, OSError):
                try:
                    code = self.proc.wait(5.0) if self.proc is not None else None
                except subprocess.TimeoutExpired:
                    code = None  # its pipe broke but it runs on: close() kills it
                self.close()
                raise DeviceError(f"mujoco render process exited (code {code}) during {what}") from None
            if isinstance(reply, Ready) or getattr(reply, "seq", None) == seq:
                return reply

    def close(self) -> None:
        """End the child (its pipe closes: it exits; killed after 5 s) and unmap the shared memory."""
        for c in (self._out, self._in):
            if c is not None:
                try:
                    c.close()
                except OSError:
                    pass
        self._out = self._in = None
        proc, self.proc = self.proc, None
        if proc is not None:
            try:
                proc.wait(5.0)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(5.0)
        if self.shared is not None:
            self.shared.close()
            self.shared = None


# -- the child's side --------------------------------------------------------------------------------------
def gl_unavailable(exc: BaseException) -> str:
    """What to do when no offscreen OpenGL context can be made."""
    return (
        f"mujoco offscreen rendering is unavailable (MUJOCO_GL={os.environ.get('MUJOCO_GL', '')!r}): {exc}. "
        "Headless Linux needs EGL (apt install libegl1 libgl1-mesa-dri) with MUJOCO_GL=egl, or OSMesa "
        "(apt install libosmesa6) with MUJOCO_GL=osmesa"
    )


class Painter:
    """The child's renderers (one per size) of one model, drawing the shared state into the shared slots."""

    def __init__(self, mujoco: Any, setup: Setup, shm_fd: int):
        self._mj = mujoco
        self.model = mujoco.MjModel.from_binary_path("model.mjb", {"model.mjb": setup.model})
        self.data = mujoco.MjData(self.model)
        m = self.model
        self.shared = SharedFrame(shm_fd, m.nq, m.nmocap, setup.max_views, setup.max_width, setup.max_height)
        self._renderers: dict[tuple[int, int], Any] = {}
        self._eyes: dict[tuple[int, int], np.ndarray] = {}  # one camera's pixels, before they go side by side

    def draw(self, req: Draw) -> Drawn | Failed:
        mj, t0 = self._mj, time.monotonic_ns()
        sh = self.shared
        if not (
            0 < len(req.cameras) <= sh.max_views
            and 0 < req.width <= sh.max_width
            and 0 < req.height <= sh.max_height
        ):
            return Failed(
                req.seq,
                f"render of {len(req.cameras)} view(s) of {req.width}x{req.height} is outside the shared slots",
            )
        r = self._renderers.get((req.width, req.height))
        if r is None:
            try:
                r = mj.Renderer(self.model, req.height, req.width)
            except Exception as exc:  # noqa: BLE001 - answered to the parent, which raises it
                return Failed(req.seq, gl_unavailable(exc))
            self._renderers[(req.width, req.height)] = r
        sh.apply(self.data)
        mj.mj_fwdPosition(self.model, self.data)
        w, h = req.width, req.height
        image = sh.image(len(req.cameras), w, h)
        eye = self._eyes.get((w, h))
        if eye is None:
            eye = self._eyes[(w, h)] = np.empty((h, w, 3), np.uint8)
        for i, cam in enumerate(req.cameras):
            r.update_scene(self.data, camera=cam)
            r.scene.flags[mj.mjtRndFlag.mjRND_SHADOW] = 0
            r.scene.flags[mj.mjtRndFlag.mjRND_REFLECTION] = 0
            image[:, i * w : (i + 1) * w] = r.render(out=eye)
        return Drawn(req.seq, time.monotonic_ns() - t0)

    def move_cameras(self, msg: MoveCameras) -> None:
        self.model.cam_pos[:] = msg.cam_pos
        self.model.cam_quat[:] = msg.cam_quat

    def close(self) -> None:
        for r in self._renderers.values():
            try:
                r.close()
            except Exception:  # noqa: BLE001 - the process ends either way
                pass
        self._renderers.clear()


def serve(conn_in: Any, conn_out: Any, shm_fd: int) -> int:
    """Answer requests until the parent closes the pipe."""
    try:
        import mujoco  # reads MUJOCO_GL: a bad value fails here

        setup = conn_in.recv()
        painter = Painter(mujoco, setup, shm_fd)
    except EOFError:
        return 0
    except Exception as exc:  # noqa: BLE001 - answered to the parent
        conn_out.send(Failed(-1, f"{type(exc).__name__}: {exc}"))
        return 1
    conn_out.send(Ready(os.getpid()))
    try:
        while True:
            try:
                msg = conn_in.recv()
            except EOFError:
                return 0
            if isinstance(msg, Draw):
                try:
                    reply: Drawn | Failed = painter.draw(msg)
                except Exception as exc:  # noqa: BLE001 - answered to the parent
                    reply = Failed(msg.seq, f"mujoco render failed: {type(exc).__name__}: {exc}")
                conn_out.send(reply)
            elif isinstance(msg, MoveCameras):
                painter.move_cameras(msg)
    except (BrokenPipeError, ConnectionResetError):
        return 0
    finally:
        painter.close()


def main(argv: list[str] | None = None) -> int:
    """The render process (:data:`CHILD` ``FD_IN FD_OUT FD_SHM``) the mujoco backend starts."""
    from multiprocessing.connection import Connection

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the parent's; this process follows its pipe
    args = sys.argv[1:] if argv is None else argv
    conn_in, conn_out = Connection(int(args[0]), writable=False), Connection(int(args[1]), readable=False)
    return serve(conn_in, conn_out, int(args[2]))
