"""Regenerate PXREAService_pb2.py and PXREAService_pb2_grpc.py from PXREAService.proto.

Run from anywhere: ``python devices/xrobotoolkit/pcservice/regenerate.py`` (needs ``grpcio-tools``,
which only this script uses; at run time the service needs ``grpcio`` and ``protobuf``, the
``pc-service`` extra). The generated gRPC module imports its message module as a top-level
module; it is rewritten to a relative import so the pair works inside this package.
"""

from __future__ import annotations

import re
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
PROTO = "PXREAService.proto"
GRPC_MODULE = HERE / "PXREAService_pb2_grpc.py"


def main() -> int:
    import grpc_tools
    from grpc_tools import protoc

    include = Path(grpc_tools.__file__).parent / "_proto"  # google/protobuf/empty.proto
    rc = protoc.main(
        [
            "grpc_tools.protoc",
            f"-I{HERE}",
            f"-I{include}",
            f"--python_out={HERE}",
            f"--grpc_python_out={HERE}",
            str(HERE / PROTO),
        ]
    )
    if rc != 0:
        print(f"regenerate: protoc failed ({rc})", file=sys.stderr)
        return 1
    text = GRPC_MODULE.read_text()
    fixed, n = re.subn(r"^import PXREAService_pb2 as", "from . import PXREAService_pb2 as", text, flags=re.M)
    if n != 1:
        print("regenerate: the generated import of PXREAService_pb2 was not found", file=sys.stderr)
        return 1
    GRPC_MODULE.write_text(fixed)
    print(f"regenerate: wrote {HERE / 'PXREAService_pb2.py'} and {GRPC_MODULE}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
