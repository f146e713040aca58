"""Bounded, seeded fuzzing of a whole pipeline: hostile headsets attack while a good one drives.

The shipped ``record`` pipeline with a ``pico`` source on 127.0.0.1 (port 0, discovery off): the
MuJoCo dual UR5e, ``arm-ik``, the safety layer, a MuJoCo head camera and the LeRobot recorder
writing into tmp_path. One good headset (the emulator, serial GOOD) streams the synthetic operator,
clutched and moving, one frame per tick, while other clients send a few thousand malformed items
(:mod:`xr_hostile`: random blobs, broken headers, lengths and tails, mutated tracking JSON with
absurd numbers, deep nesting, wrong types, missing and extra fields, non-ASCII digits), a second
well-formed headset mashes the e-stop and recording buttons at 6x the app's rate, a socket floods
random bytes, another opens more sockets than the server accepts, and GOOD itself sends a broken
copy of its frame (one value changed, never a button) instead of every 5th one.

The loop runs in lockstep on a virtual clock (tick k waits until the server handled GOOD's frame
k), so what the robot does is the same on any machine; only the attackers' interleaving varies,
and nothing asserted depends on it. Asserted: the server and the loop stay up; GOOD keeps its
socket and drives throughout; every tick's frame is GOOD's frame of that tick (around a glitch: its
broken or its previous one); every command the backend
receives is finite and within the joint and velocity limits; the arms follow GOOD after the attack;
the recording validates (``xrtk dataset validate``'s checks) and holds GOOD's stream only.
"""

from __future__ import annotations

import threading
import time
from collections import Counter, defaultdict

import numpy as np
import pytest
import xr_hostile
from dataset_helpers import WAIT_S, wait_for
from pipeline_attack import (
    CommandGuard,
    LockstepHeadset,
    Pacer,
    VirtualClock,
    button_masher,
    connection_churn,
    family,
    glitch_with_sync,
    junk_flood,
    masher,
)
from scene_run import have_plugin
from test_xr_hostile_fuzz import frame_violations

from xrtk.devices.xrobotoolkit.encode import tracking_payload

pytestmark = pytest.mark.skipif(
    not have_plugin("control-mode", "arm-ik"), reason="control mode arm-ik not installed"
)

SEED = 20261
WARMUP = 90  # ticks before the attack (1 s at 90 Hz): GOOD engages, the smooth start ramps up
ATTACK = 300  # ticks the attack is paced over (it may take longer on a slow machine)
RECOVERY = 180  # ticks after the attack: the arms must be following GOOD again
HOSTILE_ITEMS, HOSTILE_CLIENTS = 2400, 4  # xr_hostile items, 2 per client per tick
MASHER_FRAMES, MASHER_PER_TICK = 1800, 6
JUNK_CHUNKS, CHURN_ROUNDS, CHURN_WIDTH = 150, 60, 8  # 8 at once: within the listen backlog (16)
MAX_CONNECTIONS = 10  # 7 steady sockets (GOOD, the masher, the junk, 4 hostile) + the churn's 8: over
GLITCH_EVERY = 5  # during the attack GOOD itself sends a broken frame instead of every 5th one
UNIX0 = 1_760_000_000 * 10**9  # GOOD's headset clock at tick 0 (Unix ns)


def overrides(root) -> list[str]:
    return [
        "xr.type=pico",
        "xr.bind=127.0.0.1",
        "xr.port=0",
        "xr.discovery=false",
        f"xr.max_connections={MAX_CONNECTIONS}",
        f"recorder.root={root}",
        "recorder.episode_s=2.0",
        "recorder.keyboard=false",
        "recorder.progress=false",
        "video.sources[0].width=128",
        "video.sources[0].height=96",
        "control[0].error_sample_hz=0",  # the arms' error report on every tick: err_mm reads each tick's sample
    ]


class AttackRun:
    """Builds the pipeline, runs warm-up, attack and recovery in lockstep, keeps what happened."""

    def __init__(self, root):
        from xrtk.devices.synthetic import SyntheticOperator, SyntheticSettings
        from xrtk.loop import ControlLoop
        from xrtk.pipeline import build_pipeline, load_pipeline

        self.root = root
        self.pipe = pipe = build_pipeline(load_pipeline("record", overrides(root)))
        self.rate = pipe.spec.rate_hz
        self.source = pipe.xr
        self.clock = VirtualClock(time.monotonic_ns(), round(1e9 / self.rate))
        pipe.xr = self.xr = LockstepHeadset(self.source, self.clock)
        self.guard = CommandGuard(pipe.robot, self.rate)
        self.loop = ControlLoop(pipe, clock=self.clock)
        self.arms = next(m for m in pipe.modes if hasattr(m, "arms")).arms
        self.op = SyntheticOperator(SyntheticSettings(engage_at_s=0.0, cycle_s=60.0, engaged_s=50.0))
        self.pacer, self.stop = Pacer(), threading.Event()
        self.problems: list[str] = []  # per-tick findings (the good headset cut off, a foreign frame, ...)
        self.ee: dict[str, list[np.ndarray]] = {s: [] for s in self.arms}
        self.err_mm: dict[str, list[float]] = {s: [] for s in self.arms}
        self.results: dict[str, object] = {}
        self.phase_ticks: dict[str, int] = {}
        self.seconds: dict[str, float] = {}
        self.threads: list[threading.Thread] = []
        self.finished: dict[str, int] = {}
        self.hostile_kinds: dict[str, list[str]] = {}  # flood client thread -> the kind of each item sent
        self.hs = None  # the good headset (connected in start())
        self.attack_start = 0  # the first tick of the attack (0: not begun)
        self.glitch_rng = np.random.default_rng([SEED, 7])
        self.glitches: dict[str, list[int]] = defaultdict(lambda: [0, 0])  # kind -> [dropped, published]
        self.exact: list[bool] = []  # per tick: the loop's frame was GOOD's frame of that tick
        self.episode_starts: list[int] = []  # the tick each recorded episode began at

    # -- one lockstep tick ---------------------------------------------------------------------
    def good_frame(self, k: int):
        f = self.op.frame_at(k / self.rate)
        f.predict_time_us, f.device_stamp_ns = k * 1e6 / self.rate, UNIX0 + k * self.clock.period_ns
        return f

    def glitch_tick(self, k: int) -> bool:
        """Whether GOOD sends a broken frame instead of frame ``k`` (every GLITCH_EVERY-th attack tick)."""
        a = k - self.attack_start
        return self.attack_start > 0 and 0 <= a < ATTACK and a % GLITCH_EVERY == GLITCH_EVERY // 2

    def send_good(self, k: int) -> None:
        """GOOD's frame ``k`` (or, on a glitch tick, that frame broken), handled by the server when this returns."""
        published = len(self.xr.published["GOOD"])
        if self.glitch_tick(k):
            kind, data = glitch_with_sync(self.good_frame(k), self.glitch_rng)
            markers = self.xr.markers
            self.hs.send(data)
            ok = self.xr.wait_markers(markers + 1)
            self.glitches[kind][len(self.xr.published["GOOD"]) > published] += 1
        else:
            self.hs.send_tracking(tracking_payload(self.good_frame(k), exact=False))
            ok = self.xr.wait_published("GOOD", published + 1)
        if not ok:
            raise AssertionError(f"tick {k}: the server did not handle GOOD's frame within the timeout")
        if k % 45 == 0:
            self.hs.heartbeat()

    def tick(self, k: int) -> None:
        self.send_good(k)
        rec, half = self.pipe.recorder, self.pipe.recorder.s.queue_frames // 2
        wait_for(
            lambda: not rec.recording or (rec.pending_frames < half and rec.writer_backlog < half),
            "the recorder to catch up",
        )
        before = {s: (a.n_err, a.sum_p) for s, a in self.arms.items()}
        begun = rec.episodes_begun
        self.loop.tick()
        if rec.episodes_begun > begun:
            self.episode_starts.append(k)
        self.observe(k, before)
        self.clock.advance()

    def observe(self, k: int, before: dict) -> None:
        f, server = self.loop.frame, self.source.server
        glitch = self.glitch_tick(k)  # the loop has GOOD's broken frame k, or else its frame k - 1
        exact = f is not None and abs(f.predict_time_us - k * 1e6 / self.rate) <= 1.0 and not glitch
        self.exact.append(exact)
        if not exact and not glitch:
            self.problems.append(f"tick {k}: the loop's frame is not GOOD's frame {k}")
        if server.selected_serial() != "GOOD" or server._by_serial.get("GOOD") is not self.good_conn:
            self.problems.append(f"tick {k}: GOOD no longer drives on its own socket")
        if not server.running or self.hs.peer_closed.is_set():
            self.problems.append(f"tick {k}: server thread down or GOOD cut off")
        for side, arm in self.arms.items():
            self.ee[side].append(self.pipe.robot.body_pose(f"{side}_ee")[0].copy())
            n, s = before[side]
            self.err_mm[side].append((arm.sum_p - s) * 1e3 if arm.n_err == n + 1 else np.nan)

    # -- the run -------------------------------------------------------------------------------
    def start(self) -> None:
        from xrtk.devices.xrobotoolkit.emulator import HeadsetEmulator

        self.loop.connect()
        self.guard.start(self.loop.state.position)
        wait_for(lambda: all(n > 0 for n in self.pipe.video.frames.values()), "the head camera's first image")
        self.hs = HeadsetEmulator("127.0.0.1", self.source.port, serial="GOOD").connect()
        by_serial = self.source.server._by_serial
        self.good_conn = wait_for(lambda: by_serial.get("GOOD"), "GOOD to identify")
        self.tick(0)  # GOOD's first frame: it drives from now on

    def attackers(self) -> list[threading.Thread]:
        port, p, stop, res = self.source.port, self.pacer, self.stop, self.results
        hs = masher(port)
        wait_for(lambda: "HOSTILE-VALID" in self.source.server._by_serial, "the second headset to identify")
        jobs = {
            "hostile": lambda: xr_hostile.flood(
                port,
                SEED,
                HOSTILE_ITEMS,
                HOSTILE_CLIENTS,
                stop,
                p.per_item(HOSTILE_ITEMS // HOSTILE_CLIENTS // ATTACK + 1, self.hostile_kinds),
            ),
            "masher": lambda: button_masher(hs, p, MASHER_FRAMES, MASHER_PER_TICK, stop),
            "junk": lambda: junk_flood(port, SEED, JUNK_CHUNKS, p, stop),
            "churn": lambda: connection_churn(port, SEED, CHURN_ROUNDS, CHURN_WIDTH, p, stop),
        }

        def run(name, job):
            try:
                res[name] = job()
                self.finished[name] = p.ticks  # the attack tick it finished at
            finally:
                p.finished()

        p.attackers = len(jobs)
        return [threading.Thread(target=run, args=item, name=f"attack-{item[0]}") for item in jobs.items()]

    def run(self) -> None:
        t0 = time.perf_counter()
        try:
            self.start()
            for k in range(1, WARMUP):
                self.tick(k)
            self.phase_ticks["warmup"], t1 = WARMUP, time.perf_counter()
            self.threads = self.attackers()
            for t in self.threads:
                t.start()
            self.attack_start = WARMUP
            first = self.attack_phase(WARMUP)
            t2 = time.perf_counter()
            for k in range(first, first + RECOVERY):
                self.tick(k)
            self.phase_ticks["recovery"] = RECOVERY
        finally:
            self.stop.set()
            self.pacer.release()
            for t in self.threads:
                t.join(WAIT_S)
            self.health = self.source.health()
            if self.hs is not None:
                self.hs.close()
            self.loop.close()
            self.summary = self.loop.summary()
        self.seconds = {"warmup": t1 - t0, "attack": t2 - t1, "recovery+close": time.perf_counter() - t2}

    def attack_phase(self, k: int) -> int:
        """Tick through the attack: ATTACK ticks, then while an attacker still asks for ticks."""
        first = k
        try:
            while k - first < ATTACK or self.pacer.wants_tick():
                if k - first > 20 * ATTACK:
                    raise AssertionError(f"the attack did not finish within {20 * ATTACK} ticks")
                self.tick(k)
                self.pacer.advance()
                k += 1
        except (AssertionError, TimeoutError) as exc:
            raise AssertionError(f"{exc}: {stuck(self.threads)}") from None
        self.phase_ticks["attack"] = k - first
        return k


def stuck(threads: list[threading.Thread]) -> str:
    """Where each attacker that is still running is (for the failure message)."""
    import sys
    import traceback

    frames = sys._current_frames()
    return "; ".join(
        f"{t.name} at {traceback.format_stack(frames[t.ident])[-1].strip()}"
        for t in threads
        if t.is_alive() and t.ident in frames
    )


@pytest.fixture(scope="module")
def attacked(tmp_path_factory):
    run = AttackRun(tmp_path_factory.mktemp("hostile") / "ds")
    run.run()
    from xrtk.plugins.lerobot import check

    run.validation = check.validate(run.root)  # what `xrtk dataset validate` runs
    print_report(run)
    return run


def print_report(run: AttackRun) -> None:
    """What was tried and what came of it (shown with ``pytest -s``; docs/xr-protocol.md quotes it)."""
    fams = Counter()
    for kind, n in run.results["hostile"].items():
        fams[family(kind)] += n
    r, h, s, pub = run.results, run.health, run.summary, run.xr.published
    others = sum(len(v) for sn, v in pub.items() if sn not in ("GOOD", "HOSTILE-VALID"))
    glitches = {k: tuple(v) for k, v in sorted(run.glitches.items())}
    lines = ["", "hostile pipeline fuzz: inputs tried per family"]
    lines += [f"  {n:6d}  {fam}" for fam, n in sorted(fams.items(), key=lambda kv: -kv[1])]
    lines += [
        f"  {r['masher']:6d}  well-formed frames of a second headset mashing buttons, {MASHER_PER_TICK} a tick",
        f"  {r['junk']:6d}  64 KiB chunks of random bytes written (of {JUNK_CHUNKS})",
        f"  {r['churn']:6d}  sockets opened {CHURN_WIDTH} at once (cap {MAX_CONNECTIONS}) and closed",
        f"  {sum(map(sum, glitches.values())):6d}  broken frames from GOOD itself (kind: dropped, published) {glitches}",
        f"ticks {run.phase_ticks}; attackers done at attack tick {run.finished}; seconds "
        + ", ".join(f"{k} {v:.1f}" for k, v in run.seconds.items()),
        f"server: accepted {h['accepted']}, refused {h['refused']}, disconnects {h['disconnects']}",
        f"bad_input {h['bad_input']}",
        f"implausible {h['implausible']}",
        f"frames published: GOOD {len(pub['GOOD'])}, HOSTILE-VALID {len(pub['HOSTILE-VALID'])}, other {others}",
        f"commands checked {run.guard.checked}, violations {len(run.guard.violations)}",
        f"arms {s['control_modes']['arms']}",
        "tracking error mm (mean, max; ticks not engaged) " + tracking_by_phase(run),
        f"safety {s['safety']}",
        f"recorder { {k: v for k, v in s['recorder'].items() if not isinstance(v, dict)} }",
        f"validate: ok {run.validation.ok}, checked {run.validation.checked}, warnings {run.validation.warnings}",
    ]
    print("\n".join(lines))


def tracking_by_phase(run: AttackRun) -> str:
    a, b = run.phase_ticks["warmup"], run.phase_ticks["warmup"] + run.phase_ticks["attack"]
    out = []
    for side, err in run.err_mm.items():
        e = np.array(err)
        parts = [
            (name, e[i:j]) for name, i, j in (("warm-up", 0, a), ("attack", a, b), ("recovery", b, len(e)))
        ]
        out.append(
            f"{side}: "
            + ", ".join(
                f"{n} {np.nanmean(x):.2f}, {np.nanmax(x):.2f}; {int(np.isnan(x).sum())}" for n, x in parts
            )
        )
    return "; ".join(out)


def test_the_attack_was_delivered(attacked):
    r = attacked.results
    assert sum(r["hostile"].values()) == HOSTILE_ITEMS and len(r["hostile"]) > 40
    # the junk socket may be refused while the churn fills every slot: some chunks go out, not all
    assert r["masher"] == MASHER_FRAMES and r["junk"] > 0 and r["churn"] >= CHURN_ROUNDS * CHURN_WIDTH // 2
    h = attacked.health
    seen = set(h["bad_input"]) | set(h["implausible"])
    want = {"json", "nesting", "bad_number", "junk_bytes", "oversize", "connection_cap", "number"}
    assert want <= seen, seen
    assert h["bad_input"]["junk_bytes"] >= 65536
    assert len(attacked.xr.published["HOSTILE-VALID"]) >= 10  # decoded (latest-value: not all of them)
    glitched = attacked.glitches.values()
    assert sum(map(sum, glitched)) == ATTACK // GLITCH_EVERY
    assert sum(d for d, _p in glitched) > 0 and sum(p for _d, p in glitched) > 0  # some dropped, some kept


def test_the_hostile_traffic_replays_from_its_seed(attacked):
    # each flood client sends what hostile_traffic yields for its seed, however often the server
    # closed its socket (a reconnect's identification must not draw from the traffic's generator)
    n = HOSTILE_ITEMS // HOSTILE_CLIENTS
    for k in range(HOSTILE_CLIENTS):
        want = [kind for kind, _ in xr_hostile.hostile_traffic(np.random.default_rng([SEED, k]), n)]
        assert attacked.hostile_kinds[f"hostile-{k}"] == want, k


def test_the_server_stays_up_and_the_good_headset_drives_throughout(attacked):
    assert attacked.problems == []
    h = attacked.health
    assert h["selected"] == "GOOD"
    assert any(x["serial"] == "GOOD" and x["driving"] for x in h["headsets"])
    assert "internal_error" not in h["bad_input"]
    good = {id(f) for f in attacked.xr.published["GOOD"]}
    assert attacked.xr.returned and all(i in good for i in attacked.xr.returned)
    others = [f for sn, fs in attacked.xr.published.items() if sn != "GOOD" for f in fs]
    assert [v for f in others if (v := frame_violations(f))] == []  # listed, never driving, and still checked
    assert [v for f in attacked.xr.published["GOOD"] if (v := frame_violations(f))] == []  # glitches too


def test_every_command_is_finite_and_within_joint_and_velocity_limits(attacked):
    run = attacked
    assert run.guard.violations == []
    assert run.guard.checked == run.loop.ticks == sum(run.phase_ticks.values())
    s = run.summary
    assert (
        s["safety"]["estops"] == 0 and s["safety"]["watchdog_holds"] == 0
    )  # the masher's e-stop never reached
    assert s["stale_xr_ticks"] == 0 and s["robot"]["non_finite_commands"] == 0


def test_the_arms_follow_the_good_headset_after_the_attack(attacked):
    run = attacked
    arms = run.summary["control_modes"]["arms"]
    n = len(run.ee["left"])
    i0, i1 = n - RECOVERY + 45, n - 1  # the recovery stretch, half a second in
    for side in ("left", "right"):
        assert arms[side]["ik_failures"] == 0, arms[side]
        err = np.array(run.err_mm[side])
        assert np.isfinite(err[n - RECOVERY :]).all()  # engaged and sampled on every tick after the attack
        assert np.mean(err[i0:]) < 10.0 and np.max(err[i0:]) < 25.0, (
            side,
            np.mean(err[i0:]),
            np.max(err[i0:]),
        )
        c0 = run.op.controller_pose(i0 / run.rate, side)[:3, 3]
        c1 = run.op.controller_pose(i1 / run.rate, side)[:3, 3]
        want = run.pipe.ctx.mapping.vector(c1 - c0)
        got = run.ee[side][i1] - run.ee[side][i0]
        assert np.linalg.norm(want) > 0.02  # the operator really moved
        assert np.linalg.norm(got - want) < 0.01, (side, got, want)


def row_ticks(start: int, length: int, period_ns: int, fps: int) -> np.ndarray:
    """The tick that wrote each row of an episode begun at tick ``start`` (the recorder fills grid
    point j from the first tick at least j / fps after the episode's first tick)."""
    j = np.arange(length, dtype=np.int64)
    return start + -(-(j * 10**9) // (period_ns * fps))


def test_the_recording_made_meanwhile_validates_and_holds_only_the_good_headset(attacked):
    from xrtk.plugins.lerobot import check

    run = attacked
    rep = run.validation
    assert rep.ok, rep.errors
    rec = run.summary["recorder"]
    assert rec["episodes_interrupted"] == 0 and rec["episodes_discarded"] == 0, rec
    assert rec["dropped_frames"] == rec["tracking_lost_frames"] == rec["invalid_xr_frames"] == 0, rec
    ds = check.Dataset(run.root)
    assert len(ds.episodes) == rec["episodes_saved"] == len(run.episode_starts) >= 4
    assert run.episode_starts[0] == 0
    commands = np.array(run.guard.sent)
    exact = np.array(run.exact)
    for ep, start in zip(ds.episodes, run.episode_starts, strict=True):
        d = ds.read_episode(ep)
        ticks = row_ticks(start, ep.length, run.clock.period_ns, ds.fps)
        assert ticks[-1] < len(commands)
        # each row's action is the command the robot got at that tick (float32)
        assert np.array_equal(d["action"], commands[ticks].astype(np.float32)), ep.index
        # and its controllers are GOOD's at that tick (the masher's sit 0.3 m to the side)
        for side in ("left", "right"):
            want = np.array(
                [run.good_frame(int(k)).controller(side).pose.to_array() for k in ticks[exact[ticks]]]
            )
            got = d[f"xr.{side}.pose"][exact[ticks]]
            assert np.allclose(got, want, atol=1e-5), (ep.index, side)


def test_the_command_guard_catches_what_it_checks():
    from types import SimpleNamespace

    from xrtk.types import RobotCommand

    class Arm:  # two joints within +-1 rad, 9 rad/s: 0.1 rad a tick at 90 Hz
        description = SimpleNamespace(
            joint_names=("a", "b"),
            lower=np.array([-1.0, -1.0]),
            upper=np.array([1.0, 1.0]),
            velocity_limit=np.array([9.0, 9.0]),
        )

        def __init__(self):
            self.got = []

        def write(self, command):
            self.got.append(command.position.copy())

    arm = Arm()
    guard = CommandGuard(arm, 90.0)
    guard.start(np.zeros(2))
    for q in ([0.1, -0.1], [0.3, -0.1], [0.3, np.nan], [0.3, 1.2]):
        arm.write(RobotCommand(("a", "b"), np.array(q)))
    assert len(arm.got) == guard.checked == 4  # every command is passed on, checked or not
    v = guard.violations
    assert len(v) == 3 and "a moves +0.2" in v[0] and "not finite at ['b']" in v[1], v
    assert "b = 1.200000 outside its limits" in v[2] and "b moves +1.3" in v[2], v


def test_the_row_to_tick_map_matches_the_recorder():
    # 90 Hz ticks (11111111 ns), 50 fps rows: row j comes from the first tick at least j / 50 s in;
    # tick 19 is 0.099999999 s in, so row 5 comes from tick 20
    assert row_ticks(10, 6, round(1e9 / 90), 50).tolist() == [10, 12, 14, 16, 18, 20]


def test_the_hostile_traffic_is_the_same_from_several_threads(monkeypatch):
    # flood()'s clients are threads: xr_hostile's lazily built base frames must not be built twice
    # (or read half built), else a seed no longer replays
    import sys

    monkeypatch.setattr(xr_hostile, "_BASES", [])
    old = sys.getswitchinterval()
    sys.setswitchinterval(1e-6)  # switch threads as often as possible
    got: dict[int, list[str]] = {}
    try:
        threads = [
            threading.Thread(
                target=lambda i=i: got.__setitem__(
                    i, [k for k, _ in xr_hostile.hostile_traffic(np.random.default_rng(SEED), 40)]
                )
            )
            for i in range(4)
        ]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
    finally:
        sys.setswitchinterval(old)
    assert len(xr_hostile._BASES) == 8
    assert got[0] == got[1] == got[2] == got[3]
