"""xrtk: teleoperate robots from XR headsets and record demonstrations.

The core package holds the data model, the plugin interfaces and registry, pipeline loading,
the control loop and the CLI. Concrete devices, control modes and robots are plugins.
"""

from __future__ import annotations

__version__ = "0.1.0"

from xrtk.errors import ConfigError, DeviceError, PluginError, XrtkError  # noqa: E402

__all__ = ["__version__", "XrtkError", "ConfigError", "PluginError", "DeviceError"]

from xrtk.hookspecs import Benchmark, Command, Plugin, hookimpl  # noqa: E402

__all__ += ["hookimpl", "Plugin", "Command", "Benchmark"]
