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
        raise ValueError(f"{value!r} is not a button; choose one of: {', '.join(SPELLINGS)}{_hint(value)}")

    def __str__(self) -> str:
        return f"{self.side}.{self.name}"

    def pressed(self, frame: Any) -> bool:
        """Whether this button is held in ``frame`` (an XRFrame or None)."""
        if frame is None:
            return False
        c = frame.left if self.side == "left" else frame.right
        return bool(c is not None and getattr(c, self.name))


def _hint(value: Any) -> str:
    """What to write instead of an old spelling: null for "none" / "", ``left.primary`` for ``left_primary``."""
    if value is False or (isinstance(value, str) and value.strip().lower() in ("", "none", "off", "null")):
        return "; write null for no button"
    dotted = value.replace("_", ".", 1) if isinstance(value, str) else ""
    if dotted in SPELLINGS:
        return f"; write {dotted}"
    return " (or null for none)"


def coerce_button_fields(obj: Any, names: tuple[str, ...] | list[str]) -> None:
    """For settings built from Python code: turn each named field given as its spelling into a
    Button (None stays None); a wrong spelling is ``ValueError("field: ...")``, located by the
    settings validator at that field."""
    for name in names:
        v = getattr(obj, name)
        if v is not None and not isinstance(v, Button):
            try:
                setattr(obj, name, Button.parse(v))
            except ValueError as exc:
                raise ValueError(f"{name}: {exc}") from None


def pressed_buttons(frame: Any, buttons: frozenset[Button]) -> frozenset[Button]:
    """The subset of ``buttons`` held in ``frame``."""
    if frame is None or not buttons:
        return frozenset()
    return frozenset(b for b in buttons if b.pressed(frame))


@dataclass(frozen=True, slots=True)
class ButtonClaim:
    """``owner`` uses ``button`` for ``purpose``.

    A consumer's ``claimed_buttons()`` names as ``owner`` the settings field that holds the button
    (``"estop_button"``, ``"recenter"``); :func:`xrtk.pipeline.build_pipeline` prefixes its section's
    dotted path (``"safety.estop_button"``, ``"control[1].recenter"``) before checking them.
    """

    button: Button
    owner: str
    purpose: str = ""


def clashes(claims: list[ButtonClaim]) -> list[list[ButtonClaim]]:
    """The claims of every button claimed by two or more owners, in the order the buttons were first claimed."""
    by_button: dict[Button, list[ButtonClaim]] = {}
    for c in claims:
        by_button.setdefault(c.button, []).append(c)
    return [cs for cs in by_button.values() if len(cs) > 1]


def clash_message(claims: list[ButtonClaim]) -> str:
    """``button left.menu is claimed by A and B; ...`` for the claims of one button."""
    owners = " and ".join(c.owner for c in claims)
    return f"button {claims[0].button} is claimed by {owners}; give each its own button (or null)"


def check_claims(claims: list[ButtonClaim]) -> list[str]:
    """One message per button claimed by two or more owners (empty when every button has one owner)."""
    return [clash_message(cs) for cs in clashes(claims)]
