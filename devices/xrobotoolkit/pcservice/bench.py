"""``xrtk bench pc-service``: what the gRPC hop adds between the headset and SDK clients.

A loopback headset (in this process) sends full tracking frames (head, controllers, both hands,
24 body joints, 3 trackers: 16 kB, under the C SDK's 16352-byte limit) at 90 Hz into a
:class:`HeadsetServer` with the :class:`PCService` on it. Measured from the moment the frame's
last byte is written:

* **baseline**: the frame handed to the server's ``on_raw`` callback (the headset link alone, what
  any PC service must do first);
* **gRPC, N subscribers**: the ``deviceStateJson`` message read by SDK clients in other processes
  (the committed stubs; N = 1 and ``--subscribers``), every message to every subscriber;
* **official wheel**: the frame's ``timeStampNs`` seen by ``get_time_stamp_ns()`` of the real
  ``xrobotoolkit-sdk`` wheel in another process (polled without sleeping), when it is installed.

One clock for all processes (``time.monotonic_ns``, CLOCK_MONOTONIC). The issue sets no target for
this hop; the rows are for comparison (``vs_baseline`` = median / the baseline's median).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from xrtk.argtypes import at_least, positive_seconds

RATE_HZ = 90.0
STAMP0 = 1_733_287_634_000_000_000  # timeStampNs of frame 0; frame i carries STAMP0 + i

#: an SDK client over the committed stubs: records (receive time, key of the payload) per message
GRPC_CLIENT = r"""
import hashlib, json, sys, time, grpc
from xrtk.devices.xrobotoolkit.pcservice import PXREAService_pb2 as pb, PXREAService_pb2_grpc as pg
address, pid, count, out, limit = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), sys.argv[4], float(sys.argv[5])
got = []
with grpc.insecure_channel(address) as ch:
    stream = pg.EAServiceStub(ch).WatchServerFeedback(pb.VRPid(pid=pid), timeout=limit)
    try:
        for m in stream:
            if m.name == "deviceStateJson":
                t = time.monotonic_ns()
                got.append((t, hashlib.blake2b(m.devicestatejson.statejson.encode(), digest_size=8).hexdigest()))
                if len(got) >= count:
                    break
    except grpc.RpcError:
        pass
    stream.cancel()
open(out, "w").write(json.dumps(got))
"""

#: the official wheel: records (receive time, timeStampNs) at each change of get_time_stamp_ns()
WHEEL_CLIENT = r"""
import json, sys, time
import xrobotoolkit_sdk as xrt
last_stamp, out, limit = int(sys.argv[1]), sys.argv[2], float(sys.argv[3])
xrt.init()
got, prev, end = [], 0, time.monotonic() + limit
while time.monotonic() < end:
    s = xrt.get_time_stamp_ns()
    if s != prev:
        got.append((time.monotonic_ns(), s))
        prev = s
        if s >= last_stamp:
            break
xrt.close()
open(out, "w").write(json.dumps(got))
"""


def _key(payload: bytes) -> str:
    return hashlib.blake2b(payload, digest_size=8).hexdigest()


def _payloads(n: int) -> list[bytes]:
    from xrtk.devices.xrobotoolkit.emulator import full_frame
    from xrtk.devices.xrobotoolkit.encode import tracking_payload

    out = []
    for i in range(n):
        f = full_frame(2.0 + i / RATE_HZ, seed=i % 7)
        f.device_stamp_ns = STAMP0 + i
        out.append(tracking_payload(f))
    return out


def _row(case: str, lat_ns: list[int], base: float, sent: int, **more: Any) -> dict[str, Any]:
    from xrtk.stats import percentiles_us

    s = percentiles_us(lat_ns)
    return {
        "case": case,
        "median_us": s["median_us"],
        "p99_us": s["p99_us"],
        "vs_baseline": round(s["median_us"] / base, 2) if base else 1.0,
        "n": s["n"],
        "lost": sent - s["n"],
        **more,
    }


def _run_case(
    payloads: list[bytes], clients: list[list[str]], cwd: Path, limit_s: float
) -> tuple[list[int], list[Any]]:
    """Stream ``payloads`` at 90 Hz once ``clients`` (argv lists) have subscribed; the send times
    and each client's records."""
    from xrtk.devices.xrobotoolkit.emulator import HeadsetEmulator
    from xrtk.devices.xrobotoolkit.pcservice.service import PCService
    from xrtk.devices.xrobotoolkit.server import HeadsetServer, ServerSettings

    raw_ns: dict[str, int] = {}

    def on_raw(serial: str, frame: Any, recv_ns: int) -> None:
        if frame.cmd == 0x6D:
            raw_ns.setdefault(_key(frame.payload), time.monotonic_ns())
        svc.on_raw(serial, frame, recv_ns)

    svc = PCService("127.0.0.1:0", max_subscribers=max(16, len(clients)))
    server = HeadsetServer(
        ServerSettings(bind="127.0.0.1", port=0, discovery=False, rtt_interval_s=0.0),
        on_raw=on_raw,
        on_link=svc.on_link,
    )
    server.start()
    procs: list[subprocess.Popen] = []
    sent: list[int] = []
    try:
        svc.start(server)
        (cwd / "PXREASetting.ini").write_text(f"[Client]\nconnectAddr=127.0.0.1\nconnectPort={svc.port}\n")
        for i, argv in enumerate(clients):
            (cwd / f"client{i}.json").unlink(missing_ok=True)
            argv = [a.replace("{address}", svc.address) for a in argv]
            procs.append(subprocess.Popen(argv, cwd=cwd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE))
        with HeadsetEmulator("127.0.0.1", server.port, serial="BENCH") as hs:
            deadline = time.monotonic() + limit_s
            while len(svc.health()["subscribers"]) < len(clients):  # every client subscribed
                if time.monotonic() > deadline or any(p.poll() is not None for p in procs):
                    raise RuntimeError("bench pc-service: a client did not subscribe: " + _errors(procs))
                time.sleep(0.01)
            t0 = time.monotonic()
            for i, p in enumerate(payloads):
                delay = t0 + i / RATE_HZ - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
                hs.send_tracking(p)
                sent.append(time.monotonic_ns())
            for p in procs:
                p.wait(timeout=limit_s)
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait()
            if p.stderr is not None:
                p.stderr.close()
        svc.stop()
        server.stop()
    keys = [_key(p) for p in payloads]
    base = [raw_ns[k] - t for k, t in zip(keys, sent) if k in raw_ns]
    return sent, [base, *(_records(cwd / f"client{i}.json") for i in range(len(clients)))]


def _errors(procs: list[subprocess.Popen]) -> str:
    out = []
    for p in procs:
        if p.poll() is not None and p.stderr is not None:
            out.append((p.stderr.read() or b"").decode(errors="replace").strip().splitlines()[-1:])
    return "; ".join(" ".join(x) for x in out) or "no output"


def _records(path: Path) -> list[Any]:
    return json.loads(path.read_text()) if path.exists() else []


def run_bench(args: argparse.Namespace) -> dict[str, Any]:
    n = max(10, int(args.seconds * RATE_HZ))
    payloads = _payloads(n)
    keys = {_key(p): i for i, p in enumerate(payloads)}
    limit = args.seconds + 60.0
    rows: list[dict[str, Any]] = []
    notes: list[str] = []
    with tempfile.TemporaryDirectory(prefix="xrtk-bench-pcservice-") as tmp:
        cwd = Path(tmp)
        for k in sorted({1, args.subscribers}):
            clients = [
                [
                    sys.executable,
                    "-c",
                    GRPC_CLIENT,
                    "{address}",
                    str(100 + c),
                    str(n),
                    str(cwd / f"client{c}.json"),
                    str(limit),
                ]
                for c in range(k)
            ]
            sent, (base, *recs) = _run_case(payloads, clients, cwd, limit)
            if not rows:
                b = _row("baseline: headset link alone (frame -> on_raw)", base, 0.0, n)
                rows.append({**b, "vs_baseline": 1.0})
            lat = [t - sent[keys[key]] for rec in recs for t, key in rec if key in keys]
            rows.append(
                _row(f"gRPC deviceStateJson, {k} subscriber(s), each", lat, rows[0]["median_us"], n * k)
            )
        wheel = _wheel_problem()
        if wheel is None:
            argv = [
                sys.executable,
                "-c",
                WHEEL_CLIENT,
                str(STAMP0 + n - 1),
                str(cwd / "client0.json"),
                str(limit),
            ]
            sent, (_, rec) = _run_case(payloads, [argv], cwd, limit)
            lat = [t - sent[s - STAMP0] for t, s in rec if 0 <= s - STAMP0 < n]
            rows.append(_row("official wheel get_time_stamp_ns() (polled)", lat, rows[0]["median_us"], n))
        else:
            notes.append(f"official wheel row left out: {wheel}")
    notes += [
        (
            f"{n} full tracking frames ({len(payloads[0])} bytes) at {RATE_HZ:g} Hz, loopback; clients in their "
            "own processes; 'lost': messages a client never saw (the wheel polls the latest value: it skips some)"
        ),
        "no target in the issue for this hop: the rows compare the gRPC hop with the link alone",
    ]
    from xrtk.stats import machine_description

    return {
        "rows": rows,
        "columns": ["case", "median_us", "p99_us", "vs_baseline", "n", "lost"],
        "notes": notes,
        "machine": machine_description(),
    }


def _wheel_problem() -> str | None:
    probe = "import xrobotoolkit_sdk as x; print(x.__file__)"
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=60)
    if out.returncode != 0:
        return (out.stderr.strip().splitlines() or ["does not import"])[-1]
    return (
        None if "compat" not in Path(out.stdout.strip()).parts else "xrobotoolkit_sdk is xrtk's compat module"
    )


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--seconds", type=positive_seconds, default=5.0, help="frames to send, at 90 Hz (default 5 s)"
    )
    p.add_argument(
        "--subscribers", type=at_least(1), default=4, help="the fan-out case's subscribers (default 4)"
    )
