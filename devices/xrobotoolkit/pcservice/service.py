"""``PXREAService.EAService``: the official PC service's gRPC side for SDK clients, in Python.

SDK clients (``libPXREARobotSDK``, the official ``xrobotoolkit_sdk`` module, C/C++/ROS programs)
call it as they call the C++/Qt "RoboticsServiceProcess" (spec section 4): ``SendBeat``,
``WatchServerFeedback`` (a stream of ``deviceFind`` / ``deviceMissing`` / ``deviceConnect`` /
``deviceStateJson`` / ``deviceCustomMessage``), ``CancelServerFeedback``, ``DeviceControlJson``,
``SendBytesToDevice`` and ``SendBytesToRoom``. The headset side is xrtk's own
:class:`~xrtk.devices.xrobotoolkit.server.HeadsetServer`; :class:`PCService` hooks into it
through its ``on_link`` and ``on_raw`` callbacks (run in the server thread: they only put
messages into the subscribers' queues) and sends through ``send_frame``.

Where the original has bugs, this one differs on purpose:

* **Several subscribers.** Every ``WatchServerFeedback`` stream gets every message (the original
  ends every other stream when one subscribes: the last one wins). ``CancelServerFeedback(pid)``
  ends the streams opened with that pid only. Each stream has its own bounded queue; a subscriber
  that stops reading loses its oldest messages (counted), never the others' messages.
* **No 16 kB truncation.** ``statejson`` is the headset's 0x6D payload whole (the C SDK's fixed
  16352-byte buffer is the SDK's; this side never cuts).
* **Binary-safe bytes.** ``SendBytesToDevice`` / ``SendBytesToRoom`` reach the headset byte-exact
  (the original decodes them as UTF-8 and re-encodes them).
* **The app path's rules.** Headsets refused by ``allow_serials`` / ``allow_addresses`` never
  appear; with ``forward: driving`` (the default) state JSON and custom messages come from the
  headset that drives the session only (sticky: ``serial``, or the first to send tracking), so a
  second headset in the room cannot take over an SDK script, which cannot tell devices apart.
  Until a headset drives, every identified headset's messages are forwarded. ``forward: all``
  forwards every headset's, tagged with its ``devid``, as the original does.
* **xrtk's own RTT probe stays xrtk's.** The bare ``timeTest`` replies to the server's probe are
  not forwarded (the official Python module would print "JSON parsing error" for each); a reply
  is forwarded when an SDK client sent a ``timeTest`` control JSON to that headset itself.
* **Clear errors, nothing lost.** A ``DeviceControlJson`` whose parameter is not JSON, a payload
  beyond the headset's 64497-byte frame limit and an unknown ``devid`` are refused with
  INVALID_ARGUMENT / NOT_FOUND and a one-line reason (nothing is sent; the service, the other
  subscribers and the headset link carry on). An empty ``devid`` means the driving headset (or, while none drives, the only one connected).
"""

from __future__ import annotations

import collections
import ipaddress
import json
import logging
import threading
from collections.abc import Callable
from concurrent import futures
from typing import Any

import grpc
from google.protobuf import empty_pb2

from xrtk.devices.xrobotoolkit.framing import (
    CMD_BYTES_TO_DEVICE,
    CMD_CONTROL_JSON,
    CMD_CUSTOM_TO_PC,
    CMD_STATE_JSON,
    Frame,
)
from xrtk.devices.xrobotoolkit.pcservice import DEFAULT_BIND
from xrtk.devices.xrobotoolkit.pcservice import PXREAService_pb2 as pb
from xrtk.devices.xrobotoolkit.pcservice import PXREAService_pb2_grpc as pb_grpc
from xrtk.devices.xrobotoolkit.server import HeadsetServer
from xrtk.errors import ConfigError, DeviceError
from xrtk.plausibility import KindCounter

log = logging.getLogger("xrtk.pcservice")

FORWARD_MODES = ("driving", "all")
SERVICE_NAME = "PXREAService.EAService"

#: what a client did wrong or what was dropped (the keys of ``health()["bad_input"]``)
KINDS: dict[str, str] = {
    "bad_json": "DeviceControlJson parameters that are not JSON (refused, nothing sent)",
    "unknown_device": "requests for a headset that is not connected (refused, nothing sent)",
    "too_large": "payloads beyond the headset's one-frame limit (refused, nothing sent)",
    "subscriber_cap": "WatchServerFeedback streams refused because max_subscribers were open",
    "slow_subscriber": "feedback messages dropped, oldest first, for a subscriber that did not read",
    "utf8": "0x6D payloads that are not UTF-8 (forwarded with U+FFFD in place of the bad bytes)",
}

_TIME_TEST = b"timeTest"
_END = object()  # a stream's queue says: end the stream


def parse_bind(bind: str) -> tuple[str, int]:
    """``HOST:PORT`` (``[v6]:PORT`` too) -> (host, port); ConfigError naming the bad part."""
    host, sep, port = bind.rpartition(":")
    host = host.strip("[]")
    try:
        ipaddress.ip_address(host)
        number = int(port)
    except ValueError:
        raise ConfigError(f"sdk service bind {bind!r}: expected IP:PORT, e.g. {DEFAULT_BIND}") from None
    if not sep or not 0 <= number <= 65535:
        raise ConfigError(f"sdk service bind {bind!r}: port must be 0..65535")
    return host, number


def _subscribers(n: int) -> str:
    return f"{n} subscriber{'' if n == 1 else 's'}"


class Subscriber:
    """One ``WatchServerFeedback`` stream: a bounded queue the server thread fills, the stream drains."""

    def __init__(self, pid: int, peer: str, max_queue: int):
        self.pid = pid
        self.peer = peer
        self.max_queue = max_queue
        self.queue: collections.deque[Any] = collections.deque()
        self.cond = threading.Condition()
        self.closed = False
        self.sent = 0
        self.dropped = 0

    def put(self, msg: Any) -> bool:
        """Queue ``msg``; False when the oldest queued message had to go to make room."""
        with self.cond:
            if self.closed:
                return True
            full = len(self.queue) >= self.max_queue
            if full:
                self.queue.popleft()
                self.dropped += 1
            self.queue.append(msg)
            self.cond.notify()
        return not full

    def close(self) -> None:
        with self.cond:
            self.closed = True
            self.cond.notify_all()

    def next(self, timeout_s: float) -> Any:
        """The next message, None after ``timeout_s`` without one, or ``_END`` once closed."""
        with self.cond:
            self.cond.wait_for(lambda: self.queue or self.closed, timeout_s)
            if self.closed:
                return _END
            return self.queue.popleft() if self.queue else None

    def info(self) -> dict[str, Any]:
        return {"pid": self.pid, "peer": self.peer, "sent": self.sent, "dropped": self.dropped}


class PCService(pb_grpc.EAServiceServicer):
    """The gRPC service. Pass :meth:`on_link` and :meth:`on_raw` to the :class:`HeadsetServer`
    (``HeadsetServer(..., on_raw=svc.on_raw, on_link=svc.on_link)``), then :meth:`start` it with
    that server (already started or not) and :meth:`stop` it before the server."""

    def __init__(
        self,
        bind: str = DEFAULT_BIND,
        forward: str = "driving",
        max_subscribers: int = 16,
        max_queue: int = 512,
        notify: Callable[[str], None] | None = None,
    ):
        if forward not in FORWARD_MODES:
            raise ConfigError(f"sdk service forward {forward!r}: expected one of {', '.join(FORWARD_MODES)}")
        self.host, self.requested_port = parse_bind(bind)
        self.forward = forward
        self.max_subscribers = max_subscribers
        self.max_queue = max_queue
        self.notify = notify or (lambda text: log.info("pc-service: %s", text))  # subscribers joining/leaving
        self.bad = KindCounter(KINDS, log, "pc-service")
        self.server: HeadsetServer | None = None
        self.port = 0
        self.forwarded = 0
        self._grpc: grpc.Server | None = None
        self._pool: futures.ThreadPoolExecutor | None = None
        self._subs: list[Subscriber] = []
        self._lock = threading.Lock()  # the subscriber list; fan-out and subscribe hold it
        self._probes: dict[str, int] = {}  # serial -> timeTest probes sent by SDK clients, unanswered

    # -- lifecycle -------------------------------------------------------------------------------
    @property
    def address(self) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"{host}:{self.port}"

    @property
    def running(self) -> bool:
        return self._grpc is not None

    def start(self, server: HeadsetServer) -> None:
        self.server = server
        workers = self.max_subscribers + 8  # streams never take the unary calls' threads
        self._pool = futures.ThreadPoolExecutor(max_workers=workers, thread_name_prefix="xrtk-pcservice")
        srv = grpc.server(
            self._pool,
            options=[("grpc.so_reuseport", 0)],  # a second service on the port must fail, not share it
            maximum_concurrent_rpcs=workers,
        )
        pb_grpc.add_EAServiceServicer_to_server(self, srv)
        wanted = f"{'[' + self.host + ']' if ':' in self.host else self.host}:{self.requested_port}"
        try:
            port = srv.add_insecure_port(wanted)
        except RuntimeError:
            port = 0
        if not port:
            srv.stop(None)
            self._pool.shutdown(wait=False)
            raise DeviceError(
                f"pc-service: cannot listen for SDK clients on {wanted} (is the XRoboToolkit PC service "
                f"or another xrtk pc-service running? another port: --bind 127.0.0.1:PORT and "
                f"connectPort=PORT in the SDK's PXREASetting.ini)"
            )
        srv.start()
        self._grpc, self.port = srv, port
        if not ipaddress.ip_address(self.host).is_loopback:
            log.warning(
                "pc-service: SDK clients are accepted from the network on %s (no authentication)", wanted
            )
        log.info(
            "pc-service: %s for SDK clients on %s (forward: %s)", SERVICE_NAME, self.address, self.forward
        )

    def stop(self) -> None:
        with self._lock:
            subs, self._subs = self._subs, []
        for sub in subs:
            sub.close()
        if self._grpc is not None:
            self._grpc.stop(grace=1.0).wait(5.0)
            self._grpc = None
        if self._pool is not None:
            self._pool.shutdown(wait=False)  # grpc.Server.stop() leaves the executor it was given running
            self._pool = None

    def health(self) -> dict[str, Any]:
        with self._lock:
            subs = [s.info() for s in self._subs]
        return {
            "listen": self.address,
            "forward": self.forward,
            "subscribers": subs,
            "forwarded": self.forwarded,
            "bad_input": self.bad.snapshot(),
        }

    # -- from the headset server (its thread) ----------------------------------------------------
    def on_link(self, event: str, serial: str, status: int) -> None:
        if event == "found":
            self._fan_out(pb.ServerFeedback(name="deviceFind", devid=serial))
        elif event == "lost":
            with self._lock:
                self._probes.pop(serial, None)
            self._fan_out(pb.ServerFeedback(name="deviceMissing", devid=serial))
        elif event == "status":
            st = pb.DeviceStatus(devid=serial, status=status)
            self._fan_out(pb.ServerFeedback(name="deviceConnect", devstatus=st))

    def on_raw(self, serial: str, frame: Frame, recv_ns: int) -> None:
        if frame.cmd == CMD_STATE_JSON:
            if frame.payload == _TIME_TEST and not self._client_probe_answered(serial):
                return
            if not self._forwards(serial):
                return
            try:
                text = frame.payload.decode("utf-8")
            except UnicodeDecodeError:
                self.bad.add("utf8", f"from {serial}")
                text = frame.payload.decode("utf-8", "replace")
            state = pb.DeviceStateJson(devid=serial, statejson=text)
            self._fan_out(pb.ServerFeedback(name="deviceStateJson", devicestatejson=state))
        elif frame.cmd == CMD_CUSTOM_TO_PC and self._forwards(serial):
            blob = pb.DeviceBlob(devid=serial, content=frame.payload)
            self._fan_out(pb.ServerFeedback(name="deviceCustomMessage", devblob=blob))

    def _client_probe_answered(self, serial: str) -> bool:
        with self._lock:
            n = self._probes.get(serial, 0)
            if n:
                self._probes[serial] = n - 1
        return bool(n)

    def _forwards(self, serial: str) -> bool:
        if self.forward == "all" or self.server is None:
            return True
        driver = self.server.selected_serial()
        return driver is None or driver == serial

    def _fan_out(self, msg: pb.ServerFeedback) -> None:
        with self._lock:
            subs = list(self._subs)
        self.forwarded += 1
        for sub in subs:
            if not sub.put(msg):
                self.bad.add("slow_subscriber", f"pid {sub.pid} ({sub.peer})")

    # -- the RPCs (gRPC's threads) ---------------------------------------------------------------
    def SendBeat(self, request: empty_pb2.Empty, context: grpc.ServicerContext) -> empty_pb2.Empty:
        return empty_pb2.Empty()

    def WatchServerFeedback(self, request: pb.VRPid, context: grpc.ServicerContext):
        sub = self._subscribe(request.pid, context)
        if not context.add_callback(sub.close):  # the client went away or cancelled: end the stream now
            sub.close()  # it already had
        try:
            while True:
                msg = sub.next(timeout_s=1.0)
                if msg is _END:
                    return
                if msg is not None:
                    sub.sent += 1
                    yield msg
                elif not context.is_active():
                    return
        finally:
            self._unsubscribe(sub)

    def _subscribe(self, pid: int, context: grpc.ServicerContext) -> Subscriber:
        sub = Subscriber(pid, context.peer(), self.max_queue)
        with self._lock:
            if len(self._subs) >= self.max_subscribers:
                n = len(self._subs)
            else:
                n = 0
                for serial in self.server.serials() if self.server is not None else []:
                    sub.put(pb.ServerFeedback(name="deviceFind", devid=serial))  # online devices first
                self._subs.append(sub)
                count = len(self._subs)
        if n:
            self.bad.add("subscriber_cap", f"pid {pid} ({sub.peer})")
            context.abort(
                grpc.StatusCode.RESOURCE_EXHAUSTED,
                f"pc-service: {n} subscribers already (max_subscribers); cancel one first",
            )
        self.notify(f"subscriber pid {pid} ({sub.peer}) joined ({_subscribers(count)})")
        return sub

    def _unsubscribe(self, sub: Subscriber) -> None:
        sub.close()
        with self._lock:
            was = sub in self._subs
            if was:
                self._subs.remove(sub)
            count = len(self._subs)
        if was:
            self.notify(f"subscriber pid {sub.pid} ({sub.peer}) left ({_subscribers(count)})")

    def CancelServerFeedback(self, request: pb.VRPid, context: grpc.ServicerContext) -> empty_pb2.Empty:
        with self._lock:
            mine = [s for s in self._subs if s.pid == request.pid]
        for sub in mine:
            sub.close()  # its stream ends and unsubscribes itself
        return empty_pb2.Empty()

    def DeviceControlJson(
        self, request: pb.DeviceControlParameterJson, context: grpc.ServicerContext
    ) -> empty_pb2.Empty:
        serial = self._target(request.devid, "DeviceControlJson", context)
        try:
            json.loads(request.parameter)
        except ValueError as exc:
            self._refuse(context, "bad_json", f"DeviceControlJson: the parameter is not JSON ({exc})")
        payload = request.parameter.encode("utf-8")
        self._send(context, "DeviceControlJson", CMD_CONTROL_JSON, payload, [serial])
        if _TIME_TEST in payload:
            with self._lock:
                self._probes[serial] = self._probes.get(serial, 0) + 1
        return empty_pb2.Empty()

    def SendBytesToDevice(
        self, request: pb.DeviceBytesInfo, context: grpc.ServicerContext
    ) -> empty_pb2.Empty:
        serial = self._target(request.devid, "SendBytesToDevice", context)
        self._send(context, "SendBytesToDevice", CMD_BYTES_TO_DEVICE, request.content, [serial])
        return empty_pb2.Empty()

    def SendBytesToRoom(self, request: pb.RoomBytesInfo, context: grpc.ServicerContext) -> empty_pb2.Empty:
        serials = self.server.serials() if self.server is not None else []
        if not serials:
            self._refuse(
                context,
                "unknown_device",
                "SendBytesToRoom: no headset is connected",
                grpc.StatusCode.NOT_FOUND,
            )
        self._send(context, "SendBytesToRoom", CMD_BYTES_TO_DEVICE, request.content, serials)
        return empty_pb2.Empty()

    def _target(self, devid: str, rpc: str, context: grpc.ServicerContext) -> str:
        """The connected headset ``devid`` names (empty: the driving one, else the only one), else NOT_FOUND."""
        serials = self.server.serials() if self.server is not None else []
        serial = devid or (self.server.selected_serial() if self.server is not None else None)
        if not devid and serial not in serials and len(serials) == 1:
            serial = serials[0]  # nobody drives yet: the only headset there is
        if serial and serial in serials:
            return serial
        connected = ", ".join(sorted(serials)) or "none"
        what = (
            f"no connected headset {devid!r}" if devid else "devid is empty and no connected headset drives"
        )
        self._refuse(
            context, "unknown_device", f"{rpc}: {what} (connected: {connected})", grpc.StatusCode.NOT_FOUND
        )
        raise AssertionError("unreachable")  # _refuse raises

    def _send(
        self, context: grpc.ServicerContext, rpc: str, cmd: int, payload: bytes, serials: list[str]
    ) -> None:
        assert self.server is not None
        for serial in serials:
            try:
                sent = self.server.send_frame(cmd, payload, serial)
            except ValueError as exc:
                self._refuse(context, "too_large", f"{rpc}: {exc}")
            if not sent:  # it left since _target looked
                self._refuse(
                    context, "unknown_device", f"{rpc}: headset {serial!r} left", grpc.StatusCode.NOT_FOUND
                )

    def _refuse(
        self,
        context: grpc.ServicerContext,
        kind: str,
        message: str,
        code: grpc.StatusCode = grpc.StatusCode.INVALID_ARGUMENT,
    ) -> None:
        self.bad.add(kind, f"{message}; from {context.peer()}")
        context.abort(code, f"{message}; nothing sent")
