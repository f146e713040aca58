"""One exception tree for everything xrtk reports to a user."""

from __future__ import annotations


class XrtkError(Exception):
    """Base of every error xrtk raises on purpose; the CLI prints it as one line."""


class ConfigError(XrtkError):
    """A pipeline or settings problem, found before any device connects.

    ``issues`` holds every problem found (``file:line:col path: message`` strings).
    """

    def __init__(self, issues: list[str] | str):
        self.issues = [issues] if isinstance(issues, str) else list(issues)
        super().__init__("\n".join(self.issues))


class PluginError(XrtkError):
    """A plugin could not be found, loaded or is ambiguous."""


class DeviceError(XrtkError):
    """A device (headset, robot, camera, disk) failed or is missing."""


def install_hint(extra: str | None, distribution: str = "xrtk", distributions: tuple[str, ...] = ()) -> str:
    """What to type to install missing modules: the plugin's pip extra of its own distribution
    (``pip install "xrtk[ur]"``), else the distributions it names (``pip install pyserial``).

    A module name is not a distribution name (module ``serial`` comes from ``pyserial``), so with
    neither, the hint says so instead of guessing.
    """
    if extra:
        return f'pip install "{distribution}[{extra}]"'
    if distributions:
        return "pip install " + " ".join(
            f'"{d}"' if any(c in d for c in "<>=!~[; ") else d for d in distributions
        )
    return f"no pip distribution is named for it (see the documentation of {distribution})"


class MissingDependencyError(DeviceError):
    """An optional SDK is not installed; the message names what to install (see :func:`install_hint`)."""

    def __init__(
        self,
        module: str,
        extra: str | None,
        what: str = "",
        distribution: str = "xrtk",
        distributions: tuple[str, ...] = (),
    ):
        hint = install_hint(extra, distribution, distributions)
        what = f"{what} needs" if what else "this needs"
        super().__init__(f"{what} the Python module '{module}', which is not installed: {hint}")
        self.module = module
        self.extra = extra
