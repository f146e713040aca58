"""The progress reporter of long commands: title at once, plain lines on a pipe, a bar on a TTY."""

import io

from xrtk.progress import Progress


class _Clock:
    def __init__(self):
        self.t = 0.0

    def __call__(self):
        return self.t


class _Tty(io.StringIO):
    def isatty(self):
        return True


def test_title_first_then_rate_limited_plain_lines():
    out, clock = io.StringIO(), _Clock()
    with Progress(
        "xrtk bench demo", total=4, unit="segment", stream=out, min_interval_s=1.0, clock=clock
    ) as bar:
        assert out.getvalue() == "xrtk bench demo ...\n"
        bar.advance(note="a")  # shown (first line)
        bar.advance(note="b")  # same instant: rate-limited away
        clock.t = 2.0
        bar.advance(note="c")
        bar.advance(note="d")  # last step is always shown
    lines = out.getvalue().splitlines()
    assert lines == [
        "xrtk bench demo ...",
        "  1/4 segments (25%), 0 s - a",
        "  3/4 segments (75%), 2 s - c",
        "  4/4 segments (100%), 2 s - d",
    ]


def test_tty_draws_a_bar_in_place():
    out = _Tty()
    with Progress("t", total=2, stream=out) as bar:
        bar.advance()
        bar.advance()
    text = out.getvalue()
    assert text.count("\r") == 2 and "[####################] 2/2 steps" in text and text.endswith("\n")


def test_closed_stream_does_not_raise():
    out = io.StringIO()
    bar = Progress("t", stream=out)
    out.close()
    bar.advance()  # must not raise
