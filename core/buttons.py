"""One button grammar: ``SIDE.BUTTON`` names a controller button, ``null`` means no button.

``SIDE`` is ``left`` or ``right``; ``BUTTON`` is ``primary`` (X on the left controller, A on the
right), ``secondary`` (Y / B), ``menu`` or ``axis_click`` (the thumbstick pressed). A settings
field typed ``Button | None`` accepts exactly these spellings from YAML and reports anything else
with its file:line:col and the valid choices (:meth:`Button.parse` is what the settings validator
calls).

Every consumer of buttons (the e-stop, the recorder's episode controls, the head gimbal's recenter,
console actions) declares what it claims as :class:`ButtonClaim` records; :func:`check_claims`
refuses a pipeline in which two consumers claim one button, as joints are checked.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar

SIDES = ("left", "right")
NAMES = ("primary", "secondary", "menu", "axis_click")
#: every valid spelling, in a stable order
SPELLINGS = tuple(f"{side}.{name}" for side in SIDES for name in NAMES)


@dataclass(frozen=True, slots=True)
class Button:
    """A controller button (hashable, so sets of pressed buttons are cheap)."""

    side: str
    name: str
    type_name: ClassVar[str] = "a button (SIDE.BUTTON)"

    @classmethod
    def parse(cls, value: Any) -> Button:
        """``"left.menu"`` -> Button; a ValueError naming the valid spellings otherwise."""
        if isinstance(value, Button):
            return value
        if isinstance(value, str) and value in SPELLINGS:
            side, name = value.split(".")
            return cls(side, name)
        raise ValueError(
            f"{value!r} is not a button; choose one of: {', '.join(SPELLINGS)} (or null for none)"
        )

    def __str__(self) -> str:
        return f"{self.side}.{self.name}"

    def pressed(self, frame: Any) -> bool:
        """Whether this button is held in ``frame`` (an XRFrame or None)."""
        if frame is None:
            return False
        c = frame.left if self.side == "left" else frame.right
        return bool(c is not None and getattr(c, self.name))


def pressed_buttons(frame: Any, buttons: frozenset[Button]) -> frozenset[Button]:
    """The subset of ``buttons`` held in ``frame``."""
    if frame is None or not buttons:
        return frozenset()
    return frozenset(b for b in buttons if b.pressed(frame))


@dataclass(frozen=True, slots=True)
class ButtonClaim:
    """``owner`` (e.g. ``"safety.estop_button"``) uses ``button`` for ``purpose``."""

    button: Button
    owner: str
    purpose: str = ""


def check_claims(claims: list[ButtonClaim]) -> list[str]:
    """One message per button claimed by two or more owners (empty when every button has one owner)."""
    by_button: dict[Button, list[ButtonClaim]] = {}
    for c in claims:
        by_button.setdefault(c.button, []).append(c)
    return [
        f"button {b} is claimed by {' and '.join(c.owner for c in cs)}; give each its own button (or null)"
        for b, cs in by_button.items()
        if len(cs) > 1
    ]
