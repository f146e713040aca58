"""``xrtk bench record``: the control loop with and without the lerobot recorder, side by side.

Default load (the paper's VLA data collection): a 14-joint kinematic arm at the control rate, the
synthetic operator, three 424x240 pattern cameras at 50 fps (the stand-ins of :mod:`.fakes`), recorded at 50 fps for ``--duration`` seconds
(5 minutes) in 20 s episodes. The same pipeline runs first without and then with the recorder;
the table gives tick times, overruns, frames recorded and dropped. ``--pipeline P`` benchmarks a
real pipeline (its robot, control modes and cameras) instead of the built-in kinematic arm.
"""

from __future__ import annotations

import shutil
import tempfile
from pathlib import Path
from typing import Any

from xrtk.hookspecs import Benchmark, Kind, hookimpl


def _builtin_registry() -> Any:
    from xrtk.devices import synthetic
    from xrtk.plugins.lerobot import fakes, recorder
    from xrtk.registry import Registry

    reg = Registry()
    reg.register(synthetic, name="xrtk:synthetic", distribution="xrtk", version="bench")
    reg.register(recorder, name="xrtk:lerobot", distribution="xrtk", version="bench")
    reg.register(fakes, name="xrtk:lerobot-fakes", distribution="xrtk", version="bench")
    return reg


def _builtin_text(args: Any) -> str:
    cams = "".join(
        f"    - {{type: pattern, name: cam{i}, width: {args.width}, height: {args.height}, "
        f"fps: {args.fps}}}\n"
        for i in range(args.cameras)
    )
    return (
        f"name: bench-record\nrate_hz: {args.rate}\ntask: bench\nxr: {{type: synthetic}}\n"
        f"robot: {{type: fake-arm, joints: {args.joints}}}\ncontrol: [{{type: follow}}]\n"
        f"video:\n  sources:\n{cams}"
    )


def _run(args: Any, root: Path | None, duration: float) -> tuple[dict[str, Any], Any]:
    from xrtk.loop import ControlLoop
    from xrtk.pipeline import Section, build_pipeline, load_pipeline
    from xrtk.plugins.lerobot.recorder import LeRobotRecorderSettings

    if args.pipeline:
        from xrtk.registry import default_registry

        reg = default_registry()
        spec = load_pipeline(args.pipeline, [], reg)
    else:
        reg = _builtin_registry()
        spec = load_pipeline("bench-record.yaml", [], reg, text=_builtin_text(args))
    if root is None:
        spec.recorder = None
    else:
        rs = LeRobotRecorderSettings(
            root=str(root),
            fps=args.fps,
            auto_start=True,
            episode_s=args.episode_s,
            keyboard=False,
            progress=False,
            codec=args.codec,
            start_stop_button=None,
            discard_button=None,
            writer_priority=args.writer_priority,
        )
        spec.recorder = Section(
            "recorder",
            "lerobot",
            "recorder",
            reg.get(Kind.RECORDER, "lerobot"),
            rs,
            ("recorder",),
            spec.xr.location,
        )
    pipe = build_pipeline(spec)
    loop = ControlLoop(pipe)
    return loop.run(duration, install_signals=False), loop


def _merge(hists: list[Any]) -> Any:
    from xrtk.stats import LatencyHistogram

    out = LatencyHistogram()
    for h in hists:
        out.counts += h.counts
        out.count += h.count
        out.total_ns += h.total_ns
        out.max_ns = max(out.max_ns, h.max_ns)
    return out


def _combine(runs: list[tuple[dict[str, Any], Any]]) -> dict[str, Any]:
    """One summary from several segments: ticks and overruns add up, histograms merge."""
    ticks = sum(s["ticks"] for s, _ in runs)
    elapsed = sum(s["duration_s"] for s, _ in runs)
    stages = {}
    for name in runs[0][1].stages:
        stages[name] = _merge([lp.stages[name] for _, lp in runs if name in lp.stages]).summary_us()
    rec: dict[str, Any] = {}
    for s, _ in runs:
        for k, v in (s.get("recorder") or {}).items():
            if isinstance(v, (int, float)) and not isinstance(v, bool):
                rec[k] = rec.get(k, 0) + v
            elif k == "error":
                rec[k] = v
    return {
        "ticks": ticks,
        "achieved_hz": round(ticks / max(elapsed, 1e-9), 2),
        "overruns": sum(s["overruns"] for s, _ in runs),
        "tick": _merge([lp.tick_hist for _, lp in runs]).summary_us(),
        "stages": stages,
        "recorder": rec,
    }


def _alternate(args: Any, root: Path) -> tuple[list, list, int, float]:
    """Segments without and with the recorder in turn, so drift in the machine's load hits both alike."""
    from xrtk.progress import Progress

    segments = args.segments or max(1, round(args.duration / 10))
    seg = args.duration / segments
    base_runs, rec_runs = [], []
    title = f"xrtk bench record: {segments} x ({seg:g} s without + {seg:g} s with the recorder)"
    with Progress(title, total=2 * segments, unit="run", min_interval_s=0.0) as bar:  # a line per run
        for i in range(segments):
            base_runs.append(_run(args, None, seg))
            bar.advance(note=f"segment {i + 1}/{segments} without the recorder")
            rec_runs.append(_run(args, root, seg))
            r = rec_runs[-1][0].get("recorder") or {}
            bar.advance(
                note=f"segment {i + 1}/{segments} recording: {r.get('episodes_saved', 0)} episodes saved, "
                f"{r.get('dropped_frames', 0)} frames dropped"
            )
    return base_runs, rec_runs, segments, seg


def _row(name: str, s: dict[str, Any]) -> dict[str, Any]:
    r = {
        "run": name,
        "ticks": s["ticks"],
        "hz": s["achieved_hz"],
        "tick_p50_us": round(s["tick"]["p50_us"]),
        "tick_p99_us": round(s["tick"]["p99_us"]),
        "tick_max_us": round(s["tick"]["max_us"]),
        "overruns": s["overruns"],
    }
    st = s["stages"].get("recorder")
    r["add_p99_us"] = round(st["p99_us"], 1) if st else "-"
    return r


def run(args: Any) -> dict[str, Any]:
    from xrtk.plugins.lerobot import layout
    from xrtk.plugins.lerobot.check import validate
    from xrtk.stats import machine_description

    tmp = Path(args.root) if args.root else Path(tempfile.mkdtemp(prefix="xrtk-bench-record-"))
    root = tmp / "dataset"
    if root.exists():
        shutil.rmtree(root)
    base_runs, rec_runs, segments, seg = _alternate(args, root)
    base, rec = _combine(base_runs), _combine(rec_runs)
    eps = layout.read_episodes(root)
    dropped = int(sum(e.get("xrtk/dropped_frames", 0) for e in eps))
    frames = int(sum(e["length"] for e in eps))
    rep = validate(root)
    rows = [_row("no recorder", base), _row("recording", rec)]
    rows[0].update({"episodes": "-", "frames": "-", "dropped": "-"})
    rows[1].update({"episodes": len(eps), "frames": frames, "dropped": dropped})
    ratio = rec["tick"]["p99_us"] / max(base["tick"]["p99_us"], 1e-9)
    notes = [
        _load_note(args, root, segments, seg),
        f"p99 tick ratio recording / not recording: {ratio:.2f} (target <= 1.2) -> {'PASS' if ratio <= 1.2 else 'MISS'}",
        (
            f"dropped frames: {dropped} (target 0) -> {'PASS' if dropped == 0 else 'MISS'}; {frames} frames "
            f"recorded of ~{int(args.duration * args.fps)} ({rec['recorder'].get('repeated_frames', 0)} repeated)"
        ),
        f"dataset: {_size_mb(root):.1f} MB, validate {'ok' if rep.ok else 'FAILED: ' + '; '.join(rep.errors[:3])}"
        + (f" (kept at {root})" if args.root else ""),
    ]
    if rec["recorder"].get("error"):
        notes.append(f"recorder error: {rec['recorder']['error']}")
    if not args.root:
        shutil.rmtree(tmp, ignore_errors=True)
    return {
        "rows": rows,
        "columns": list(rows[0]),
        "notes": notes,
        "machine": machine_description(),
        "p99_ratio": round(ratio, 3),
        "dropped_frames": dropped,
        "exit_code": 0 if (ratio <= 1.2 and dropped == 0 and rep.ok) else 1,
    }


def _load_note(args: Any, root: Path, segments: int, seg: float) -> str:
    """What was measured: cameras (as recorded), rates, robot, codec, writer, segments."""
    from xrtk.plugins.lerobot import layout

    info = layout.read_info(root) or {"features": {}}
    shapes = [info["features"][k]["shape"] for k in layout.video_keys(info["features"])]
    cams = (
        (f"{len(shapes)} camera(s) " + ", ".join(f"{w}x{h}" for h, w, _ in shapes))
        if shapes
        else "no cameras"
    )
    robot = (
        f"pipeline {args.pipeline}" if args.pipeline else f"{args.joints}-D state and action (kinematic arm)"
    )
    return (
        f"load: {cams}, recorded at {args.fps} fps, {robot}, control {args.rate:g} Hz, codec {args.codec}, "
        f"writer {args.writer_priority}, {args.duration:g} s recording and {args.duration:g} s not, "
        f"alternating in {segments} segment(s) of {seg:g} s; {args.episode_s:g} s episodes"
    )


def _size_mb(root: Path) -> float:
    return sum(p.stat().st_size for p in root.rglob("*") if p.is_file()) / 1e6


def add_arguments(p: Any) -> None:
    p.add_argument(
        "--duration",
        type=float,
        default=300.0,
        help="seconds recorded, and as many not recording (default 300: 5 minutes)",
    )
    p.add_argument("--fps", type=int, default=50, help="dataset frame rate and camera rate")
    p.add_argument("--cameras", type=int, default=3)
    p.add_argument("--width", type=int, default=424)
    p.add_argument("--height", type=int, default=240)
    p.add_argument("--joints", type=int, default=14, help="state/action size of the built-in arm")
    p.add_argument("--rate", type=float, default=90.0, help="control rate (Hz) of the built-in pipeline")
    p.add_argument("--episode-s", type=float, default=20.0, dest="episode_s", help="episode length")
    p.add_argument("--codec", default="h264", choices=["h264", "hevc", "av1"])
    p.add_argument(
        "--writer-priority",
        default="nice",
        choices=["nice", "idle"],
        dest="writer_priority",
        help="scheduling of the writer process (recorder setting writer_priority)",
    )
    p.add_argument(
        "--pipeline", help="benchmark this pipeline (its robot, modes, cameras) instead of the built-in one"
    )
    p.add_argument(
        "--segments",
        type=int,
        default=0,
        help="alternate no-recorder / recorder runs this many times (default: one pair per 10 s)",
    )
    p.add_argument("--root", help="keep the recorded dataset under this folder")


@hookimpl
def xrtk_benchmarks() -> list[Benchmark]:
    return [
        Benchmark(
            "record",
            "control loop p99 tick time and dropped frames, recording vs not (50 fps, 3 cameras)",
            run,
            add_arguments,
        )
    ]
