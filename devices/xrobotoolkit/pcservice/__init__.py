"""``xrtk pc-service``: xrtk as the XRoboToolkit PC service for the official SDK (and its C clients).

:mod:`.service` is the gRPC side (``PXREAService.EAService``, from ``PXREAService.proto``; the
generated ``PXREAService_pb2*.py`` are committed, rebuilt by ``regenerate.py``), :mod:`.commands`
the ``xrtk pc-service`` command. The headset side is :mod:`xrtk.devices.xrobotoolkit.server`; the
``pico`` / ``quest`` sources run the same service with ``sdk_service: true``. Importing this
package needs nothing beyond xrtk; :mod:`.service` needs ``grpcio`` and ``protobuf`` (the
``pc-service`` extra).
"""

from __future__ import annotations

#: the pip extra that installs what :mod:`.service` imports
EXTRA = "pc-service"
#: where SDK clients connect unless their PXREASetting.ini says otherwise
DEFAULT_BIND = "127.0.0.1:60061"


def load_service():
    """The :mod:`.service` module, or MissingDependencyError naming the extra to install."""
    try:
        from xrtk.devices.xrobotoolkit.pcservice import service
    except ImportError as exc:
        from xrtk.errors import MissingDependencyError

        module = (exc.name or "grpc").split(".")[0]
        if module not in ("grpc", "google"):
            raise
        raise MissingDependencyError(module, EXTRA, "the XRoboToolkit SDK service") from None
    except Exception as exc:  # noqa: BLE001 - the generated code's version checks (RuntimeError, VersionError)
        from xrtk.errors import DeviceError

        raise DeviceError(
            f"the XRoboToolkit SDK service cannot load its gRPC code ({exc}); "
            f"pip install 'xrtk[{EXTRA}]' installs the versions it needs"
        ) from None
    return service
