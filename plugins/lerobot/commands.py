"""CLI: ``xrtk dataset info|validate|recover|export|replay|view`` and ``xrtk retarget``."""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import time
from pathlib import Path
from typing import Any

import numpy as np

from xrtk.errors import DeviceError, XrtkError
from xrtk.hookspecs import Command, Kind, hookimpl
from xrtk.runcmd import add_set_argument

log = logging.getLogger("xrtk.dataset")


def _dataset(path: str):
    from xrtk.plugins.lerobot.check import Dataset, NoDataset

    try:
        return Dataset(path)
    except NoDataset as exc:  # "no dataset at PATH (...)"
        raise XrtkError(str(exc)) from None
    except (OSError, ValueError, KeyError) as exc:
        raise XrtkError(f"{path}: cannot read the dataset: {exc}") from None


# -- xrtk dataset ---------------------------------------------------------------------------------
def cmd_info(args: argparse.Namespace) -> int:
    from xrtk.plugins.lerobot.check import describe

    _dataset(args.path)
    if args.json:
        ds = _dataset(args.path)
        print(
            json.dumps(
                {
                    "info": ds.info,
                    "tasks": ds.tasks,
                    "episodes": [
                        {"episode_index": e.index, "length": e.length, "tasks": e.tasks, **e.extra}
                        for e in ds.episodes
                    ],
                },
                indent=2,
                default=str,
            )
        )
    else:
        print(describe(args.path, episodes=args.episodes))
    return 0


def cmd_validate(args: argparse.Namespace) -> int:
    from xrtk.plugins.lerobot.check import validate

    rep = validate(args.path, decode_videos=not args.no_video)
    for w in rep.warnings:
        print(f"warning: {w}")
    for e in rep.errors:
        print(f"error: {e}")
    c = rep.checked
    if rep.ok:
        print(
            f"{args.path}: ok ({c.get('episodes', 0)} episodes, {c.get('frames', 0)} frames, "
            f"{c.get('videos', 0)} cameras)"
        )
        return 0
    print(f"{args.path}: {len(rep.errors)} problem(s)")
    return 1


def cmd_recover(args: argparse.Namespace) -> int:
    """What the next recording does first: finish an interrupted commit, remove what a crash left."""
    from xrtk.errors import DeviceError
    from xrtk.plugins.lerobot import layout
    from xrtk.plugins.lerobot.client import lock_folder, release_lock

    ds = _dataset(args.path)
    try:
        lock = lock_folder(ds.root)
    except DeviceError as exc:
        raise XrtkError(str(exc).removeprefix("recorder: ")) from None
    try:
        report = layout.recover(ds.root)
    finally:
        release_lock(lock)
    done = []
    if report["completed_commit"]:
        done.append("completed the interrupted commit of an episode")
    if report["removed"]:
        done.append(f"removed {len(report['removed'])} file(s) left by an interrupted recording")
    if report["rewrote"]:
        done.append(f"rewrote {', '.join(report['rewrote'])}")
    print(f"{args.path}: " + ("; ".join(done) if done else "nothing to recover"))
    return 0


def cmd_export(args: argparse.Namespace) -> int:
    from xrtk.plugins.lerobot.check import validate
    from xrtk.plugins.lerobot.export import export_v21

    try:
        r = export_v21(args.path, args.output, overwrite=args.overwrite)
    except (OSError, ValueError) as exc:
        raise XrtkError(f"export: {exc}") from None
    rep = validate(args.output, decode_videos=False)
    print(
        f"exported {r['episodes']} episodes ({r['frames']} frames, {r['videos']} videos) to {r['out']} as "
        f"LeRobotDataset v2.1" + ("" if rep.ok else f"; validation found {len(rep.errors)} problem(s)")
    )
    for e in rep.errors:
        print(f"error: {e}")
    return 0 if rep.ok else 1


def cmd_replay(args: argparse.Namespace) -> int:
    """Drive a robot (the pipeline's, simulated by default) with the recorded actions of one episode."""
    from xrtk.pipeline import build_pipeline, load_pipeline
    from xrtk.safety import SafetyLayer

    ds = _dataset(args.path)
    if args.episode >= len(ds.episodes):
        raise XrtkError(f"{args.path} has {len(ds.episodes)} episodes; no episode {args.episode}")
    ep = ds.episodes[args.episode]
    data = ds.read_episode(ep, columns=["action", "observation.state", "episode_index"])
    spec = load_pipeline(args.pipeline, args.overrides, args.registry)
    spec.recorder = None
    pipe = build_pipeline(spec)
    robot = pipe.robot
    desc = robot.description
    cols, missing = _action_columns(ds.features["action"].get("names") or [], desc)
    safety = SafetyLayer(spec.safety, desc, ds.fps * args.speed)  # the pipeline's limits apply to replays too
    err = _drive(robot, safety, data, cols, ep.length, 1.0 / ds.fps / args.speed)
    clamps = {
        k: v for k, v in safety.report().items() if isinstance(v, int) and not isinstance(v, bool) and v
    }
    print(
        f"replayed episode {ep.index} ({ep.length} frames, {ep.length / ds.fps:.1f} s at {args.speed:g}x) on "
        f"{desc.name} ({spec.robot.type})"
        + (f"; joints not in the dataset held: {', '.join(missing)}" if missing else "")
    )
    if err.size:
        print(f"  measured vs recorded state: mean |error| {err.mean():.4f}, max {err.max():.4f} (rad or m)")
    if clamps:
        print("  safety layer: " + ", ".join(f"{k} {v}" for k, v in clamps.items()))
    return 0


def cmd_view(args: argparse.Namespace) -> int:
    """Serve a browser viewer of the dataset (xrtk.plugins.console.viewer) until Ctrl-C."""
    from xrtk.plugins.console.viewer import run_view

    return run_view(_dataset(args.path), args)


def _action_columns(names: list[str], desc: Any) -> tuple[list[int], list[str]]:
    """For each robot joint its column in the dataset's actions (-1: not recorded), and the joints not recorded."""
    missing = [n for n in desc.joint_names if n not in names]
    if len(missing) == len(desc.joint_names):
        raise XrtkError(
            f"the dataset's actions ({', '.join(names[:6])}...) name none of robot {desc.name!r}'s joints"
        )
    return [names.index(n) if n in names else -1 for n in desc.joint_names], missing


def _drive(robot: Any, safety: Any, data: dict[str, Any], cols: list[int], length: int, period: float) -> Any:
    """Send the recorded actions through the safety layer on the dataset's time grid; the robot holds at
    the end. Returns |measured - recorded state| per frame and recorded joint."""
    from xrtk.types import RobotCommand

    names = robot.description.joint_names
    err = []
    robot.connect()
    try:
        state = robot.read()
        safety.start(state)
        t0 = time.monotonic()
        target = state.position.copy()
        for k in range(length):
            for i, c in enumerate(cols):
                if c >= 0:
                    target[i] = data["action"][k, c]
            cmd = RobotCommand(names, target.copy())
            safety.apply(cmd, state)
            robot.write(cmd)
            delay = t0 + (k + 1) * period - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            state = robot.read()
            if k + 1 < length:
                rec = data["observation.state"][k + 1]
                err.append([abs(state.position[i] - rec[c]) for i, c in enumerate(cols) if c >= 0])
    finally:
        try:
            robot.hold()
        finally:
            robot.close()
    return np.array(err) if err else np.zeros((0, 1))


def add_dataset_arguments(p: argparse.ArgumentParser) -> None:
    sub = p.add_subparsers(dest="dataset_command", metavar="SUBCOMMAND")
    i = sub.add_parser(
        "info", help="what a dataset holds: features, tasks, episodes (with dropped/tracking counts)"
    )
    i.add_argument("path")
    i.add_argument("--episodes", type=int, default=20, help="list at most this many episodes")
    i.add_argument("--json", action="store_true", help="print JSON")
    i.set_defaults(func=cmd_info)
    v = sub.add_parser(
        "validate", help="check schema, frame counts, the timestamp grid, videos against rows, stats"
    )
    v.add_argument("path")
    v.add_argument(
        "--no-video", action="store_true", help="only check that video files exist (do not read them)"
    )
    v.set_defaults(func=cmd_validate)
    rc = sub.add_parser(
        "recover", help="finish what a crash interrupted (as the next recording into the folder does)"
    )
    rc.add_argument("path")
    rc.set_defaults(func=cmd_recover)
    e = sub.add_parser("export", help="write the dataset in another format (lerobot-v2.1: what openpi reads)")
    e.add_argument("path")
    e.add_argument("--format", choices=["lerobot-v2.1"], default="lerobot-v2.1")
    e.add_argument("--output", "-o", required=True, help="folder to write")
    e.add_argument("--overwrite", action="store_true", help="replace OUTPUT if it exists")
    e.set_defaults(func=cmd_export)
    r = sub.add_parser(
        "replay", help="drive a robot (simulated by default) with an episode's recorded actions"
    )
    r.add_argument("path")
    r.add_argument("--pipeline", default="default", help="pipeline whose robot to drive (default: default)")
    r.add_argument("--episode", type=int, default=0)
    r.add_argument("--speed", type=float, default=1.0, help="playback speed factor")
    add_set_argument(r, "robot.viewer=true")
    r.set_defaults(func=cmd_replay)
    from xrtk.plugins.console.viewer import add_view_arguments

    w = sub.add_parser("view", help="play an episode in the browser: the robot in 3-D, the cameras, plots")
    add_view_arguments(w)
    w.set_defaults(func=cmd_view)
    p.set_defaults(func=lambda args: (p.print_help(), 2)[1])


# -- xrtk retarget --------------------------------------------------------------------------------
def retarget(
    session: str,
    pipeline: str | None,
    output: str,
    registry: Any,
    overrides: list[str] | None = None,
    episodes: list[int] | None = None,
    speed: float = 1.0,
    quiet: bool = False,
) -> list[dict[str, Any]]:
    """Run each recorded episode's XR stream through ``pipeline`` and record a new dataset at ``output``."""
    from xrtk.loop import ControlLoop
    from xrtk.pipeline import build_pipeline, load_pipeline

    ds = _dataset(session)
    if "xr.status" not in ds.features:
        raise XrtkError(f"{session} holds no XR stream (xr.* features): record it with the lerobot recorder")
    todo = episodes if episodes is not None else [e.index for e in ds.episodes]
    out_root = str(Path(output).expanduser().resolve())
    if Path(out_root).resolve() == ds.root.resolve():
        raise XrtkError("retarget: the output must be another folder than the session")
    results = []
    for idx in todo:
        if idx >= len(ds.episodes):
            raise XrtkError(f"{session} has {len(ds.episodes)} episodes; no episode {idx}")
        ep = ds.episodes[idx]
        spec = _retarget_spec(load_pipeline(pipeline, overrides, registry), registry, ds, ep, speed, out_root)
        pipe = build_pipeline(spec)
        duration = ep.length / ds.fps / speed
        if not quiet:
            print(
                f"retarget: episode {idx} ({ep.length} frames, {duration:.1f} s) through {spec.name} "
                f"({spec.robot.type}) -> {out_root}",
                flush=True,
            )
        # the replay starts with the new episode (which waits for the cameras) and the run ends with the replay
        pipe.xr.start_when = lambda rec=pipe.recorder: rec.episodes_begun > 0
        cap = duration + pipe.recorder.s.camera_timeout_s + 10.0
        summary = ControlLoop(pipe, on_tick=_stop_when_replayed).run(cap, install_signals=False)
        rec = summary.get("recorder") or {}
        if rec.get("error"):
            raise DeviceError(f"retarget: recording failed: {rec['error']}")
        results.append(
            {
                "episode": idx,
                "ticks": summary["ticks"],
                "saved": rec.get("episodes_saved", 0),
                "frames": rec.get("frames_saved", 0),
            }
        )
    return results


def _retarget_spec(spec: Any, registry: Any, ds: Any, ep: Any, speed: float, out_root: str) -> Any:
    """``spec`` with its XR source replaced by the episode's replay and its recorder by one writing
    ``out_root`` (the pipeline's own lerobot settings kept, root, fps and task from the session)."""
    from xrtk.pipeline import Section
    from xrtk.plugins.lerobot.recorder import LeRobotRecorderSettings
    from xrtk.plugins.lerobot.replay_source import DatasetReplaySettings

    spec.xr = Section(
        "xr",
        "lerobot-replay",
        "xr",
        registry.get(Kind.XR_SOURCE, "lerobot-replay"),
        DatasetReplaySettings(root=str(ds.root), episode=ep.index, speed=speed),
        spec.xr.path,
        spec.xr.location,
    )
    rec_settings = {
        "root": out_root,
        "fps": ds.fps,
        "task": ep.tasks[0] if ep.tasks else spec.task,
        "auto_start": True,
        "episode_s": 0.0,
        "keyboard": False,
        "save_on_exit": True,
        "start_stop_button": None,
        "discard_button": None,
    }
    if spec.recorder is not None and spec.recorder.type == "lerobot":
        spec.recorder.settings = dataclasses.replace(spec.recorder.settings, **rec_settings)
    else:
        spec.recorder = Section(
            "recorder",
            "lerobot",
            "recorder",
            registry.get(Kind.RECORDER, "lerobot"),
            LeRobotRecorderSettings(**rec_settings),
            ("recorder",),
            spec.xr.location,
        )
    return spec


def _stop_when_replayed(loop: Any) -> None:
    if loop.p.xr.finished:
        loop.stop("episode replayed")


def cmd_retarget(args: argparse.Namespace) -> int:
    from xrtk.plugins.lerobot.check import validate

    eps = [int(x) for x in args.episodes.split(",")] if args.episodes else None
    res = retarget(args.session, args.pipeline, args.output, args.registry, args.overrides, eps, args.speed)
    rep = validate(args.output, decode_videos=False)
    frames = sum(r["frames"] for r in res)
    print(
        f"retarget: {len(res)} episodes, {frames} frames written to {args.output}"
        + ("" if rep.ok else f"; validation: {'; '.join(rep.errors[:3])}")
    )
    return 0 if rep.ok else 1


def add_retarget_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("session", help="a dataset recorded with the lerobot recorder (it holds the XR stream)")
    p.add_argument(
        "--pipeline", required=True, help="the pipeline (robot, control modes, cameras) to run it through"
    )
    p.add_argument("--output", "-o", required=True, help="folder of the new dataset")
    p.add_argument("--episodes", help="comma-separated episode indices (default: all)")
    p.add_argument("--speed", type=float, default=1.0, help="playback speed factor (1 = as recorded)")
    add_set_argument(p, "control[0].backend=qp")


@hookimpl
def xrtk_cli_commands() -> list[Command]:
    return [
        Command(
            "dataset",
            "inspect, validate, export and replay LeRobot datasets",
            add_dataset_arguments,
            lambda args: 2,
        ),
        Command(
            "retarget",
            "run a recorded XR session through another pipeline (robot, IK) into a new dataset",
            add_retarget_arguments,
            cmd_retarget,
        ),
    ]
