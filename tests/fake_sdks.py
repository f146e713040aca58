"""Fakes of vendor SDK Python APIs (ur_rtde, arx_r5_sdk, roslibpy, dynamixel_sdk) and of the Robotiq URCap socket.

Each fake records every call with its arguments, so adapter tests can check exact calls, units and
limits. Install one with :func:`install` (puts modules into ``sys.modules`` for the test only).
Shipped code never contains these.
"""

from __future__ import annotations

import math
import socketserver
import sys
import threading
import types
from typing import ClassVar

import numpy as np

# ---------------------------------------------------------------------------------------------- ur_rtde


def assert_finite(values) -> None:
    """What a vendor SDK must never receive: NaN or +-inf anywhere in a command (nested messages too)."""
    if isinstance(values, dict):
        for v in values.values():
            assert_finite(v)
    elif isinstance(values, (list, tuple, np.ndarray)):
        for v in values:
            assert_finite(v)
    elif isinstance(values, (int, float, np.floating)):
        assert math.isfinite(values), f"non-finite value {values!r} reached the SDK"


class FakeRTDEControl:
    instances: ClassVar[list[FakeRTDEControl]] = []

    def __init__(self, host, frequency=500.0, *args):
        self.host, self.frequency = host, frequency
        self.calls: list[tuple] = [("__init__", host, frequency)]
        self.connected = True
        self.receive: FakeRTDEReceive | None = None
        FakeRTDEControl.instances.append(self)
        for r in FakeRTDEReceive.instances:
            if r.host == host:
                self.receive = r

    def servoJ(self, q, speed, acceleration, time, lookahead_time, gain):
        assert isinstance(q, list) and len(q) == 6 and all(isinstance(v, float) for v in q)
        assert_finite(q)
        self.calls.append(("servoJ", list(q), speed, acceleration, time, lookahead_time, gain))
        if self.receive is not None:
            self.receive.q = np.array(q)  # a perfect arm
        return True

    def servoStop(self, a=10.0):
        self.calls.append(("servoStop", a))
        return True

    def stopScript(self):
        self.calls.append(("stopScript",))

    def disconnect(self):
        self.calls.append(("disconnect",))
        self.connected = False

    def isProgramRunning(self):
        return self.connected

    def names(self):
        return [c[0] for c in self.calls]


class FakeRTDEReceive:
    instances: ClassVar[list[FakeRTDEReceive]] = []

    def __init__(self, host, frequency=500.0, *args):
        self.host, self.frequency = host, frequency
        self.q = np.array([0.0, -1.5, 1.5, -1.57, -1.57, 0.0])
        self.disconnected = False
        FakeRTDEReceive.instances.append(self)

    def getActualQ(self):
        return list(self.q)

    def getActualQd(self):
        return [0.0] * 6

    def disconnect(self):
        self.disconnected = True


def ur_modules() -> dict[str, types.ModuleType]:
    FakeRTDEControl.instances.clear()
    FakeRTDEReceive.instances.clear()
    c = types.ModuleType("rtde_control")
    c.RTDEControlInterface = FakeRTDEControl
    r = types.ModuleType("rtde_receive")
    r.RTDEReceiveInterface = FakeRTDEReceive
    return {"rtde_control": c, "rtde_receive": r}


class FakeRobotiq:
    """A Robotiq URCap on loopback: answers SET with ack and GET with the current value; records lines."""

    def __init__(self, host: str = "127.0.0.1"):
        self.host = host
        self.lines: list[str] = []
        self.vars = {"ACT": 0, "GTO": 0, "STA": 0, "POS": 0, "SPE": 0, "FOR": 0}
        fake = self

        class Handler(socketserver.StreamRequestHandler):
            def handle(self):
                for raw in self.rfile:
                    line = raw.decode().strip()
                    fake.lines.append(line)
                    parts = line.split()
                    if parts[0] == "SET":
                        for k, v in zip(parts[1::2], parts[2::2]):
                            fake.vars[k] = int(v)
                        if fake.vars["ACT"] == 1:
                            fake.vars["STA"] = 3
                        self.wfile.write(b"ack\n")
                    elif parts[0] == "GET":
                        self.wfile.write(f"{parts[1]} {fake.vars[parts[1]]}\n".encode())

        self.server = socketserver.ThreadingTCPServer((host, 0), Handler)
        self.server.daemon_threads = True
        self.port = self.server.server_address[1]
        self.thread = threading.Thread(target=self.server.serve_forever, daemon=True)
        self.thread.start()

    def close(self):
        self.server.shutdown()
        self.server.server_close()


# ---------------------------------------------------------------------------------------------- arx_r5_sdk


class FakeSingleArm:
    """arx_r5_sdk.SingleArm: 6 joints + gripper in get_joint_positions()."""

    instances: ClassVar[list[FakeSingleArm]] = []

    def __init__(self, config):
        self.config = dict(config)
        self.calls: list[tuple] = [("__init__", dict(config))]
        self.q = np.zeros(7)
        FakeSingleArm.instances.append(self)

    def set_joint_positions(self, positions, **kw):
        positions = list(positions)
        assert len(positions) == 6
        assert_finite(positions)
        self.calls.append(("set_joint_positions", positions))
        self.q[:6] = positions
        return True

    def set_catch_pos(self, pos):
        assert_finite(pos)
        self.calls.append(("set_catch_pos", pos))
        self.q[6] = pos

    def get_joint_positions(self, joint_names=None):
        return self.q.copy()

    def get_joint_velocities(self, joint_names=None):
        return np.zeros(7)

    def gravity_compensation(self):
        self.calls.append(("gravity_compensation",))
        return True

    def go_home(self):
        self.calls.append(("go_home",))
        return True

    def protect_mode(self):
        self.calls.append(("protect_mode",))
        return True

    def names(self):
        return [c[0] for c in self.calls]


def arx_modules() -> dict[str, types.ModuleType]:
    FakeSingleArm.instances.clear()
    m = types.ModuleType("arx_r5_sdk")
    m.SingleArm = FakeSingleArm
    return {"arx_r5_sdk": m}


# ---------------------------------------------------------------------------------------------- roslibpy


class FakeRos:
    instances: ClassVar[list[FakeRos]] = []
    #: topic -> message the "robot" sends as soon as someone subscribes
    feedback: ClassVar[dict[str, dict]] = {}

    def __init__(self, host, port=None, is_secure=False):
        self.host, self.port = host, port
        self.is_connected = False
        self.topics: dict[str, FakeTopic] = {}
        self.terminated = False
        FakeRos.instances.append(self)

    def run(self, timeout=None):
        self.is_connected = True

    def close(self):
        self.is_connected = False
        self.closed = True

    def terminate(self):
        self.terminated = True
        self.is_connected = False


class FakeTopic:
    def __init__(self, ros, name, message_type, **kw):
        self.ros, self.name, self.message_type = ros, name, message_type
        self.published: list[dict] = []
        self.callbacks = []
        self.advertised = False
        ros.topics[name] = self

    def advertise(self):
        self.advertised = True

    def unadvertise(self):
        self.advertised = False

    def publish(self, message):
        assert self.advertised, f"publish on {self.name} before advertise()"
        assert_finite(message)
        self.published.append(dict(message))

    def subscribe(self, callback):
        self.callbacks.append(callback)
        if self.name in FakeRos.feedback:
            callback(FakeRos.feedback[self.name])

    def unsubscribe(self):
        self.callbacks.clear()

    def feed(self, msg: dict):
        """Deliver a message as rosbridge would (from the robot)."""
        for cb in list(self.callbacks):
            cb(msg)


def Message(values=None):
    return dict(values or {})


def roslibpy_modules() -> dict[str, types.ModuleType]:
    FakeRos.instances.clear()
    m = types.ModuleType("roslibpy")
    m.Ros, m.Topic, m.Message = FakeRos, FakeTopic, Message
    return {"roslibpy": m}


# ---------------------------------------------------------------------------------------------- dynamixel_sdk

COMM_SUCCESS = 0


class FakeDxlBus:
    """The servos on the bus: id -> control table (address -> value)."""

    def __init__(self, ids):
        self.table = {i: {11: 3, 64: 0, 116: 2048, 132: 2048, 112: 0} for i in ids}
        self.log: list[tuple] = []


class FakePortHandler:
    bus: FakeDxlBus | None = None
    instances: ClassVar[list[FakePortHandler]] = []

    def __init__(self, port_name):
        self.port_name = port_name
        self.opened = False
        self.baud = None
        FakePortHandler.instances.append(self)

    def openPort(self):
        self.opened = True
        return True

    def setBaudRate(self, baud):
        self.baud = baud
        return True

    def closePort(self):
        self.opened = False


class FakePacketHandler:
    def __init__(self, version):
        self.version = version

    def write1ByteTxRx(self, port, dxl_id, address, data):
        FakePortHandler.bus.log.append(("write1", dxl_id, address, data))
        FakePortHandler.bus.table[dxl_id][address] = data
        return COMM_SUCCESS, 0

    def write4ByteTxRx(self, port, dxl_id, address, data):
        FakePortHandler.bus.log.append(("write4", dxl_id, address, data))
        FakePortHandler.bus.table[dxl_id][address] = data
        return COMM_SUCCESS, 0

    def read4ByteTxRx(self, port, dxl_id, address):
        return FakePortHandler.bus.table[dxl_id][address], COMM_SUCCESS, 0

    def getTxRxResult(self, result):
        return "[TxRxResult] Communication success!" if result == COMM_SUCCESS else "[TxRxResult] failed"

    def getRxPacketError(self, error):
        return "" if error == 0 else "[RxPacketError] error"


class FakeGroupSyncWrite:
    def __init__(self, port, ph, start_address, data_length):
        self.address, self.length = start_address, data_length
        self.params: dict[int, list[int]] = {}

    def addParam(self, dxl_id, data):
        assert len(data) == self.length and all(0 <= b <= 255 for b in data)
        self.params[dxl_id] = list(data)
        return True

    def txPacket(self):
        for i, data in self.params.items():
            value = int.from_bytes(bytes(data), "little")
            FakePortHandler.bus.log.append(("sync_write", i, self.address, value))
            FakePortHandler.bus.table[i][self.address] = value
            if self.address == 116 and FakePortHandler.bus.table[i][64] == 1:
                FakePortHandler.bus.table[i][132] = value  # a perfect servo
        return COMM_SUCCESS

    def clearParam(self):
        self.params.clear()


class FakeGroupSyncRead:
    def __init__(self, port, ph, start_address, data_length):
        self.address, self.length = start_address, data_length
        self.ids: list[int] = []

    def addParam(self, dxl_id):
        self.ids.append(dxl_id)
        return True

    def txRxPacket(self):
        return COMM_SUCCESS

    def isAvailable(self, dxl_id, address, data_length):
        return dxl_id in self.ids and address == self.address

    def getData(self, dxl_id, address, data_length):
        return FakePortHandler.bus.table[dxl_id][address]


def dynamixel_modules(ids) -> dict[str, types.ModuleType]:
    FakePortHandler.instances.clear()
    FakePortHandler.bus = FakeDxlBus(ids)
    m = types.ModuleType("dynamixel_sdk")
    m.PortHandler, m.PacketHandler = FakePortHandler, FakePacketHandler
    m.GroupSyncWrite, m.GroupSyncRead = FakeGroupSyncWrite, FakeGroupSyncRead
    m.COMM_SUCCESS = COMM_SUCCESS
    m.DXL_LOBYTE = lambda w: w & 0xFF
    m.DXL_HIBYTE = lambda w: (w >> 8) & 0xFF
    m.DXL_LOWORD = lambda dw: dw & 0xFFFF
    m.DXL_HIWORD = lambda dw: (dw >> 16) & 0xFFFF
    return {"dynamixel_sdk": m}


def install(monkeypatch, modules: dict[str, types.ModuleType]) -> None:
    for name, mod in modules.items():
        monkeypatch.setitem(sys.modules, name, mod)
