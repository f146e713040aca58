"""``xrtk bench record``: the title at once, a progress line per run, the shared stand-in devices."""

from __future__ import annotations

import argparse


def _args(**kw) -> argparse.Namespace:
    from xrtk.plugins.lerobot import bench

    p = argparse.ArgumentParser()
    bench.add_arguments(p)
    return p.parse_args(
        [
            "--duration",
            "0.6",
            "--segments",
            "2",
            "--cameras",
            "1",
            "--width",
            "64",
            "--height",
            "48",
            "--episode-s",
            "0.2",
            *[x for k, v in kw.items() for x in (f"--{k}", str(v))],
        ]
    )


def test_bench_record_shows_progress_from_the_start(monkeypatch, capsys):
    from xrtk.plugins.lerobot import bench

    run = bench._run
    seen = []

    def spy(args, root, duration):
        seen.append(capsys.readouterr().err)  # what was shown before this run began
        return run(args, root, duration)

    monkeypatch.setattr(bench, "_run", spy)
    result = bench.run(_args())
    err = capsys.readouterr().err
    assert seen[0] == "xrtk bench record: 2 x (0.3 s without + 0.3 s with the recorder) ...\n"
    assert [s.count("runs") for s in seen[1:]] == [1, 1, 1]  # one line per finished run, as it finishes
    assert "4/4 runs (100%)" in err and "segment 2/2 recording:" in err
    rows = {r["run"]: r for r in result["rows"]}
    assert rows["recording"]["episodes"] >= 1 and rows["recording"]["dropped"] == 0
    assert result["machine"].count("cores") == 1  # the core's machine_description()
