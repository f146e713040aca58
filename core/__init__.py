"""xrtk: teleoperate robots from XR headsets and record demonstrations.

The core package holds the data model, the plugin interfaces and registry, pipeline loading,
the control loop and the CLI. Concrete devices, control modes and robots are plugins.
"""

from __future__ import annotations

__version__ = "0.1.0"

from xrtk.errors import ConfigError, DeviceError, PluginError, XrtkError

__all__ = ["ConfigError", "DeviceError", "PluginError", "XrtkError", "__version__"]

from xrtk.hookspecs import Benchmark, Command, Plugin, hookimpl

__all__ += ["Benchmark", "Command", "Plugin", "hookimpl"]
