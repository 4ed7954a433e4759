"""Regenerate the gRPC Python code in ``protos/grpc_gen`` from ``protos/wmvae/v1/planner.proto``.

    python protos/generate.py            # rewrite protos/grpc_gen/planner_pb2*.py(i)
    python protos/generate.py --out DIR  # write them to DIR instead (the drift test does this)

Needs grpcio-tools (the ``test`` extra). protoc names the generated module after the proto's
path (``wmvae/v1/planner_pb2``) and the service stub imports it as ``from wmvae.v1 import
planner_pb2``, which would collide with the ``wmvae`` package; the files are therefore moved
flat into the output folder and that import is rewritten to a relative one. The descriptor
keeps its proper name, ``wmvae/v1/planner.proto``, for server reflection.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

PROTO_ROOT = Path(__file__).resolve().parent
PROTO = Path("wmvae/v1/planner.proto")
DEFAULT_OUT = PROTO_ROOT / "grpc_gen"
GENERATED = ("planner_pb2.py", "planner_pb2.pyi", "planner_pb2_grpc.py")


def generate(out_dir: Path) -> list[Path]:
    """Run protoc on the service definition and write the fixed-up files into ``out_dir``."""
    from grpc_tools import protoc  # imported here: only this script needs grpcio-tools

    include = Path(protoc.__file__).resolve().parent / "_proto"
    out_dir.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as tmp:
        args = [
            "grpc_tools.protoc",
            f"-I{PROTO_ROOT}",
            f"-I{include}",
            f"--python_out={tmp}",
            f"--pyi_out={tmp}",
            f"--grpc_python_out={tmp}",
            str(PROTO),
        ]
        if protoc.main(args) != 0:
            raise RuntimeError(f"protoc failed on {PROTO}")
        written = []
        for name in GENERATED:
            text = (Path(tmp) / PROTO.parent / name).read_text()
            text = text.replace("from wmvae.v1 import planner_pb2 as", "from . import planner_pb2 as")
            target = out_dir / name
            target.write_text(text)
            written.append(target)
    return written


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT, help="output folder (default: protos/grpc_gen)")
    args = parser.parse_args(argv)
    for path in generate(args.out):
        print(path)
    return 0


if __name__ == "__main__":
    sys.exit(main())
