"""``xrtk pc-service``: the headset server plus the SDK clients' gRPC service, until Ctrl-C.

It prints where it listens (SDK clients, headsets), each headset that connects or leaves, and
each SDK subscriber that joins or leaves with the count; Ctrl-C (or SIGTERM) stops both sides
cleanly and prints what was forwarded.
"""

from __future__ import annotations

import argparse
import signal
import threading
from typing import Any

from xrtk.argtypes import at_least, seconds
from xrtk.hookspecs import Benchmark, Command, hookimpl


def add_arguments(p: argparse.ArgumentParser) -> None:
    from xrtk.devices.xrobotoolkit.pcservice import DEFAULT_BIND

    p.add_argument(
        "--bind",
        default=DEFAULT_BIND,
        metavar="IP:PORT",
        help=f"where SDK clients connect (default {DEFAULT_BIND}, the SDK's default; another port "
        "needs connectPort in the SDK's PXREASetting.ini)",
    )
    p.add_argument("--headset-bind", default="0.0.0.0", help="address headsets connect to (default 0.0.0.0)")
    p.add_argument(
        "--headset-port",
        type=int,
        default=63901,
        help="TCP port headsets connect to (default 63901, fixed in the app)",
    )
    p.add_argument(
        "--profile", choices=("pico", "quest"), default="pico", help="headset profile (default pico)"
    )
    p.add_argument(
        "--serial", default="", help="only this headset drives (default: the first to send tracking)"
    )
    p.add_argument(
        "--allow-serial", action="append", default=[], metavar="SN", help="accept only this serial (repeat)"
    )
    p.add_argument(
        "--allow-address",
        action="append",
        default=[],
        metavar="IP/NET",
        help="accept only headsets from this address or network (repeat)",
    )
    p.add_argument(
        "--no-discovery", action="store_true", help="do not broadcast this PC's address to headsets"
    )
    p.add_argument(
        "--forward",
        choices=("driving", "all"),
        default="driving",
        help="whose state SDK clients get: the driving headset's only (default) or every headset's",
    )
    p.add_argument(
        "--max-subscribers",
        type=at_least(1),
        default=16,
        help="WatchServerFeedback streams at most (default 16)",
    )
    p.add_argument(
        "--duration", type=seconds, default=0.0, metavar="S", help="stop after S seconds (0: Ctrl-C)"
    )


def run(args: argparse.Namespace) -> int:
    from xrtk.devices.xrobotoolkit.pcservice import load_service
    from xrtk.devices.xrobotoolkit.server import PICO, QUEST, HeadsetServer, ServerSettings
    from xrtk.settings import from_dict

    service = load_service()
    settings = from_dict(
        ServerSettings,
        {
            "bind": args.headset_bind,
            "port": args.headset_port,
            "serial": args.serial,
            "allow_serials": args.allow_serial,
            "allow_addresses": args.allow_address,
            "discovery": not args.no_discovery,
        },
        file="command line",
    )
    svc = service.PCService(args.bind, args.forward, args.max_subscribers, notify=_say)
    server = HeadsetServer(
        settings,
        QUEST if args.profile == "quest" else PICO,
        on_raw=svc.on_raw,
        on_link=_printing(svc.on_link),
    )
    stop = threading.Event()
    previous = signal.signal(signal.SIGTERM, lambda *_: stop.set())
    server.start()
    try:
        svc.start(server)
        discovery = "discovery on" if settings.discovery else "discovery off"
        _say(f"SDK clients: {svc.address} ({service.SERVICE_NAME}, forward: {svc.forward})")
        _say(f"headsets: {settings.bind}:{server.port} ({discovery}); Ctrl-C stops")
        try:
            stop.wait(args.duration or None)
        except KeyboardInterrupt:
            pass
    finally:
        signal.signal(signal.SIGTERM, previous)
        svc.stop()
        server.stop()
    quiet = server.bad.quiet  # normal operation (e.g. superseded tracking frames), not bad input
    bad = {**svc.bad.snapshot(), **{k: n for k, n in server.bad.snapshot().items() if k not in quiet}}
    _say(f"stopped: {svc.forwarded} messages forwarded" + (f"; bad input {bad}" if bad else ""))
    return 0


def _say(text: str) -> None:
    print(f"pc-service: {text}", flush=True)


def _printing(on_link: Any) -> Any:
    """``on_link`` that also prints each headset arriving and leaving."""

    def both(event: str, serial: str, status: int) -> None:
        if event == "found":
            _say(f"headset {serial} connected")
        elif event == "lost":
            _say(f"headset {serial} left")
        on_link(event, serial, status)

    return both


@hookimpl
def xrtk_cli_commands() -> list[Command]:
    return [
        Command(
            "pc-service",
            "be the XRoboToolkit PC service: headsets connect as usual, official SDK scripts over gRPC",
            add_arguments,
            run,
        )
    ]


def _run_bench(args: argparse.Namespace) -> dict[str, Any]:
    from xrtk.devices.xrobotoolkit.pcservice import bench, load_service

    load_service()  # a clear error without grpcio
    return bench.run_bench(args)


def _bench_arguments(p: argparse.ArgumentParser) -> None:
    from xrtk.devices.xrobotoolkit.pcservice import bench

    bench.add_arguments(p)


@hookimpl
def xrtk_benchmarks() -> list[Benchmark]:
    return [
        Benchmark(
            "pc-service",
            "headset -> SDK clients through xrtk pc-service (gRPC, 1 and N subscribers, the official wheel) vs the link alone",
            _run_bench,
            _bench_arguments,
        )
    ]
