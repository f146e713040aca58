"""Shared pieces of the remote tests: a served kinematic robot in a thread, operator pipelines,
a state watcher, and userspace TCP fault proxies (this machine's kernel has no netem).

Everything is loopback, every port is bound as 0 and read back, and every wait is on a condition
with a generous timeout."""

from __future__ import annotations

import contextlib
import heapq
import random
import selectors
import socket
import threading
import time
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np

from xrtk.pipeline import Pipeline, build_pipeline, load_pipeline
from xrtk.plugins.remote import schema
from xrtk.plugins.remote.serve import RobotServer, load_serve_pipeline
from xrtk.plugins.remote.session import ZenohSettings, close_session, open_session
from xrtk.registry import default_registry
from xrtk.settings import from_dict
from xrtk.types import RobotCommand

RATE_HZ = 100
KEY = "arm"
WAIT_S = 20.0  # generous: the machine may be loaded


def wait_until(pred: Callable[[], Any], timeout_s: float = WAIT_S, what: str = "condition") -> Any:
    """Poll ``pred`` until it is truthy (returned) or ``timeout_s`` passes (AssertionError)."""
    deadline = time.monotonic() + timeout_s
    tick = threading.Event()
    while True:
        value = pred()
        if value:
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s:g} s waiting for {what}")
        tick.wait(0.005)


def serve_yaml(
    hold_after_s: float = 0.1,
    lease_s: float = 2.0,
    max_age_s: float = 0.5,
    zenoh: str | None = None,
    extra: str = "",
) -> str:
    zenoh = zenoh or f"{{listen: [tcp/127.0.0.1:0], lease_s: {lease_s}}}"
    return (
        f"name: served\nrate_hz: {RATE_HZ}\nrobot: {{type: kinematic}}\n"
        f"zenoh: {zenoh}\n"
        f"serve: {{key: {KEY}, hold_after_s: {hold_after_s}, max_command_age_s: {max_age_s}}}\n{extra}"
    )


def operator_yaml(endpoint: str, lease_s: float = 2.0, link_timeout_s: float = 0.25, extra: str = "") -> str:
    return (
        f"name: operator\nrate_hz: {RATE_HZ}\nxr: {{type: synthetic}}\n"
        f"robot: {{type: remote, key: {KEY}, connect_timeout_s: 10, link_timeout_s: {link_timeout_s}}}\n"
        f"zenoh: {{connect: [{endpoint}], lease_s: {lease_s}}}\n{extra}"
    )


@contextlib.contextmanager
def served(tmp_path, **kw: Any) -> Iterator[RobotServer]:
    """A served kinematic robot (``xrtk serve``'s RobotServer) running in a thread; stopped on exit."""
    path = tmp_path / "served.yaml"
    path.write_text(serve_yaml(**kw))
    pipe = load_serve_pipeline(str(path), [], default_registry())
    ready = threading.Event()
    server = RobotServer(pipe, on_ready=lambda s: ready.set())
    errors: list[BaseException] = []

    def run() -> None:
        try:
            server.run(install_signals=False)
        except BaseException as exc:  # noqa: BLE001 - reported by the test
            errors.append(exc)
            ready.set()

    thread = threading.Thread(target=run, daemon=True)
    thread.start()
    assert ready.wait(WAIT_S), "the server never got ready"
    if errors:
        raise errors[0]
    try:
        yield server
    finally:
        server.stop("test done")
        thread.join(WAIT_S)
        assert not thread.is_alive(), "the serve loop did not stop"
        if errors:
            raise errors[0]


def endpoint(server: RobotServer) -> str:
    (ep,) = server.endpoints
    return ep


def operator(ep: str, **kw: Any) -> Pipeline:
    """A built operator pipeline (synthetic XR, no control modes) whose robot is the served one."""
    return build_pipeline(load_pipeline(text=operator_yaml(ep, **kw), source="operator.yaml"))


class Raw:
    """A bare Zenoh session on the served robot's keys: puts raw payloads, watches the states."""

    def __init__(self, ep: str):
        self.session = open_session(from_dict(ZenohSettings, {"connect": [ep]}))
        self.codec = schema.Codec(schema.State)
        self.states: list[schema.State] = []
        self._cond = threading.Condition()
        self.sub = self.session.declare_subscriber(f"xrtk/{KEY}/state", self._on_state)
        self.stamper = schema.Stamper()
        self.wait(lambda st: True, "a first state")

    def _on_state(self, sample: Any) -> None:
        msg = self.codec.decode(sample.payload.to_bytes())
        if isinstance(msg, schema.State):
            with self._cond:
                self.states.append(msg)
                del self.states[:-2000]
                self._cond.notify_all()

    def latest(self) -> schema.State:
        with self._cond:
            return self.states[-1]

    def wait(
        self, pred: Callable[[schema.State], bool], what: str, timeout_s: float = WAIT_S
    ) -> schema.State:
        """The first state from now on (or the latest) that satisfies ``pred``."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            start = max(len(self.states) - 1, 0)
            while True:
                for st in self.states[start:]:
                    if pred(st):
                        return st
                start = len(self.states)
                left = deadline - time.monotonic()
                if left <= 0:
                    raise AssertionError(f"timed out waiting for a state with {what}")
                self._cond.wait(left)

    def put(self, payload: bytes) -> None:
        self.session.put(f"xrtk/{KEY}/command", payload)

    def command(self, position: np.ndarray, epoch: int = 0, **kw: Any) -> schema.Command:
        return self.stamper.stamp(schema.Command(epoch=epoch, position=schema.pack(position) or b"", **kw))

    def close(self) -> None:
        self.sub.undeclare()
        close_session(self.session)


def step_toward(robot: Any, goal: np.ndarray, clutch: bool = True) -> bool:
    """One tick of an operator writing ``goal``: with ``clutch`` it takes the robot's interruptions as
    the control loop does (its modes re-engaging at once), so a hold under load never stalls it;
    without, it keeps the epoch it has (an operator that did not engage afresh). True once there."""
    if clutch:
        robot.take_interruption()
    robot.write(RobotCommand(robot.description.joint_names, np.array(goal, dtype=float)))
    return bool(np.allclose(robot.read().position, goal, atol=1e-9))


def position_of(st: schema.State) -> np.ndarray:
    a = schema.unpack(st.position)
    assert a is not None
    return a


class TcpProxy:
    """A userspace TCP forwarder between an operator and the served robot, with faults:

    * :meth:`cut` stops forwarding (nothing is read, nothing is closed: a cable pulled out; Zenoh finds
      the link silent and drops it after its lease), :meth:`restore` forwards again;
    * ``delay_s`` holds every chunk that long, and ``stall_p`` of the operator's chunks ``stall_s``
      longer (what a lost segment costs TCP: a retransmission after a timeout), order kept per direction.
    """

    def __init__(
        self, upstream: str, delay_s: float = 0.0, stall_p: float = 0.0, stall_s: float = 0.2, seed: int = 7
    ):
        host, port = upstream.split("/", 1)[1].rsplit(":", 1)
        self.upstream = (host, int(port))
        self.delay_s, self.stall_p, self.stall_s = delay_s, stall_p, stall_s
        self.rng = random.Random(seed)
        self.listener = socket.create_server(("127.0.0.1", 0))
        self.endpoint = f"tcp/127.0.0.1:{self.listener.getsockname()[1]}"
        self._forwarding = threading.Event()
        self._forwarding.set()
        self._stop = threading.Event()
        self.sel = selectors.DefaultSelector()
        self.peer: dict[socket.socket, socket.socket] = {}
        self.queue: list[tuple[float, int, socket.socket, bytes]] = []  # (due, order, to, data)
        self.last_due: dict[socket.socket, float] = {}
        self.stalls = 0
        self._upstreams: set[socket.socket] = set()
        self._n = 0
        self.sel.register(self.listener, selectors.EVENT_READ)
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def cut(self) -> None:
        self._forwarding.clear()

    def restore(self) -> None:
        self._forwarding.set()

    def close(self) -> None:
        self._stop.set()
        self._forwarding.set()
        self.thread.join(5)
        for s in list(self.peer):
            s.close()
        self.listener.close()

    def _run(self) -> None:
        while not self._stop.is_set():
            if not self._forwarding.is_set():
                self._forwarding.wait(0.05)
                continue
            due = self.queue[0][0] - time.monotonic() if self.queue else 0.05
            for key, _ in self.sel.select(max(min(due, 0.05), 0.0)):
                self._readable(key.fileobj)  # type: ignore[arg-type]
            self._flush()

    def _readable(self, sock: socket.socket) -> None:
        if sock is self.listener:
            client, _ = sock.accept()
            try:
                up = socket.create_connection(self.upstream, timeout=5)
            except OSError:
                client.close()
                return
            self._upstreams.add(up)
            for a, b in ((client, up), (up, client)):
                a.setblocking(False)
                self.peer[a] = b
                self.sel.register(a, selectors.EVENT_READ)
            return
        try:
            data = sock.recv(65536)
        except OSError:
            data = b""
        if not data:
            self._drop_pair(sock)
            return
        to = self.peer[sock]
        now = time.monotonic()
        delay = self.delay_s
        upstream = sock not in self._upstreams
        if upstream and self.stall_p and self.rng.random() < self.stall_p:
            delay += self.stall_s
            self.stalls += 1
        due = max(now + delay, self.last_due.get(to, 0.0))  # TCP keeps the order
        self.last_due[to] = due
        self._n += 1
        heapq.heappush(self.queue, (due, self._n, to, data))

    def _flush(self) -> None:
        now = time.monotonic()
        while self.queue and self.queue[0][0] <= now:
            _, _, to, data = heapq.heappop(self.queue)
            if to in self.peer:
                try:
                    to.setblocking(True)
                    to.sendall(data)
                    to.setblocking(False)
                except OSError:
                    self._drop_pair(to)

    def _drop_pair(self, sock: socket.socket) -> None:
        other = self.peer.pop(sock, None)
        for s in (sock, other):
            if s is None:
                continue
            self.peer.pop(s, None)
            self._upstreams.discard(s)
            with contextlib.suppress(KeyError, ValueError):
                self.sel.unregister(s)
            s.close()
