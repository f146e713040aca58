"""``xrtk xr dump|monitor|record``, ``xrtk doctor`` and ``xrtk bench xr``.

``xrtk xr dump`` prints decoded frames as JSON lines (schema: :mod:`xrtk.devices.xrobotoolkit.schema`,
documented in docs/xr-protocol.md); ``xrtk xr monitor`` is a live view of the connected headsets;
``xrtk xr record`` writes an xrtk raw XR session log (format: :mod:`xrtk.devices.replay`).
Status lines go to stderr so that stdout stays machine-readable.
"""

from __future__ import annotations

import argparse
import json
import os
import queue
import shutil
import socket
import sys
import threading
import time
from typing import Any

from xrtk.argtypes import at_least, positive_seconds, seconds
from xrtk.errors import ConfigError
from xrtk.hookspecs import Benchmark, Command, hookimpl
from xrtk.stats import machine_description


def _eprint(*a: Any) -> None:
    print(*a, file=sys.stderr, flush=True)


# ---- building a source from the command line ----------------------------------------------------


def _add_source_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--source",
        choices=("pico", "quest", "webxr", "replay"),
        help="headset profile to listen as (webxr: serve the page for the headset's browser), or replay "
        "a file without opening any socket (default: replay with --file, else pico)",
    )
    p.add_argument(
        "--file",
        metavar="PATH",
        help="replay this xrtk XR log or trackingData_*.txt (default with --source replay: the built-in session)",
    )
    p.add_argument("--bind", default="0.0.0.0", help="listen address (default 0.0.0.0)")
    p.add_argument(
        "--port", type=int, default=None, help="TCP port (default 63901, the app's fixed port; webxr: 8443)"
    )
    p.add_argument("--serial", default="", help="use this headset when several connect")
    p.add_argument(
        "--allow-serial", action="append", default=[], metavar="SN", help="accept only this serial (repeat)"
    )
    p.add_argument(
        "--allow-address",
        action="append",
        default=[],
        metavar="IP/NET",
        help="accept only connections from this address or network (repeat)",
    )
    p.add_argument(
        "--no-discovery", action="store_true", help="do not broadcast this PC's address to headsets"
    )
    w = p.add_argument_group("webxr (--source webxr)")
    w.add_argument(
        "--tls",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="serve the page over HTTPS (default; --no-tls: plain HTTP, WebXR only on localhost)",
    )
    w.add_argument("--token", default="", help="session token of the page URL (default: a new one)")
    w.add_argument("--cert", default="", help="your own certificate (PEM; default: the generated one)")
    w.add_argument("--key", default="", help="the key of --cert (PEM)")


def _resolve_source(args: argparse.Namespace) -> None:
    """``--file`` means replay; a headset profile with ``--file`` is a mistake."""
    if args.source is None:
        args.source = "replay" if args.file else "pico"
    elif args.file and args.source != "replay":
        raise ConfigError(f"--file replays a file: use it with --source replay, not --source {args.source}")
    if args.port is None:
        args.port = 8443 if args.source == "webxr" else 63901


def _server_settings(args: argparse.Namespace):
    from xrtk.devices.xrobotoolkit.server import ServerSettings
    from xrtk.settings import from_dict

    return from_dict(
        ServerSettings,
        {
            "bind": args.bind,
            "port": args.port,
            "serial": args.serial,
            "allow_serials": args.allow_serial,
            "allow_addresses": args.allow_address,
            "discovery": not args.no_discovery,
        },
        file="command line",
    )


#: seconds without a frame between two "waiting for a headset" lines
WAIT_NOTICE_S = 5.0


class _WaitNotice:
    """Says on stderr, every WAIT_NOTICE_S without a frame, that the command is still waiting for a headset."""

    def __init__(self, command: str, srv) -> None:
        self.text = (
            f"xrtk xr {command}: waiting for a headset on {srv.settings.bind}:{srv.port} (see xrtk doctor)"
        )
        self.last = time.monotonic()

    def frame(self) -> None:
        self.last = time.monotonic()

    def idle(self) -> None:
        if time.monotonic() - self.last >= WAIT_NOTICE_S:
            _eprint(self.text)
            self.last = time.monotonic()


def _replay_source(args: argparse.Namespace):
    """The ``--source replay`` file (or the built-in session), connected; no socket is opened."""
    from xrtk.devices.replay import ReplaySettings, ReplaySource
    from xrtk.settings import from_dict

    src = ReplaySource(
        from_dict(ReplaySettings, {"path": args.file or "", "loop": False, "speed": 0.0}, file="command line")
    )
    src.connect()
    return src


class _WebXRListener:
    """The ``webxr`` source, started, in the shape the commands use of a headset server."""

    def __init__(self, args: argparse.Namespace, on_frame=None) -> None:
        from xrtk.devices.webxr.source import WebXRSettings, WebXRSource
        from xrtk.settings import from_dict

        settings = from_dict(
            WebXRSettings,
            {
                "bind": args.bind,
                "port": args.port,
                "tls": args.tls,
                "token": args.token,
                "cert": args.cert,
                "key": args.key,
            },
            file="command line",
        )
        self.src = WebXRSource(settings, on_frame=on_frame)
        self.src.connect()
        self.settings = settings

    @property
    def port(self) -> int:
        return self.src.port

    def health(self) -> dict[str, Any]:
        return self.src.health()

    def stop(self) -> None:
        self.src.close()


def _headset_server(args: argparse.Namespace, **kw):
    from xrtk.devices.xrobotoolkit.server import PICO, QUEST, HeadsetServer

    if args.source == "webxr":
        return _WebXRListener(args, **kw)

    srv = HeadsetServer(_server_settings(args), QUEST if args.source == "quest" else PICO, **kw)
    srv.start()
    _eprint(
        f"xrtk xr: listening as {args.source} on {args.bind}:{srv.port}"
        f"{'' if args.no_discovery else ' (announcing on UDP 29888)'}; `xrtk doctor` shows the address to enter"
    )
    return srv


# ---- xrtk xr dump ---------------------------------------------------------------------------------


def cmd_dump(args: argparse.Namespace) -> int:
    from xrtk.devices.xrobotoolkit.schema import frame_to_dict

    out = sys.stdout
    n = 0
    end = time.monotonic() + args.duration if args.duration else None
    if args.source == "replay":
        src = _replay_source(args)
        try:
            for f in src.frames_iter():
                out.write(json.dumps(frame_to_dict(f, None)) + "\n")
                n += 1
                if args.count and n >= args.count:
                    break
        finally:
            src.close()
        out.flush()
        return 0
    q: queue.Queue = queue.Queue(maxsize=2000)

    def on_frame(serial: str, frame) -> None:
        try:
            q.put_nowait((serial, frame))
        except queue.Full:
            pass

    srv = _headset_server(args, on_frame=on_frame)
    notice = _WaitNotice("dump", srv)
    try:
        while not (args.count and n >= args.count) and not (end and time.monotonic() >= end):
            try:
                serial, frame = q.get(timeout=0.2)
            except queue.Empty:
                notice.idle()
                continue
            notice.frame()
            out.write(json.dumps(frame_to_dict(frame, serial)) + "\n")
            out.flush()
            n += 1
    except KeyboardInterrupt:
        pass
    finally:
        srv.stop()
    return 0


# ---- xrtk xr monitor ------------------------------------------------------------------------------


def _rate(hz: float | None) -> str:
    return "n/a" if hz is None else f"{hz:.0f}"  # None: a section this headset cannot send


def _button_text(buttons: dict[str, dict[str, Any]]) -> str:
    out = []
    for side, b in buttons.items():
        pressed = [k for k in ("primary", "secondary", "menu", "axis_click") if b[k]]
        out.append(
            f"{side[0].upper()}: grip {b['grip']:.2f} trig {b['trigger']:.2f} axis {b['axis'][0]:+.2f},"
            f"{b['axis'][1]:+.2f} {' '.join(pressed)}"
        )
    return " | ".join(out)


def _headset_row(h: dict[str, Any]) -> dict[str, str]:
    r = h["rates_hz"]
    return {
        "serial": h["serial"] or "(unidentified)",
        "drives": "yes" if h.get("driving") else "",
        "address": h["address"],
        "app": h["app_version"],
        "Hz": _rate(r["frames"]),
        "head": _rate(r["head"]),
        "ctrl": _rate(r["controllers"]),
        "hands": f"{_rate(r['hands'])}/{_rate(r['hands_fresh'])}",
        "body": _rate(r["body"]),
        "trk": _rate(r["trackers"]),
        "age ms": "-" if h["frame_age_s"] is None else f"{h['frame_age_s'] * 1e3:.0f}",
        "rtt ms": "-" if h["rtt_ms"] is None else f"{h['rtt_ms']:.1f}",
        "buttons": _button_text(h["buttons"]),
    }


def _counts(title: str, counts: dict[str, int]) -> list[str]:
    return [f"{title}: " + ", ".join(f"{k} {v}" for k, v in counts.items())] if counts else []


def render_monitor(health: dict[str, Any]) -> str:
    """The monitor screen for one ``HeadsetServer.health()`` snapshot (or :func:`replay_health`)."""
    from xrtk.stats import format_table

    lines = [
        (
            f"xrtk xr monitor  {health['profile']} on {health['listen']}  selected: {health['selected'] or '-'}  "
            f"accepted {health['accepted']}  refused {health['refused']}  disconnects {health['disconnects']}"
        )
    ]
    if health.get("url"):  # webxr: the page to open (the start line scrolls away under the screen)
        lines.append(f"page: {health['url']}")
    dev = health.get("device")
    if dev:
        unsupported = f"; never sends {', '.join(dev['unsupported'])} (n/a)" if dev["unsupported"] else ""
        lines.append(f"{dev['model']}: predictTime is {dev['predict_time']}{unsupported}")
    rows = [_headset_row(h) for h in health["headsets"]]
    lines.append(format_table(rows) if rows else "(no headset connected: enter this PC's address in the app)")
    lines += _counts("bad input", health["bad_input"])
    lines += _counts("implausible", health.get("implausible", {}))
    if health.get("discovery"):
        lines.append("discovery: " + (", ".join(health["discovery"]["last"]) or "no interface"))
    return "\n".join(lines)


def _show(screen: str) -> None:
    if sys.stdout.isatty():
        sys.stdout.write("\x1b[H\x1b[2J")
    print(screen, flush=True)


def cmd_monitor(args: argparse.Namespace) -> int:
    if args.source == "replay":
        return _monitor_replay(args)
    srv = _headset_server(args)
    end = time.monotonic() + args.duration if args.duration else None
    try:
        while True:
            _show(render_monitor(srv.health()))
            if args.once or (end and time.monotonic() >= end):
                break
            time.sleep(args.interval)
    except KeyboardInterrupt:
        pass
    finally:
        srv.stop()
    return 0


def _buttons(frame) -> dict[str, dict[str, Any]]:
    out = {}
    for side in ("left", "right"):
        c = frame.controller(side)
        if c is not None:
            out[side] = {
                "grip": c.grip,
                "trigger": c.trigger,
                "axis": [float(c.axis[0]), float(c.axis[1])],
                **{k: getattr(c, k) for k in ("primary", "secondary", "menu", "axis_click")},
            }
    return out


def replay_health(src, rates: dict[str, float], frame, age_s: float | None) -> dict[str, Any]:
    """A monitor snapshot (the shape of ``HeadsetServer.health()``) of a file being replayed."""
    head = {
        "serial": src.serial or "(file)",
        "driving": True,
        "address": "(file)",
        "app_version": "",
        "rates_hz": rates,
        "frame_age_s": age_s,
        "rtt_ms": None,
        "buttons": _buttons(frame) if frame is not None else {},
    }
    return {
        "profile": "replay",
        "listen": str(src.health()["path"]),
        "selected": src.serial or None,
        "headsets": [head] if frame is not None else [],
        "accepted": 0,
        "refused": 0,
        "disconnects": 0,
        "bad_input": src.bad.snapshot(),
        "implausible": src.health()["implausible"],
        "discovery": None,
    }


def _monitor_replay(args: argparse.Namespace) -> int:
    """The monitor over a file, on the file's own clock: a screen per ``--interval`` of it, paced in
    real time (``--once``: the first screen at once)."""
    from xrtk.devices.xrobotoolkit.server import Rates

    src = _replay_source(args)
    rates = Rates(0.0)
    start, due, last = time.monotonic(), args.interval, (0.0, None)

    def screen(t: float) -> bool:  # True: that was the last screen
        rates.tick(t)
        if not args.once:
            time.sleep(max(0.0, start + t - time.monotonic()))
        _show(render_monitor(replay_health(src, dict(rates.rates), last[1], round(t - last[0], 4))))
        return args.once or bool(args.duration and t >= args.duration)

    try:
        for t, frame in src.timed_frames():
            while t >= due:
                if screen(due):
                    return 0
                due += args.interval
            rates.add(frame)
            last = (t, frame)
        screen(max(due, last[0]))
    except KeyboardInterrupt:
        pass
    finally:
        src.close()
    return 0


# ---- xrtk xr record -------------------------------------------------------------------------------


def cmd_record(args: argparse.Namespace) -> int:
    from xrtk.devices.replay import SessionLogWriter

    if args.source == "webxr":
        raise ConfigError("xrtk xr record: --source webxr has no raw session log (use xrtk xr dump)")
    path = args.out or time.strftime("xr-session-%Y%m%d_%H%M%S.jsonl")
    if args.source == "replay":
        return _record_replay(args, path)
    writer = SessionLogWriter(path, args.source, note=" ".join(sys.argv[1:]))
    lock = threading.Lock()
    counts = {"tracking": 0}

    def on_raw(serial: str, frame, recv_ns: int) -> None:
        with lock:
            writer.write(serial, frame.cmd, frame.payload, frame.timestamp, recv_ns)
            if frame.cmd == 0x6D and frame.payload.startswith(b'{"functionName":"Tracking"'):
                counts["tracking"] += 1

    srv = _headset_server(args, on_raw=on_raw)
    _eprint(f"xrtk xr record: writing {path}; Ctrl-C stops")
    notice = _WaitNotice("record", srv)
    end = time.monotonic() + args.duration if args.duration else None
    try:
        while not (end and time.monotonic() >= end) and not (args.count and counts["tracking"] >= args.count):
            time.sleep(0.05)
            with lock:
                writer.flush()
            notice.frame() if counts["tracking"] else notice.idle()
    except KeyboardInterrupt:
        pass
    finally:
        srv.stop()
        with lock:
            writer.close()
    _eprint(f"xrtk xr record: {writer.lines} frames ({counts['tracking']} tracking) in {path}")
    return 0


def _record_replay(args: argparse.Namespace, path: str) -> int:
    """Write a file's tracking frames (an xrtk log, a trackingData_*.txt, the built-in session) as an
    xrtk raw XR log with the file's timing; ``--duration`` counts file time."""
    from xrtk.devices.replay import SessionLogWriter
    from xrtk.devices.xrobotoolkit.framing import CMD_STATE_JSON

    src = _replay_source(args)
    writer = SessionLogWriter(path, "replay", note=" ".join(sys.argv[1:]))
    try:
        for t_ns, payload in src.payloads():
            if (args.count and writer.lines >= args.count) or (args.duration and t_ns > args.duration * 1e9):
                break
            writer.write(src.serial or "replay", CMD_STATE_JSON, payload, 0, writer.t0_ns + t_ns)
    finally:
        writer.close()
        src.close()
    _eprint(f"xrtk xr record: {writer.lines} tracking frames from {src.health()['path']} in {path}")
    return 0


def _add_xr_arguments(p: argparse.ArgumentParser) -> None:
    sub = p.add_subparsers(dest="xr_command", metavar="ACTION")
    d = sub.add_parser("dump", help="print decoded frames as JSON lines (schema in docs/xr-protocol.md)")
    _add_source_arguments(d)
    d.add_argument(
        "--count", type=at_least(0), default=0, metavar="N", help="stop after N frames (0: no limit)"
    )
    d.add_argument(
        "--duration", type=seconds, default=0.0, metavar="S", help="stop after S seconds (0: Ctrl-C)"
    )
    d.set_defaults(func=_resolving(cmd_dump))
    m = sub.add_parser(
        "monitor", help="live view: headsets, serials, addresses, rates, frame age, RTT, buttons"
    )
    _add_source_arguments(m)
    m.add_argument("--interval", type=positive_seconds, default=0.5, help="refresh period in seconds")
    m.add_argument(
        "--duration", type=seconds, default=0.0, metavar="S", help="stop after S seconds (0: Ctrl-C)"
    )
    m.add_argument("--once", action="store_true", help="print one screen and exit")
    m.set_defaults(func=_resolving(cmd_monitor))
    r = sub.add_parser(
        "record",
        help="write an xrtk raw XR session log from a live headset, or convert a file (--source replay)",
    )
    _add_source_arguments(r)
    r.add_argument("--out", metavar="FILE", help="log file (default xr-session-<date>_<time>.jsonl)")
    r.add_argument(
        "--duration", type=seconds, default=0.0, metavar="S", help="stop after S seconds (0: Ctrl-C)"
    )
    r.add_argument("--count", type=at_least(0), default=0, metavar="N", help="stop after N tracking frames")
    r.set_defaults(func=_resolving(cmd_record))
    p.set_defaults(func=lambda args: (p.print_help(), 2)[1])


def _resolving(cmd):
    def run(args: argparse.Namespace) -> int:
        _resolve_source(args)
        return cmd(args)

    return run


# ---- xrtk doctor ----------------------------------------------------------------------------------


def _port_free(kind: int, bind: str, port: int) -> tuple[bool, str]:
    s = socket.socket(socket.AF_INET, kind)
    try:
        if kind == socket.SOCK_STREAM:
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        s.bind((bind, port))
        return True, "free"
    except OSError as exc:
        return False, exc.strerror or str(exc)
    finally:
        s.close()


def doctor_report(bind: str = "0.0.0.0", port: int = 63901) -> dict[str, Any]:
    from xrtk.devices.xrobotoolkit.discovery import DISCOVERY_PORT, local_interfaces

    itfs = local_interfaces()
    ok, why = _port_free(socket.SOCK_STREAM, bind, port)
    import importlib.util

    return {
        "addresses": [
            {"interface": i.name, "address": i.address, "broadcast": i.broadcast}
            for i in itfs
            if not i.loopback
        ],
        "loopback": [i.address for i in itfs if i.loopback],
        "tcp": {"bind": bind, "port": port, "free": ok, "detail": why},
        "discovery_port": DISCOVERY_PORT,
        "adb": shutil.which("adb"),
        "wired": [
            f"adb reverse tcp:{port} tcp:{port}",
            "then enter 127.0.0.1 in the headset app",
            "(optionally bind: 127.0.0.1 so that only the USB link can connect)",
        ],
        "xrobotoolkit_sdk": importlib.util.find_spec("xrobotoolkit_sdk") is not None,
        "webxr": _webxr_report(bind),
    }


def _webxr_report(bind: str) -> dict[str, Any]:
    """The running webxr page servers (URLs with their tokens) and whether the default port is free."""
    from xrtk.devices.webxr.server import running_sessions

    ok, why = _port_free(socket.SOCK_STREAM, bind, 8443)
    return {"sessions": running_sessions(), "port": 8443, "free": ok, "detail": why}


def cmd_doctor(args: argparse.Namespace) -> int:
    r = doctor_report(args.bind, args.port)
    if args.json:
        print(json.dumps(r, indent=2))
        return 0
    print("XRoboToolkit headset link")
    if r["addresses"]:
        print("  Enter one of these addresses in the headset app (or pick it from its discovered list):")
        for a in r["addresses"]:
            print(
                f"    {a['address']:<16} ({a['interface']}; discovery broadcast to {a['broadcast']}:{r['discovery_port']})"
            )
    else:
        print("  No network interface with an IPv4 address besides loopback: use the wired link below.")
    t = r["tcp"]
    state = (
        "free"
        if t["free"]
        else f"NOT free ({t['detail']}): another XRoboToolkit PC service or xrtk is listening"
    )
    print(f"  TCP {t['bind']}:{t['port']}: {state}")
    print(
        f"  Discovery: xrtk announces on UDP {r['discovery_port']} every 5 s (setting discovery: false turns it off)"
    )
    print("  Wired link (USB cable, no Wi-Fi needed):")
    for line in r["wired"]:
        print(f"    {line}")
    print(f"  adb: {r['adb'] or 'not found (install android-tools-adb / platform-tools for the wired link)'}")
    print(
        f"  xrobotoolkit_sdk: {'installed' if r['xrobotoolkit_sdk'] else 'not installed'} "
        "(needed only for type: xrobotoolkit-sdk; type: pico/quest need no PC service)"
    )
    print(
        "  Security: the headset app cannot authenticate; use allow_serials / allow_addresses / bind "
        "(docs/xr-protocol.md)"
    )
    _print_webxr(r["webxr"])
    return 0 if t["free"] else 1


def _print_webxr(w: dict[str, Any]) -> None:
    from xrtk.devices.webxr.server import print_qr

    print("WebXR page (type: webxr; no app: the headset's own browser; docs/webxr.md)")
    for sess in w["sessions"]:
        print(f"  Running (pid {sess['pid']}): open in the headset's browser:")
        for url in sess["urls"]:
            print(f"    {url}")
        print_qr(sess["urls"][0], out=sys.stdout)
    if not w["sessions"]:
        print(
            "  No webxr session runs: `xrtk run PIPELINE` with xr: {type: webxr} (or `xrtk xr monitor "
            "--source webxr`) prints the page URL with its token and a QR code"
        )
        state = "free" if w["free"] else f"NOT free ({w['detail']})"
        print(f"  TCP {w['port']}: {state}")
    print(
        "  Wired (USB): adb reverse tcp:8443 tcp:8443, then open https://localhost:8443/?token=... in the headset"
    )


def _add_doctor_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--bind", default="0.0.0.0", help="address xrtk will listen on")
    p.add_argument("--port", type=int, default=63901, help="TCP port xrtk will listen on")
    p.add_argument("--json", action="store_true", help="print JSON")


# ---- xrtk bench xr --------------------------------------------------------------------------------


def _nums(s: str) -> list[float]:
    return [float(x) for x in s.split(",")]


def _baseline_controller(c: dict[str, Any]):
    from xrtk import xrframe

    return xrframe.controller(
        xrframe.pose7(_nums(c["pose"])),
        (c["axisX"], c["axisY"]),
        c["axisClick"],
        c["grip"],
        c["trigger"],
        c["primaryButton"],
        c["secondaryButton"],
        c["menuButton"],
    )


def _baseline_hand(h: dict[str, Any]):
    from xrtk import xrframe

    jl = h["HandJointLocations"]
    return xrframe.hand(
        [_nums(j["p"]) for j in jl],
        [int(j["s"]) for j in jl],
        [j["r"] for j in jl],
        active=bool(h["isActive"]),
        scale=h["scale"],
    )


def baseline_decode(payload: bytes):
    """The baseline: the straightforward decoder. Plain ``json.loads`` twice, ``split``/``float`` per pose
    and velocity string, the same (read-only) XRFrame out through :mod:`xrtk.xrframe`; no other validation."""
    from xrtk import xrframe

    obj = json.loads(json.loads(payload)["value"])
    joints = obj["Body"]["joints"]
    body = xrframe.body_from_wire(
        [_nums(j["p"]) for j in joints],
        [_nums(j["va"]) for j in joints],
        [_nums(j["wva"]) for j in joints],
        [j["t"] for j in joints],
    )
    trackers = [
        xrframe.tracker(j["sn"], xrframe.pose7(_nums(j["p"])), _nums(j["va"]), _nums(j["wva"]))
        for j in obj["Motion"]["joints"][: obj["Motion"]["len"]]
    ]
    return xrframe.frame(
        head=xrframe.head(xrframe.pose7(_nums(obj["Head"]["pose"])), obj["Head"]["status"]),
        left=_baseline_controller(obj["Controller"]["left"]),
        right=_baseline_controller(obj["Controller"]["right"]),
        left_hand=_baseline_hand(obj["Hand"]["leftHand"]),
        right_hand=_baseline_hand(obj["Hand"]["rightHand"]),
        body=body,
        trackers=trackers,
        input_mode=obj["Input"],
        app_focus=obj["appState"]["focus"],
        device_stamp_ns=obj["timeStampNs"],
        predict_time_us=obj["predictTime"],
        source="baseline",
    )


def _time_calls(fn, n: int, wall: list[int], cpu: list[int]) -> None:
    """Wall time (perf_counter) and this thread's CPU time of each call (CPU time is what a shared,
    loaded machine distorts least: time spent preempted is not counted)."""
    pc, tt = time.perf_counter_ns, time.thread_time_ns
    for _ in range(n):
        c0 = tt()
        t0 = pc()
        fn()
        t1 = pc()
        c1 = tt()
        wall.append(t1 - t0)
        cpu.append(c1 - c0)


def _cpu_overhead_ns() -> float:
    import statistics

    tt = time.thread_time_ns
    d = []
    for _ in range(2000):
        a = tt()
        b = tt()
        d.append(b - a)
    return statistics.median(d)


def _load() -> str:
    try:
        a, b, c = os.getloadavg()
        return f"load average {a:.2f} {b:.2f} {c:.2f}"
    except OSError:
        return ""


def bench_decode(n: int) -> list[dict[str, Any]]:
    from xrtk.devices.xrobotoolkit.decode import TrackingDecoder
    from xrtk.devices.xrobotoolkit.emulator import full_frame
    from xrtk.devices.xrobotoolkit.encode import tracking_payload

    # 8 different packets in turn: a real stream never repeats, and a parser fed one packet again and
    # again is helped by branch prediction
    payloads = [tracking_payload(full_frame(1.0 + k * 0.011, seed=k)) for k in range(8)]
    dec = TrackingDecoder()
    m = dec.decode_payload(payloads[0])
    assert m.frame is not None and m.frame.body is not None and len(m.frame.trackers) == 3
    k = [0]

    def ours():
        k[0] = (k[0] + 1) & 7
        dec.decode_payload(payloads[k[0]], 1)

    def base():
        k[0] = (k[0] + 1) & 7
        baseline_decode(payloads[k[0]])

    for _ in range(max(50, n // 10)):  # warm-up
        ours()
        base()
    # interleave in blocks so that machine noise hits both alike
    w_ours: list[int] = []
    c_ours: list[int] = []
    w_base: list[int] = []
    c_base: list[int] = []
    for _ in range(10):
        _time_calls(ours, max(1, n // 10), w_ours, c_ours)
        _time_calls(base, max(1, n // 10), w_base, c_base)
    return _decode_rows(len(payloads[0]), w_ours, c_ours, w_base, c_base)


def _decode_rows(size: int, w_ours: list[int], c_ours: list[int], w_base: list[int], c_base: list[int]):
    """The three rows of the decode benchmark: xrtk, the baseline (wall and CPU time), the speed-up."""
    from xrtk.stats import percentiles_us

    over = _cpu_overhead_ns()
    a, b = percentiles_us(w_ours), percentiles_us(w_base)
    ca = percentiles_us([x - over for x in c_ours])
    cb = percentiles_us([x - over for x in c_base])

    def row(case: str, wall: dict, cpu: dict, target: str) -> dict[str, Any]:
        return {
            "case": case,
            "bytes": size,
            "n": wall["n"],
            "median_us": wall["median_us"],
            "p99_us": wall["p99_us"],
            "cpu_median_us": cpu["median_us"],
            "target": target,
        }

    return [
        row("decode full packet -> XRFrame (xrtk)", a, ca, "median <= 60 us"),
        row("baseline json.loads x2 + split/float", b, cb, ""),
        {
            "case": "speed-up (baseline / xrtk, median)",
            "bytes": "",
            "n": "",
            "median_us": round(b["median_us"] / a["median_us"], 2) if a["median_us"] else 0,
            "p99_us": "",
            "cpu_median_us": round(cb["median_us"] / ca["median_us"], 2) if ca["median_us"] > 0 else 0,
            "target": ">= 3x",
        },
    ]


def bench_e2e(seconds: float, rate_hz: float = 90.0) -> dict[str, Any]:
    """Last byte of a frame written on a loopback socket -> the XRFrame published to latest()."""
    from xrtk.devices.xrobotoolkit.emulator import HeadsetEmulator, full_frame
    from xrtk.devices.xrobotoolkit.encode import tracking_payload
    from xrtk.devices.xrobotoolkit.server import HeadsetServer, ServerSettings
    from xrtk.stats import percentiles_us

    n = max(10, int(seconds * rate_hz))
    payloads = [tracking_payload(full_frame(2.0 + i / rate_hz, seed=i % 7), exact=False) for i in range(n)]
    published: dict[int, tuple[int, int]] = {}

    def on_frame(serial: str, frame) -> None:
        published[round(frame.predict_time_us)] = (time.monotonic_ns(), frame.recv_ns)

    srv = HeadsetServer(
        ServerSettings(bind="127.0.0.1", port=0, discovery=False, rtt_interval_s=0.0), on_frame=on_frame
    )
    srv.start()
    sent: dict[int, int] = {}
    try:
        with HeadsetEmulator("127.0.0.1", srv.port, serial="BENCH") as hs:
            hs.heartbeat()
            time.sleep(0.1)
            period = 1.0 / rate_hz
            t0 = time.monotonic()
            for i, p in enumerate(payloads):
                delay = t0 + i * period - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
                hs.send_tracking(p)
                sent[round((2.0 + i / rate_hz) * 1e6)] = time.monotonic_ns()
            time.sleep(0.1)
    finally:
        srv.stop()
    lat, wake = [], []
    for key, t_sent in sent.items():
        if key in published:
            t_pub, t_recv = published[key]
            lat.append(t_pub - t_sent)
            wake.append(t_recv - t_sent)
    s = percentiles_us(lat)
    w = percentiles_us(wake)
    return {
        "case": f"end to end, loopback TCP, {rate_hz:g} Hz",
        "bytes": len(payloads[0]),
        "n": s["n"],
        "median_us": s["median_us"],
        "p99_us": s["p99_us"],
        "target": "p99 < 1000 us",
        "max_us": round(max(lat) / 1e3, 1) if lat else 0,
        "superseded": n - s["n"],
        "to_recv_median_us": w["median_us"],
        "to_recv_p99_us": w["p99_us"],
    }


def run_bench(args: argparse.Namespace) -> dict[str, Any]:
    rows = bench_decode(args.n)
    e2e = bench_e2e(args.seconds)
    rows.append({k: e2e.get(k, "") for k in ("case", "bytes", "n", "median_us", "p99_us", "target")})
    ok_median = rows[0]["median_us"] <= 60.0
    ok_ratio = rows[2]["median_us"] >= 3.0
    ok_e2e = e2e["p99_us"] < 1000.0
    notes = [
        (
            f"decode: CPU-time median {rows[0]['cpu_median_us']} us, "
            f"{rows[2]['cpu_median_us']}x the baseline (CPU time leaves out time preempted by other jobs)"
        ),
        (
            f"decode: median {rows[0]['median_us']} us ({'meets' if ok_median else 'MISSES'} <= 60 us), "
            f"{rows[2]['median_us']}x the baseline ({'meets' if ok_ratio else 'MISSES'} >= 3x)"
        ),
        (
            f"end to end: p99 {e2e['p99_us']} us, max {e2e['max_us']} us over {e2e['n']} frames "
            f"({'meets' if ok_e2e else 'MISSES'} p99 < 1 ms); {e2e['superseded']} frames superseded by a newer one "
            f"in the same read (latest-value: not decoded, so not timed)"
        ),
        (
            f"end to end split: last byte -> recv() returned in the server thread median {e2e['to_recv_median_us']} us "
            f"(p99 {e2e['to_recv_p99_us']}); the rest is parse + decode + publish, once per 11 ms (cold caches)"
        ),
        "full packet = head, 2 controllers, 2 hands x 26 joints, 24 body joints with velocities, 3 motion trackers",
    ]
    return {
        "rows": rows,
        "columns": ["case", "bytes", "n", "median_us", "p99_us", "cpu_median_us", "target"],
        "notes": notes,
        "machine": f"{machine_description()}, {_load()}",
        "e2e": e2e,
    }


def _add_bench_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--n", type=at_least(1), default=3000, help="decode calls per case (default 3000)")
    p.add_argument(
        "--seconds",
        type=positive_seconds,
        default=5.0,
        help="length of the end-to-end run at 90 Hz (default 5 s)",
    )


# ---- registration -------------------------------------------------------------------------------


@hookimpl
def xrtk_cli_commands() -> list[Command]:
    return [
        Command(
            "xr",
            "XRoboToolkit headsets: dump decoded frames, monitor the link, record a session",
            _add_xr_arguments,
            lambda args: 2,
        ),
        Command(
            "doctor",
            "what to type into the headset, whether the ports are free, the wired-link recipe",
            _add_doctor_arguments,
            cmd_doctor,
        ),
    ]


@hookimpl
def xrtk_benchmarks() -> list[Benchmark]:
    return [
        Benchmark(
            "xr",
            "XRoboToolkit tracking decode vs json.loads+split/float; loopback end-to-end latency",
            run_bench,
            _add_bench_arguments,
        )
    ]
