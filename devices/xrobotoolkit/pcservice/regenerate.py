"""Regenerate PXREAService_pb2.py and PXREAService_pb2_grpc.py from PXREAService.proto.

Run from anywhere: ``python devices/xrobotoolkit/pcservice/regenerate.py [--out DIR]`` (needs
``grpcio-tools`` 1.85.1, the version the committed files come from; only this script and its test
use it; at run time the service needs ``grpcio`` and ``protobuf``, the ``pc-service`` extra). The
generated gRPC module imports its message module as a top-level module; it is rewritten to a
relative import so the pair works inside this package. ``--out`` writes elsewhere (the test
compares that with the committed files).
"""

from __future__ import annotations

import argparse
import re
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
PROTO = "PXREAService.proto"
GENERATED = ("PXREAService_pb2.py", "PXREAService_pb2_grpc.py")


def main(argv: list[str] | None = None) -> int:
    import grpc_tools
    from grpc_tools import protoc

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", type=Path, default=HERE, help="folder for the generated modules (default: here)")
    out = p.parse_args(argv).out
    include = Path(grpc_tools.__file__).parent / "_proto"  # google/protobuf/empty.proto
    rc = protoc.main(
        [
            "grpc_tools.protoc",
            f"-I{HERE}",
            f"-I{include}",
            f"--python_out={out}",
            f"--grpc_python_out={out}",
            str(HERE / PROTO),
        ]
    )
    if rc != 0:
        print(f"regenerate: protoc failed ({rc})", file=sys.stderr)
        return 1
    grpc_module = out / GENERATED[1]
    text = grpc_module.read_text()
    fixed, n = re.subn(r"^import PXREAService_pb2 as", "from . import PXREAService_pb2 as", text, flags=re.M)
    if n != 1:
        print("regenerate: the generated import of PXREAService_pb2 was not found", file=sys.stderr)
        return 1
    grpc_module.write_text(fixed)
    print(f"regenerate: wrote {', '.join(str(out / g) for g in GENERATED)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
