"""Hostile headset traffic, for tests: random blobs and structure-aware mutations of valid frames.

``hostile_traffic(rng, n)`` yields ``n`` (kind, bytes) items, each a chunk to write on one TCP
connection to the pico/quest server: random bytes, frames with a broken header, length or tail,
and tracking frames whose JSON is mutated (absurd numbers, deep nesting, wrong types, missing and
extra fields, non-ASCII digits, huge strings, duplicate keys, flipped bytes). ``flood(port, ...)``
sends such items from several loopback clients at once, reconnecting whenever the server closes
one. Both are seeded, so a failure replays. Hostile clients identify with serials starting
``HOSTILE`` and never with the good headset's serial (a serial is not a secret: a client that
knows it can replace that headset's socket; docs/xr-protocol.md, security).
"""

from __future__ import annotations

import json
import socket
import threading
from collections import Counter
from collections.abc import Callable, Iterator

import numpy as np

from xrtk.devices.xrobotoolkit.emulator import full_frame, headset_frame
from xrtk.devices.xrobotoolkit.encode import envelope, tracking_object
from xrtk.devices.xrobotoolkit.framing import (
    CMD_CONNECT,
    CMD_CUSTOM_TO_PC,
    CMD_HEARTBEAT,
    CMD_STATE_JSON,
    CMD_VERSION,
)

ABSURD_NUMBERS = [1e300, -1e300, 1e308, -1e-300, 2**63, 2**64 + 1, -(2**70), 10**40, 4.0, -40.0, 1.5, -3.0]
ABSURD_LITERALS = ["NaN", "Infinity", "-Infinity", "1e999", "-1e999", "1" + "0" * 400, "0x10", "1_000"]
FOREIGN_DIGITS = ["\u0663", "\uff13", "\u0969", "\u1813", "\U0001d7db", "\u00b3"]  # 3 in other scripts
WRONG_TYPES = ["yes", [], {}, [1, 2], {"a": 1}, True, None, "1,2,3", 1.5, -1]


def _paths(obj, prefix=()) -> list[tuple]:
    """Every (path) to a value inside a JSON-like object."""
    out = []
    items = obj.items() if isinstance(obj, dict) else enumerate(obj) if isinstance(obj, list) else ()
    for k, v in items:
        out.append(prefix + (k,))
        out += _paths(v, prefix + (k,))
    return out


def _parent(obj, path):
    for k in path[:-1]:
        obj = obj[k]
    return obj


def _deep(rng: np.random.Generator) -> str:
    depth = int(rng.choice([33, 64, 200, 1000, 3000]))
    o, c = ("[", "]") if rng.random() < 0.5 else ('{"a":', "}")
    return o * depth + "1" + c * depth * int(rng.random() < 0.8)


def _mutate_value(obj, rng: np.random.Generator) -> str:
    """Change one value of ``obj`` (in place) and return the mutation's name."""
    paths = _paths(obj)
    path = paths[int(rng.integers(len(paths)))]
    parent, key = _parent(obj, path), path[-1]
    value = parent[key]
    r = rng.random()
    if isinstance(value, str) and "," in value and r < 0.5:  # a pose / velocity string
        nums = value.split(",")
        i = int(rng.integers(len(nums)))
        if rng.random() < 0.5:
            nums[i] = str(rng.choice(FOREIGN_DIGITS)) + nums[i][1:]
            parent[key] = ",".join(nums)
            return "non-ascii digit"
        nums[i] = str(rng.choice(ABSURD_NUMBERS + ABSURD_LITERALS))
        parent[key] = ",".join(nums)
        return "absurd number in a string"
    if r < 0.35:
        parent[key] = ABSURD_NUMBERS[int(rng.integers(len(ABSURD_NUMBERS)))]
        return "absurd number"
    if r < 0.6:
        parent[key] = WRONG_TYPES[int(rng.integers(len(WRONG_TYPES)))]
        return "wrong type"
    if r < 0.75 and isinstance(parent, dict):
        del parent[key]
        return "missing field"
    if r < 0.9 and isinstance(parent, dict):
        for k in range(int(rng.choice([1, 10, 2000]))):
            parent[f"x{k}"] = k
        return "extra fields"
    parent[key] = "S" * int(rng.choice([65, 1000, 100_000]))
    return "huge string"


_BASES: list[str] = []  # a few valid tracking objects (JSON text), made once


def valid_object(rng: np.random.Generator) -> dict:
    """A fresh copy of one of 8 valid full tracking objects (head, controllers, hands, body, trackers)."""
    if not _BASES:  # flood() calls this from several threads: build the list, then swap it in at once
        _BASES[:] = [
            json.dumps(tracking_object(full_frame(1.0 + k * 0.011, seed=k), exact=False)) for k in range(8)
        ]
    return json.loads(_BASES[int(rng.integers(len(_BASES)))])


def _inner_text(rng: np.random.Generator) -> tuple[str, str]:
    obj = valid_object(rng)
    kind = _mutate_value(obj, rng) if rng.random() < 0.85 else "valid"
    text = json.dumps(obj, separators=(",", ":"), allow_nan=True)
    r = rng.random()
    if r < 0.15:  # raw-text mutations the JSON layer cannot express
        at = text.rfind(",", 0, int(rng.integers(1, len(text))))
        at = max(at, 1)
        extra = {
            0: ',"deep":' + _deep(rng),
            1: ',"Input":0,"Input":7',
            2: ',"grip":NaN',
            3: ',"predictTime":Infinity',
        }[int(rng.integers(4))]
        text = text[:at] + extra + text[at:]
        kind = "raw text: " + extra[:12]
    elif r < 0.2:
        text = text.replace("0", str(rng.choice(FOREIGN_DIGITS)), int(rng.integers(1, 5)))
        kind = "foreign digits in the JSON"
    return kind, text


def _payload(rng: np.random.Generator) -> tuple[str, bytes]:
    kind, text = _inner_text(rng)
    r = rng.random()
    if r < 0.08:
        env = '{"functionName":"Tracking","value":"x","deep":' + _deep(rng) + "}"
        return "deep envelope", env.encode()
    if r < 0.12:
        value = valid_object(rng)
        return "value not a string", json.dumps({"functionName": "Tracking", "value": value}).encode()
    if r < 0.16:
        name = "F" * int(rng.choice([10, 70, 5000]))
        return "other function", envelope(name + str(int(rng.integers(10**6))), text[:200]).encode()
    payload = bytearray(envelope("Tracking", text).encode("utf-8"))
    if r < 0.22:
        for _ in range(int(rng.integers(1, 8))):  # flipped bytes
            payload[int(rng.integers(len(payload)))] = int(rng.integers(256))
        return kind + " + flipped bytes", bytes(payload)
    if r < 0.26:
        return kind + " + truncated", bytes(payload[: int(rng.integers(1, len(payload)))])
    return kind, bytes(payload)


def _frame_level(rng: np.random.Generator, frame: bytes) -> tuple[str, bytes]:
    """Break the frame's header, length or tail (or not)."""
    r = rng.random()
    f = bytearray(frame)
    if r < 0.06:
        f[0] = int(rng.integers(256))
        return "bad head", bytes(f)
    if r < 0.12:
        f[1] = int(rng.choice([0x00, 0x5F, 0x7E, 0x99, 0xFF]))
        return "unknown command", bytes(f)
    if r < 0.2:
        n = int(rng.choice([0, 1, len(f) - 15 + 1, 2**20, 2**31, 2**32 - 1]))
        f[2:6] = (n & 0xFFFFFFFF).to_bytes(4, "little")
        return "wrong length", bytes(f)
    if r < 0.26:
        f[-1] = int(rng.integers(0xA5))
        return "bad tail", bytes(f)
    if r < 0.3:
        return "truncated frame", bytes(f[: int(rng.integers(1, len(f)))])
    return "", bytes(f)


def hostile_traffic(rng: np.random.Generator, n: int) -> Iterator[tuple[str, bytes]]:
    """``n`` seeded (kind, bytes) chunks of hostile headset traffic (see the module docstring)."""
    for _ in range(n):
        r = rng.random()
        if r < 0.1:
            blob = rng.integers(0, 256, int(rng.integers(1, 4096)), dtype=np.uint8).tobytes()
            yield "random bytes", (b"\x3f" if rng.random() < 0.5 else b"") + blob
            continue
        if r < 0.16:
            sn = str(rng.choice(["", "|", "HOSTILE\x00", "HOSTILE" + "\u0663" * 3, "HOSTILE" * 20]))
            cmd = int(rng.choice([CMD_CONNECT, CMD_VERSION, CMD_HEARTBEAT, CMD_CUSTOM_TO_PC]))
            yield "odd identification/version", headset_frame(cmd, f"{sn}|{rng.choice(['-1', '٣', 'x'])}")
            continue
        kind, payload = _payload(rng)
        level, frame = _frame_level(rng, headset_frame(CMD_STATE_JSON, payload))
        yield (f"{level}: {kind}" if level else kind), frame


def identification(rng: np.random.Generator) -> bytes:
    sn = f"HOSTILE{int(rng.integers(10**6)):06d}"
    return headset_frame(CMD_CONNECT, f"{sn}|-1") + headset_frame(CMD_VERSION, f"{sn}|1.0|6.6.6")


def flood(
    port: int,
    seed: int,
    n: int,
    clients: int = 4,
    stop: threading.Event | None = None,
    sent: Callable[[str], None] | None = None,
) -> Counter:
    """Send ``n`` hostile items from ``clients`` loopback connections at once (each identifies
    first with a HOSTILE serial in 3 of 4 connections); a connection the server closes is opened
    again. Returns how many items of each kind were written."""
    kinds: Counter = Counter()
    lock = threading.Lock()

    def client(k: int) -> None:
        rng = np.random.default_rng([seed, k])
        ident_rng = np.random.default_rng([seed, k, 1])  # reconnects must not shift the traffic's draws
        sock = None
        for kind, data in hostile_traffic(rng, n // clients):
            if stop is not None and stop.is_set():
                break
            for _attempt in range(2):
                try:
                    if sock is None:
                        sock = socket.create_connection(("127.0.0.1", port), timeout=5.0)
                        if k % 4 != 3:
                            sock.sendall(identification(ident_rng))
                    sock.sendall(data)
                    break
                except OSError:  # closed by the server (bad identification, cap, ...): reconnect
                    if sock is not None:
                        sock.close()
                    sock = None
            with lock:
                kinds[
                    kind.split(":")[0] if kind.startswith(("bad", "unknown", "wrong", "trunc")) else kind
                ] += 1
            if sent is not None:
                sent(kind)
        if sock is not None:
            sock.close()

    threads = [threading.Thread(target=client, args=(k,), name=f"hostile-{k}") for k in range(clients)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    return kinds
