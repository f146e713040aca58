"""``xrtk serve PIPELINE``: the robot side of a remote pipeline.

The served pipeline names the robot backend, its ``safety:`` limits, optional video sources/sinks and
recorder, its ``zenoh:`` section and a ``serve:`` section (:class:`ServeSettings`); it has no control
modes (they run in the operator pipeline, whose robot is ``{type: remote, key: NAME}``) and needs no
``xr:`` (the XR source ``none`` is filled in; a recorder may use the ``remote`` XR source instead).

Keys, under ``{zenoh.key_prefix}/{serve.key}``: ``command`` (operators put :class:`~.schema.Command`
and :class:`~.schema.Release`), ``state`` (this side puts :class:`~.schema.State` after every write),
``description`` (a queryable answering :class:`~.schema.Description`, the URDF text included),
``serve`` (this process's liveliness token) and ``operator/SENDER`` (each operator's token).

The serve loop writes the robot once per command, woken at once by it (so a command is applied when it
arrives, not at the next tick: a simulator, which advances on every write, steps in time with the
operator), and while the robot holds once per control period. Every write passes the :class:`~xrtk.safety.SafetyLayer`, which lives here,
next to the robot. The robot **holds** when

* no valid command arrived for ``hold_after_s`` (``timeout``), or the driving operator's session is
  lost (``link``: its liveliness token went away; a SIGKILLed process's TCP link closes at once, a cut
  cable after ``zenoh.lease_s``), or it released (``released``), or it asks to (``operator``: its e-stop),
  or the robot side's own e-stop is latched (``estop``: SIGUSR1 of ``xrtk serve``; SIGUSR2 re-arms).

After a ``timeout``/``link``/``released``/``estop`` hold (and again on re-arming) it asks
(``State.epoch``) for an engagement epoch one past the last it applied: commands of older epochs
(sent before the hold, or by an operator that did not see it) are dropped, and the operator side moves to the new epoch only after resetting its
control modes, so motion resumes only on a fresh clutch. One operator drives at a time: the first
command of any operator takes the robot when nobody drives; others are refused (counted) until it
releases or its session is lost. Commands older than the newest received from the same operator
(``seq``), or sent longer ago than ``max_command_age_s`` (wall clocks), are dropped.

The run summary (``--json-summary``) counts commands received and applied, what was dropped and why,
every hold with the time from the last command to the hold (measured on this loop's clock), and link
losses.
"""

from __future__ import annotations

import argparse
import json
import logging
import signal
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from xrtk.errors import ConfigError
from xrtk.hookspecs import Command as CliCommand
from xrtk.hookspecs import Plugin, hookimpl
from xrtk.interfaces import BuildContext, RecordSample, XRSource
from xrtk.pipeline import Pipeline, build_pipeline, load_pipeline, resolve_pipeline_path
from xrtk.plugins.remote import schema
from xrtk.plugins.remote.session import (
    ZenohSettings,
    key,
    listening_endpoints,
    release_session,
    shared_session,
    undeclare_all,
    zenoh_settings,
)
from xrtk.safety import SafetyLayer
from xrtk.settings import setting, validate
from xrtk.types import RobotCommand, RobotState
from xrtk.yamlpos import load_yaml

log = logging.getLogger("xrtk.remote.serve")

#: why the served robot holds (``State.reason``); FRESH_CLUTCH_REASONS ask for a fresh clutch
FRESH_CLUTCH_REASONS = ("timeout", "link", "released", "estop")
HOLD_REASONS = (*FRESH_CLUTCH_REASONS, "operator", "waiting")
MAX_HOLD_RECORDS = 200


@dataclass
class ServeSettings:
    """How ``xrtk serve`` serves its robot (pipeline section ``serve:``)."""

    key: str = setting(
        "",
        "the name operators drive this robot by (robot: {type: remote, key: NAME}); '' = the pipeline's name",
    )
    hold_after_s: float = setting(
        0.1, "hold the robot when no valid command arrived for this long", min=0.005, max=10.0
    )
    max_command_age_s: float = setting(
        0.5,
        "drop a command sent longer ago than this by the sender's wall clock (0 = no age check: clocks not synchronised)",
        min=0.0,
    )


def serve_settings(pipe: Pipeline) -> ServeSettings:
    """The validated ``serve:`` section (defaults when absent), its key defaulting to the pipeline's name."""
    located = pipe.spec.located
    data = located.data.get("serve") if isinstance(located.data, dict) else None
    s = validate(ServeSettings, located, ("serve",), data) if data is not None else ServeSettings()
    if not s.key:
        s.key = pipe.spec.name
    return s


def load_serve_pipeline(source: str, overrides: list[str], registry: Any) -> Pipeline:
    """Load and build a pipeline for ``xrtk serve`` (the XR source ``none`` when it names none)."""
    path = resolve_pipeline_path(source)
    text = path.read_text(encoding="utf-8")
    data = load_yaml(text, str(path)).data
    extra = []
    if isinstance(data, dict):
        if data.get("control"):
            raise ConfigError(
                f"{path}: control: xrtk serve applies the operator's commands; its control modes "
                "belong in the operator pipeline (robot: {type: remote, key: NAME})"
            )
        if "xr" not in data:
            extra.append("xr={type: none}")
    spec = load_pipeline(path, extra + list(overrides), registry)
    pipe = build_pipeline(spec)
    zenoh_settings(spec)  # validated before anything connects
    serve_settings(pipe)
    return pipe


class _Inbox:
    """What the Zenoh threads hand the serve loop: the newest command per operator, releases, lost
    operators. One lock; :meth:`wait` wakes the loop when something arrives."""

    def __init__(self, codec: schema.Codec, freshness: schema.Freshness, clock: Callable[[], int]):
        self.codec = codec
        self.freshness = freshness
        self.clock = clock
        self._cond = threading.Condition()
        self.commands: dict[str, tuple[schema.Command, int]] = {}  # sender -> (newest, recv_ns)
        self.releases: list[str] = []
        self.lost: list[str] = []
        self.received = 0
        self.superseded = 0

    def put(self, payload: bytes) -> None:
        now = self.clock()
        with self._cond:
            msg = self.codec.decode(payload)
            if msg is None:
                return
            if not self.freshness.accept(msg):
                self.codec.count_stale()
                return
            if isinstance(msg, schema.Release):
                self.releases.append(msg.sender)
            else:
                assert isinstance(msg, schema.Command)
                self.received += 1
                if msg.sender in self.commands:  # a newer one came before the loop took the last
                    self.superseded += 1
                self.commands[msg.sender] = (msg, now)
            self._cond.notify_all()

    def wake(self) -> None:
        """Wake the loop without a message (an e-stop request)."""
        with self._cond:
            self._cond.notify_all()

    def operator_lost(self, sender: str) -> None:
        with self._cond:
            self.lost.append(sender)
            self._cond.notify_all()

    def wait(self, timeout_s: float) -> None:
        with self._cond:
            if not (self.commands or self.releases or self.lost):
                self._cond.wait(max(timeout_s, 0.0))

    def take(self) -> tuple[dict[str, tuple[schema.Command, int]], list[str], list[str]]:
        with self._cond:
            out = (self.commands, self.releases, self.lost)
            self.commands, self.releases, self.lost = {}, [], []
            return out


class RobotServer:
    """Serves one built pipeline's robot over Zenoh (see the module docstring).

    ``clock`` is monotonic ns (the hold times are measured on it); :meth:`run` connects, serves until
    :meth:`stop` (or ``duration_s``), leaves the robot holding, closes, and returns the summary.
    ``on_ready(server)`` runs once the keys are declared (``server.endpoints`` holds the listening ones).
    """

    def __init__(
        self,
        pipe: Pipeline,
        clock: Callable[[], int] = time.monotonic_ns,
        on_ready: Callable[[RobotServer], None] | None = None,
    ):
        self.p = pipe
        self.on_ready = on_ready
        self.settings = serve_settings(pipe)
        self.zenoh: ZenohSettings = zenoh_settings(pipe.spec)
        self.clock = clock
        self.desc = pipe.robot.description
        self.n = len(self.desc.joint_names)
        self.period_ns = round(1e9 / pipe.spec.rate_hz)
        self.safety = SafetyLayer(pipe.spec.safety, self.desc, pipe.spec.rate_hz)
        self.codec = schema.Codec(schema.Command, schema.Release, name=f"serve {self.settings.key}")
        self.max_age_ns = int(self.settings.max_command_age_s * 1e9)  # checked when applied (0: never)
        self.inbox = _Inbox(self.codec, schema.Freshness(), clock)
        self.stamper = schema.Stamper()
        self.state_codec = schema.Codec(schema.State)
        self.command = RobotCommand.empty(self.desc.joint_names)
        self._stop = threading.Event()
        self.stop_reason = ""
        self.endpoints: list[str] = []
        # who drives, and the engagement epoch it must send next
        self.driver = ""
        self.epoch = 0
        self.required: dict[str, int] = {}  # operator -> the epoch it must reach after a hold
        self.holding = True
        self.reason = "waiting"
        self.last_command_ns = 0  # when the last applied command arrived
        self.applied_seq = 0
        self.applied_sent_ns = 0
        self.applied_epoch = 0
        self.max_applied_age_ns = 0  # the oldest command applied, by the sender's wall clock
        self.counts = {
            "commands_applied": 0,
            "writes": 0,
            "stale_epoch": 0,
            "wrong_length": 0,
            "refused_operator": 0,
            "releases": 0,
            "link_losses": 0,
            "rate_waits": 0,
            "estops": 0,
            "estop_refused": 0,
        }
        self.estopped = False
        self._estop_request = ""
        self.first_write_ns = self.last_write_ns = 0  # this loop's clock
        self.refused: dict[str, int] = {}
        self.holds: list[dict[str, Any]] = []
        self.holds_by_reason = dict.fromkeys(HOLD_REASONS, 0)
        self.operators: list[str] = []
        self.started_ns = 0
        self._session: Any = None
        self._decl: list[Any] = []
        self._connected: list[Any] = []
        self.state: RobotState | None = None

    # -- lifecycle -----------------------------------------------------------------------------
    def request_estop(self) -> None:
        """Latch the robot side's e-stop (safe from a signal handler: SIGUSR1 of ``xrtk serve``)."""
        self._estop_request = "latch"
        self.inbox.wake()

    def request_rearm(self) -> None:
        """Re-arm after an e-stop (SIGUSR2); the robot moves again on the operator's fresh clutch."""
        self._estop_request = "rearm"
        self.inbox.wake()

    def _estop_requests(self, now: int) -> None:
        request, self._estop_request = self._estop_request, ""
        if request == "latch" and not self.estopped:
            self.estopped = True
            self.counts["estops"] += 1
            log.warning("serve %s: E-STOP latched on the robot side (SIGUSR2 re-arms)", self.settings.key)
            self._hold("estop", now)
        elif request == "rearm" and self.estopped:
            self.estopped = False
            self.epoch += 1  # what the operator engaged during the e-stop does not count: afresh now
            log.warning("serve %s: e-stop re-armed: the operator engages afresh to move", self.settings.key)

    def stop(self, reason: str = "stopped") -> None:
        if not self._stop.is_set():
            self.stop_reason = reason
        self._stop.set()

    def connect(self) -> None:
        p = self.p
        for dev in [p.robot, *p.video_sources, *p.video_sinks, *([p.recorder] if p.recorder else []), p.xr]:
            dev.connect()
            self._connected.append(dev)
        p.video.start()
        self.state = p.robot.read()
        self.safety.start(self.state)
        p.robot.hold()
        self._open()
        if self.on_ready is not None:
            self.on_ready(self)

    def _open(self) -> None:
        z, name = self.zenoh, self.settings.key
        import zenoh

        self._session = s = shared_session(z, self.p.ctx.pipeline_dir)
        self.endpoints = listening_endpoints(s) or list(z.listen)
        description = self.codec.encode(
            self.stamper.stamp(schema.description_message(self.desc, self.p.spec.rate_hz))
        )
        self.state_pub = s.declare_publisher(
            key(z, name, "state"),
            congestion_control=zenoh.CongestionControl.DROP,
            priority=zenoh.Priority.REAL_TIME,
            express=True,
        )
        self._decl += [
            self.state_pub,
            s.declare_subscriber(
                key(z, name, "command"), lambda sample: self.inbox.put(sample.payload.to_bytes())
            ),
            s.declare_queryable(key(z, name, "description"), lambda q: q.reply(q.key_expr, description)),
            s.liveliness().declare_token(key(z, name, "serve")),
            s.liveliness().declare_subscriber(
                key(z, name, "operator", "*"), self._on_operator_token, history=True
            ),
        ]

    def _on_operator_token(self, sample: Any) -> None:
        import zenoh

        if sample.kind == zenoh.SampleKind.DELETE:
            self.inbox.operator_lost(str(sample.key_expr).rsplit("/", 1)[-1])

    def close(self) -> None:
        p = self.p
        if p.robot in self._connected:
            try:
                p.robot.hold()
            except Exception as exc:  # noqa: BLE001 - leave as much as possible safe
                log.error("robot hold failed: %s", exc)
        undeclare_all(self._decl)
        release_session(self._session)
        self._session = None
        p.video.stop()
        for dev in reversed(self._connected):
            try:
                dev.close()
            except Exception as exc:  # noqa: BLE001
                log.error("closing %s failed: %s", type(dev).__name__, exc)
        self._connected.clear()

    def run(self, duration_s: float | None = None, install_signals: bool = True) -> dict[str, Any]:
        old = {}
        if install_signals and threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                old[sig] = signal.signal(sig, lambda s, f: self.stop(signal.Signals(s).name))
            old[signal.SIGUSR1] = signal.signal(signal.SIGUSR1, lambda s, f: self.request_estop())
            old[signal.SIGUSR2] = signal.signal(signal.SIGUSR2, lambda s, f: self.request_rearm())
        error: BaseException | None = None
        try:
            self.connect()
            self._serve(duration_s)
        except BaseException as exc:  # noqa: BLE001 - the robot is left holding whatever happened
            error = exc
            self.stop_reason = f"error: {type(exc).__name__}: {exc}"
        finally:
            self.close()
            for sig, h in old.items():
                signal.signal(sig, h)
        if error is not None:
            raise error
        return self.summary()

    # -- the serve loop ------------------------------------------------------------------------
    def _serve(self, duration_s: float | None) -> None:
        self.started_ns = now = self.clock()
        end = now + int(duration_s * 1e9) if duration_s else None
        next_write = now
        rate_due = now  # the rate limit's theoretical next write (virtual scheduling)
        hold_after_ns = int(self.settings.hold_after_s * 1e9)
        while not self._stop.is_set():
            # driving: wake on a command, or when the hold is due; holding: write once per period
            wake = next_write if self.holding else self.last_command_ns + hold_after_ns
            self.inbox.wait((wake - self.clock()) / 1e9)
            now = self.clock()
            if now < rate_due - self.period_ns:
                # at most one write per period on average (one of burst): the safety layer limits each
                # write's step for one period, so an operator sending faster never moves the robot faster
                self.counts["rate_waits"] += 1
                self._stop.wait((rate_due - self.period_ns - now) / 1e9)
                now = self.clock()
            if end is not None and now >= end:
                self.stop_reason = self.stop_reason or "duration reached"
                break
            commands, releases, lost = self.inbox.take()
            if self._estop_request:
                self._estop_requests(now)
            applied = self.step(commands, releases, lost, now)
            if applied or (self.holding and now >= next_write):
                self._write()
                rate_due = max(rate_due, now) + self.period_ns
                next_write = self.clock() + self.period_ns
        if not self.stop_reason:
            self.stop_reason = "stopped"

    def step(
        self,
        commands: dict[str, tuple[schema.Command, int]],
        releases: list[str],
        lost: list[str],
        now: int,
    ) -> bool:
        """Update who drives and whether the robot holds from what arrived; put the driver's newest
        command (when it may move the robot) into ``self.command``. True when one was taken."""
        for sender in releases:
            if sender == self.driver:
                self.counts["releases"] += 1
                self._release("released", now)
        for sender in lost:
            if sender == self.driver:
                self.counts["link_losses"] += 1
                log.warning("serve %s: the session of operator %s was lost", self.settings.key, sender)
                self._release("link", now)
        taken = False
        for sender, (msg, recv_ns) in sorted(commands.items(), key=lambda kv: kv[1][1]):
            taken |= self._command(sender, msg, recv_ns)
        if not taken and not self.holding and now - self.last_command_ns >= self.settings.hold_after_s * 1e9:
            self._hold("timeout", now)
        return taken

    def _command(self, sender: str, msg: schema.Command, recv_ns: int) -> bool:
        if not self.driver:
            self.driver = sender
            self.epoch = max(msg.epoch, self.required.get(sender, 0))
            if sender not in self.operators:
                self.operators.append(sender)
            log.info("serve %s: operator %s drives", self.settings.key, sender)
        if sender != self.driver:
            self.counts["refused_operator"] += 1
            if sender not in self.refused:
                log.warning(
                    "serve %s: refused operator %s: operator %s drives (until it releases)",
                    self.settings.key,
                    sender,
                    self.driver,
                )
            self.refused[sender] = self.refused.get(sender, 0) + 1
            return False
        if self.estopped:  # latched on the robot side: nothing moves it until re-armed
            self.counts["estop_refused"] += 1
            return False
        if len(msg.position) != 8 * self.n:
            self.counts["wrong_length"] += 1
            return False
        if msg.epoch < self.epoch:  # sent before the last hold: never applied
            self.counts["stale_epoch"] += 1
            return False
        age_ns = time.time_ns() - msg.sent_ns
        if self.max_age_ns and age_ns > self.max_age_ns:  # delayed on the way: too old to apply
            self.codec.count_stale()
            return False
        self.epoch = msg.epoch
        if msg.hold:
            if not self.holding:
                self._hold("operator", recv_ns)
            self.last_command_ns = recv_ns
            return False
        if self.holding:  # resume from where the robot is
            assert self.state is not None
            self.safety.start(self.p.robot.read())
            self.holding, self.reason = False, ""
            log.info("serve %s: operator %s resumes at epoch %d", self.settings.key, sender, msg.epoch)
        pos = schema.unpack(msg.position, self.n)
        assert pos is not None
        self.command.position[:] = pos
        self.command.base_velocity = schema.unpack(msg.base_velocity, 3, "base_velocity")
        self.command.hold = False
        self.last_command_ns = recv_ns
        self.applied_seq, self.applied_sent_ns, self.applied_epoch = msg.seq, msg.sent_ns, msg.epoch
        self.max_applied_age_ns = max(self.max_applied_age_ns, age_ns)
        self.counts["commands_applied"] += 1
        return True

    def _release(self, reason: str, now: int) -> None:
        self.required[self.driver] = self.applied_epoch + 1
        self.driver = ""
        self._hold(reason, now)

    def _hold(self, reason: str, now: int) -> None:
        """Hold the robot now; record the time since the last command (this loop's clock)."""
        was_holding = self.holding
        self.p.robot.hold()
        held_ns = self.clock()
        self.holding, self.reason = True, reason
        if reason in FRESH_CLUTCH_REASONS:
            self.epoch = max(self.epoch, self.applied_epoch + 1)
        self.command.clear()
        self.holds_by_reason[reason] += 1
        if not was_holding and len(self.holds) < MAX_HOLD_RECORDS:
            self.holds.append(
                {
                    "reason": reason,
                    "at_s": round((held_ns - self.started_ns) / 1e9, 4),
                    "after_last_command_s": round((held_ns - self.last_command_ns) / 1e9, 4)
                    if self.last_command_ns
                    else None,
                }
            )
        log.info("serve %s: holding (%s)", self.settings.key, reason)

    def _write(self) -> None:
        """One write through the safety layer (the held position while holding), then the state."""
        p, cmd = self.p, self.command
        if self.holding:
            cmd.clear()
            cmd.hold = True
        state = p.robot.read()
        self.safety.apply(cmd, state)
        p.robot.write(cmd)
        self.counts["writes"] += 1
        self.last_write_ns = self.clock()
        self.first_write_ns = self.first_write_ns or self.last_write_ns
        if p.recorder is not None and not self.holding:
            p.recorder.add(RecordSample(self.clock(), state, _frozen(cmd), p.xr.latest(), p.video.latest()))
        cmd.clear()  # the next write keeps the previous target unless a command arrives
        self.state = p.robot.read()
        self._publish(self.state)

    def _publish(self, st: RobotState) -> None:
        msg = schema.State(
            position=schema.pack(st.position) or b"",
            velocity=schema.pack(st.velocity) or b"",
            effort=schema.pack(st.effort),
            base_pose=schema.pack(st.base_pose),
            base_velocity=schema.pack(st.base_velocity),
            driver=self.driver,
            epoch=self.epoch,
            holding=self.holding,
            reason=self.reason,
            applied_seq=self.applied_seq,
            applied_sent_ns=self.applied_sent_ns,
        )
        self.state_pub.put(self.state_codec.encode(self.stamper.stamp(msg)))

    # -- results -------------------------------------------------------------------------------
    def summary(self) -> dict[str, Any]:
        elapsed = (self.clock() - self.started_ns) / 1e9 if self.started_ns else 0.0
        after = [h["after_last_command_s"] for h in self.holds if h["after_last_command_s"] is not None]
        return {
            "pipeline": self.p.spec.name,
            "key": key(self.zenoh, self.settings.key),
            "endpoints": self.endpoints,
            "stop_reason": self.stop_reason,
            "duration_s": round(elapsed, 3),
            "commands_received": self.inbox.received,
            "commands_superseded": self.inbox.superseded,
            **self.counts,
            "dropped": self.codec.report()["dropped"],
            "last_drop": self.codec.last_error,
            "holds": self.holds,
            "holds_by_reason": self.holds_by_reason,
            "max_hold_after_last_command_s": max(after) if after else None,
            "max_applied_command_age_s": round(self.max_applied_age_ns / 1e9, 4),
            "operators": self.operators,
            "refused_operators": self.refused,
            "safety": self.safety.report(),
            "robot": _health(self.p.robot),
            "video": self.p.video.health() if self.p.video_sources else {},
            "recorder": _health(self.p.recorder) if self.p.recorder else None,
        }


def _frozen(cmd: RobotCommand) -> RobotCommand:
    from xrtk.loop import snapshot

    return snapshot(cmd)


def _health(dev: Any) -> dict:
    try:
        return dev.health()
    except Exception as exc:  # noqa: BLE001
        return {"error": str(exc)}


def format_summary(s: dict[str, Any]) -> str:
    holds = ", ".join(f"{k} {v}" for k, v in s["holds_by_reason"].items() if v) or "none"
    worst = s["max_hold_after_last_command_s"]
    return "\n".join(
        [
            f"xrtk serve: {s['pipeline']} as {s['key']} ({s['stop_reason']}), {s['duration_s']:.2f} s",
            f"  commands received {s['commands_received']}, applied {s['commands_applied']}; dropped "
            + ", ".join(f"{k} {v}" for k, v in s["dropped"].items())
            + f", stale epoch {s['stale_epoch']}, refused operator {s['refused_operator']}",
            f"  holds: {holds}"
            + (
                f"; longest from the last command to a hold {worst * 1000:.1f} ms"
                if worst is not None
                else ""
            ),
            f"  link losses {s['link_losses']}, releases {s['releases']}, operators {len(s['operators'])}",
        ]
    )


# -- the command ---------------------------------------------------------------------------------


def _add_arguments(p: argparse.ArgumentParser) -> None:
    from xrtk.runcmd import add_run_arguments

    add_run_arguments(p)


def cmd_serve(args: argparse.Namespace) -> int:
    pipe = load_serve_pipeline(args.pipeline, args.overrides, args.registry)

    def announce(server: RobotServer) -> None:
        if not args.quiet:
            z = server.zenoh
            print(
                f"xrtk serve: robot {pipe.robot.description.name} as {key(z, server.settings.key)}, "
                f"listening on {', '.join(server.endpoints) or 'nothing'}"
                + (f", connecting to {', '.join(z.connect)}" if z.connect else ""),
                flush=True,
            )

    summary = RobotServer(pipe, on_ready=announce).run(args.duration)
    if not args.quiet:
        print(format_summary(summary), flush=True)
    if args.json_summary:
        Path(args.json_summary).write_text(
            json.dumps(summary, indent=2, default=str) + "\n", encoding="utf-8"
        )
    return 0


@dataclass
class NoXRSettings:
    """No settings."""


class NoXR(XRSource):
    """XR source ``none``: no tracking input (the robot holds). ``xrtk serve`` fills it in: a served
    robot's operator, and its headset, are on the other side of the link."""

    def __init__(self, settings: NoXRSettings, ctx: BuildContext | None = None):
        self.settings = settings

    def latest(self) -> None:
        return None


@hookimpl
def xrtk_cli_commands() -> list[CliCommand]:
    return [
        CliCommand(
            "serve", "serve a pipeline's robot over Zenoh to remote operators", _add_arguments, cmd_serve
        )
    ]


@hookimpl
def xrtk_xr_sources() -> list[Plugin]:
    return [
        Plugin("none", NoXR, NoXRSettings, "no tracking input: the robot holds (what xrtk serve fills in)")
    ]
