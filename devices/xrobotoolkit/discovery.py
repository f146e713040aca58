"""Discovery (spec 2.2): the UDP 0x7E announcement of the PC's IPv4 address on port 29888, and local interfaces.

The official service announces every IPv4 address except those of interfaces whose *name*
contains "lo" (which also skips ``wlo1``); here an interface is skipped only when its address is
a loopback address (127.0.0.0/8), or when it is not in ``interfaces`` if that list is given. The
payload is the interface's address as ASCII; the destination is the interface's broadcast address
(or the /24 broadcast when the kernel reports none), or each of the explicit ``targets``.
"""

from __future__ import annotations

import ipaddress
import socket
import struct
import sys
from dataclasses import dataclass

from xrtk.devices.xrobotoolkit.framing import CMD_DISCOVERY, HEAD_FROM_PC, encode_frame

DISCOVERY_PORT = 29888
TCP_PORT = 63901

_SIOCGIFADDR = 0x8915
_SIOCGIFBRDADDR = 0x8919
_SIOCGIFNETMASK = 0x891B


@dataclass(frozen=True)
class Interface:
    """A local IPv4 interface: ``name``, ``address``, ``broadcast`` (dotted text)."""

    name: str
    address: str
    broadcast: str
    netmask: str = ""

    @property
    def loopback(self) -> bool:
        return ipaddress.ip_address(self.address).is_loopback


def _ioctl_addr(sock: socket.socket, name: str, request: int) -> str | None:
    import fcntl

    try:
        packed = struct.pack("256s", name.encode()[:15])
        res = fcntl.ioctl(sock.fileno(), request, packed)
        return socket.inet_ntoa(res[20:24])
    except OSError:
        return None


def _slash24(addr: str) -> str:
    return addr.rsplit(".", 1)[0] + ".255"


def local_interfaces() -> list[Interface]:
    """Every local interface with an IPv4 address (Linux: ioctl per interface; elsewhere: host name lookup)."""
    out: list[Interface] = []
    if sys.platform.startswith("linux"):
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            for _idx, name in socket.if_nameindex():
                addr = _ioctl_addr(s, name, _SIOCGIFADDR)
                if not addr:
                    continue
                mask = _ioctl_addr(s, name, _SIOCGIFNETMASK) or ""
                brd = _ioctl_addr(s, name, _SIOCGIFBRDADDR)
                if not brd or brd == "0.0.0.0":
                    brd = _slash24(addr)
                out.append(Interface(name, addr, brd, mask))
        finally:
            s.close()
        return out
    try:
        addrs = {ai[4][0] for ai in socket.getaddrinfo(socket.gethostname(), None, socket.AF_INET)}
    except OSError:
        addrs = set()
    return [Interface(a, a, _slash24(a)) for a in sorted(addrs)]


def announce_targets(
    interfaces: list[str] | tuple[str, ...] = (),
    targets: list[str] | tuple[str, ...] = (),
    advertise: str = "",
) -> list[tuple[str, str]]:
    """(payload address, destination) pairs for one announcement round."""
    if targets:
        pairs = []
        for dest in targets:
            addr = advertise or route_address(dest)
            pairs.append((addr, dest))
        return pairs
    pairs = []
    for itf in local_interfaces():
        if interfaces and itf.name not in interfaces and itf.address not in interfaces:
            continue
        if itf.loopback and not interfaces:
            continue
        pairs.append((advertise or itf.address, itf.broadcast))
    return pairs


def route_address(dest: str) -> str:
    """The local address the kernel would use to reach ``dest`` (no packet is sent)."""
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        s.connect((dest, 9))
        return s.getsockname()[0]
    except OSError:
        return "127.0.0.1" if ipaddress.ip_address(dest).is_loopback else "0.0.0.0"
    finally:
        s.close()


def discovery_frame(address: str) -> bytes:
    """The 0x7E datagram announcing ``address``."""
    return encode_frame(CMD_DISCOVERY, address.encode("ascii"), head=HEAD_FROM_PC)


class Announcer:
    """Sends one 0x7E datagram per (address, destination) each time :meth:`announce` is called."""

    def __init__(
        self,
        port: int = DISCOVERY_PORT,
        interfaces: list[str] | tuple[str, ...] = (),
        targets: list[str] | tuple[str, ...] = (),
        advertise: str = "",
    ):
        self.port = port
        self.interfaces = tuple(interfaces)
        self.targets = tuple(targets)
        self.advertise = advertise
        self.sent = 0
        self.errors = 0
        self.last_error = ""
        self.last_round: list[tuple[str, str]] = []
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_BROADCAST, 1)
        self.sock.setblocking(False)

    def announce(self) -> int:
        pairs = announce_targets(self.interfaces, self.targets, self.advertise)
        n = 0
        for addr, dest in pairs:
            try:
                self.sock.sendto(discovery_frame(addr), (dest, self.port))
                n += 1
            except OSError as exc:
                self.errors += 1
                self.last_error = f"{dest}: {exc}"
        self.sent += n
        self.last_round = pairs
        return n

    def close(self) -> None:
        self.sock.close()
