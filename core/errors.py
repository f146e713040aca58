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


class MissingDependencyError(DeviceError):
    """An optional SDK is not installed; the message names the pip extra that installs it."""

    def __init__(self, module: str, extra: str | None, what: str = ""):
        hint = f'pip install "xrtk[{extra}]"' if extra else f"pip install {module}"
        what = f"{what} needs" if what else "this needs"
        super().__init__(f"{what} the Python module '{module}', which is not installed: {hint}")
        self.module = module
        self.extra = extra
