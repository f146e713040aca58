"""argparse ``type=`` checkers shared by every sub-command, so a bad number is a one-line error.

``type=at_least(1)`` for counts, ``type=seconds`` for durations (0 allowed), ``type=positive_seconds``
for periods, ``type=comma_choices(...)`` for comma lists of known names. Each raises ``argparse.ArgumentTypeError`` with the rule broken.
"""

from __future__ import annotations

import argparse
from collections.abc import Callable


def at_least(minimum: int) -> Callable[[str], int]:
    """An integer >= ``minimum``."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
        if value < minimum:
            raise argparse.ArgumentTypeError(f"must be at least {minimum}, got {value}")
        return value

    parse.__name__ = f"integer >= {minimum}"
    return parse


def seconds(text: str) -> float:
    """A duration in seconds, >= 0 (what 0 means is the option's to say)."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number of seconds, got {text!r}") from None
    if not value >= 0 or value == float("inf"):
        raise argparse.ArgumentTypeError(f"must be a number of seconds >= 0, got {text}")
    return value


def positive_seconds(text: str) -> float:
    """A duration in seconds, > 0 (a period)."""
    value = seconds(text)
    if value <= 0:
        raise argparse.ArgumentTypeError(f"must be a number of seconds > 0, got {text}")
    return value


def comma_choices(*choices: str) -> Callable[[str], str]:
    """A comma-separated list of ``choices`` (returned unchanged)."""

    def parse(text: str) -> str:
        unknown = [c for c in text.split(",") if c not in choices]
        if unknown:
            raise argparse.ArgumentTypeError(
                f"unknown {', '.join(map(repr, unknown))}; choose from: {', '.join(choices)}"
            )
        return text

    parse.__name__ = "comma list"
    return parse
