"""Robot backend ``composite``: one robot made of several backends, each built from its own section.

```yaml
robot:
  type: composite
  parts:
    - {type: ur, arms: {left: {...}, right: {...}}}
    - {type: dynamixel-head, port: /dev/ttyUSB0, mount_xyz: [-0.08, 0, 1.22]}
```

The pipeline validates every part like a top-level ``robot:`` section (its errors point at
``robot.parts[i]``) and builds it through the registry before the composite, which receives the
built backends. The description is the parts' descriptions one after the other: joints (no name may
be in two parts), limits, arms, hands, at most one head and one base, and one URDF of all parts in
the common robot frame. ``read`` / ``write`` / ``hold`` go to each part with its own joints (the
base twist to the part with the base); ``connect`` goes in order and ``close`` in reverse. When any
part fails (connect, read, write, hold), every part is told to hold before the error goes on.
"""

from __future__ import annotations

import itertools
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from xrtk.errors import ConfigError
from xrtk.hookspecs import Plugin, hookimpl
from xrtk.interfaces import BuildContext, RobotBackend
from xrtk.robots.models.urdf import materialize, merge_urdf
from xrtk.types import RobotCommand, RobotDescription, RobotState

log = logging.getLogger("xrtk.robots.composite")


@dataclass
class CompositeSettings:
    """Several robot backends driven as one robot."""

    parts: list[Any] = field(
        default_factory=list,
        metadata={
            "doc": "the robot sections to compose, each as under robot: ({type: ur, ...}); in order of "
            "connection and of the joints",
            "sections": "robot",
        },
    )

    def __post_init__(self) -> None:
        if not self.parts:
            raise ValueError("parts: give the robots to compose, e.g. [{type: ur}, {type: dynamixel-head}]")


def _label(i: int, part: RobotBackend) -> str:
    return f"parts[{i}] ({part.description.name})"


def _unique(what: str, owners: dict[str, list[str]]) -> list[str]:
    """One problem line per ``what`` (a joint, an arm side, ...) claimed by more than one part."""
    return [
        f"{what} {name!r} is in {' and in '.join(labels)}; each must belong to one part"
        for name, labels in owners.items()
        if len(labels) > 1
    ]


def _claims(labels: list[str], keys: list[Any]) -> dict[str, list[str]]:
    out: dict[str, list[str]] = {}
    for label, names in zip(labels, keys):
        for name in names:
            out.setdefault(name, []).append(label)
    return out


def merge_descriptions(parts: list[RobotBackend]) -> RobotDescription:
    """The description of ``parts`` as one robot; ConfigError with one line per clash between parts."""
    descs = [p.description for p in parts]
    labels = [_label(i, p) for i, p in enumerate(parts)]
    problems = _unique("joint", _claims(labels, [d.joint_names for d in descs]))
    problems += _unique("arm", _claims(labels, [d.arms for d in descs]))
    problems += _unique("hand", _claims(labels, [d.hands for d in descs]))
    for what, have in (("head", [d.head is not None for d in descs]), ("base", [d.base for d in descs])):
        if sum(have) > 1:
            problems.append(
                f"a {what} is in {' and in '.join(lb for lb, h in zip(labels, have) if h)}; one at most"
            )
    with_urdf = [(lb, Path(d.urdf).read_text(encoding="utf-8")) for lb, d in zip(labels, descs) if d.urdf]
    name = "+".join(d.name for d in descs)
    if problems:
        raise ConfigError(problems)
    try:  # links can clash too (frames the description does not list)
        urdf = str(materialize(name, merge_urdf(name, with_urdf))) if with_urdf else None
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
    return RobotDescription(
        name=name,
        joint_names=tuple(j for d in descs for j in d.joint_names),
        lower=np.concatenate([d.lower for d in descs]),
        upper=np.concatenate([d.upper for d in descs]),
        velocity_limit=np.concatenate([d.velocity_limit for d in descs]),
        urdf=urdf,
        arms={side: arm for d in descs for side, arm in d.arms.items()},
        head=next((d.head for d in descs if d.head is not None), None),
        base=any(d.base for d in descs),
        hands={side: hand for d in descs for side, hand in d.hands.items()},
        mimic={follower: m for d in descs for follower, m in d.mimic.items()},
        home={joint: q for d in descs for joint, q in d.home.items()},
        cameras=tuple(c for d in descs for c in d.cameras),
    )


class CompositeBackend(RobotBackend):
    """Several robot backends as one robot; see the module docstring."""

    def __init__(self, settings: CompositeSettings, ctx: BuildContext | None = None):
        for i, part in enumerate(settings.parts):
            if not isinstance(part, RobotBackend):
                raise TypeError(f"parts[{i}]: expected a built robot backend, got {type(part).__name__}")
        self.parts: list[RobotBackend] = list(settings.parts)
        self._desc = merge_descriptions(self.parts)
        bounds = np.cumsum([0] + [len(p.description.joint_names) for p in self.parts])
        self._slices = [slice(a, b) for a, b in itertools.pairwise(bounds)]
        self._commands = [RobotCommand.empty(p.description.joint_names) for p in self.parts]
        self._base = next((k for k, p in enumerate(self.parts) if p.description.base), None)
        self._connected: list[RobotBackend] = []

    @property
    def description(self) -> RobotDescription:
        return self._desc

    def connect(self) -> None:
        for part in self.parts:
            try:
                part.connect()
            except BaseException:
                self._hold_all(self._connected)
                for done in [part, *reversed(self._connected)]:
                    self._quietly(done.close, done, "close")
                self._connected.clear()
                raise
            self._connected.append(part)

    def read(self) -> RobotState:
        states = self._guarded(lambda: [p.read() for p in self.parts])
        efforts = [s.effort for s in states]
        state = RobotState(
            self._desc.joint_names,
            np.concatenate([s.position for s in states]),
            np.concatenate([s.velocity for s in states]),
            stamp_ns=min((s.stamp_ns for s in states if s.stamp_ns), default=time.monotonic_ns()),
            effort=np.concatenate(efforts) if all(e is not None for e in efforts) else None,
        )
        if self._base is not None:
            state.base_pose = states[self._base].base_pose
            state.base_velocity = states[self._base].base_velocity
        return state

    def write(self, command: RobotCommand) -> None:
        if command.hold:
            self.hold()
            return
        self._guarded(lambda: self._write_parts(command))

    def _write_parts(self, command: RobotCommand) -> None:
        for k, (part, sl, cmd) in enumerate(zip(self.parts, self._slices, self._commands)):
            cmd.position[:] = command.position[sl]
            cmd.base_velocity = command.base_velocity if k == self._base else None
            part.write(cmd)

    def hold(self) -> None:
        """Every part holds, even when one of them fails to (that error is raised after the others held)."""
        errors = self._hold_all(self.parts)
        if errors:
            raise errors[0]

    def close(self) -> None:
        """Close the parts in reverse order of connection; each is closed even when another fails."""
        errors = [e for p in reversed(self.parts) if (e := self._quietly(p.close, p, "close")) is not None]
        self._connected.clear()
        if errors:
            raise errors[0]

    def health(self) -> dict[str, Any]:
        out: dict[str, Any] = {}
        for i, part in enumerate(self.parts):
            key = part.description.name
            out[key if key not in out else f"{key}[{i}]"] = part.health()
        return out

    # -- failures --------------------------------------------------------------------------------
    def _guarded(self, step: Callable[[], Any]) -> Any:
        """Run ``step``; when it fails, every part holds before the error goes on."""
        try:
            return step()
        except BaseException:
            self._hold_all(self.parts)
            raise

    def _hold_all(self, parts: list[RobotBackend]) -> list[BaseException]:
        return [e for p in parts if (e := self._quietly(p.hold, p, "hold")) is not None]

    def _quietly(self, call: Callable[[], None], part: RobotBackend, what: str) -> BaseException | None:
        try:
            call()
        except Exception as exc:  # noqa: BLE001 - the other parts still have to hold / close
            log.error("composite: %s of %s failed: %s", what, part.description.name, exc)
            return exc
        return None


@hookimpl
def xrtk_robot_backends() -> list[Plugin]:
    return [
        Plugin(
            "composite",
            CompositeBackend,
            CompositeSettings,
            "several robot backends as one robot (e.g. ur arms + a dynamixel-head), each from its own section",
        )
    ]
