"""Regenerate the Python stubs of the ParticlePose protocol into ``client/stubs``.

    python proto/generate.py            # rewrite client/stubs
    python proto/generate.py --out DIR  # write them elsewhere (the drift test compares the two)

protoc names modules after the .proto's path (``particlepose.v1.pose_estimator_pb2``); the stubs
live inside the client package instead, so the gRPC module's import of the messages is made
relative and the messages' module name is set to where they are imported from.
"""
from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import google.rpc.status_pb2
import grpc_tools
from grpc_tools import protoc

ROOT = Path(__file__).resolve().parent
PROTO = "particlepose/v1/pose_estimator.proto"
STUBS = ROOT.parent / "client" / "stubs"
PACKAGE = "client.stubs"
OUTPUTS = ("pose_estimator_pb2.py", "pose_estimator_pb2.pyi", "pose_estimator_pb2_grpc.py")
# Where google/rpc/status.proto and google/protobuf/*.proto are found.
INCLUDES = (
    Path(google.rpc.status_pb2.__file__).parents[2],
    Path(grpc_tools.__file__).parent / "_proto",
)
REWRITES = {
    "pose_estimator_pb2.py": [
        ("'particlepose.v1.pose_estimator_pb2'", f"'{PACKAGE}.pose_estimator_pb2'"),
    ],
    "pose_estimator_pb2_grpc.py": [
        ("from particlepose.v1 import pose_estimator_pb2", "from . import pose_estimator_pb2"),
    ],
}


def generate(out: Path) -> list[Path]:
    """Write the three stub files into ``out``; returns their paths."""
    out.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as tmp:
        args = [
            "grpc_tools.protoc",
            f"-I{ROOT}",
            *(f"-I{p}" for p in INCLUDES),
            f"--python_out={tmp}",
            f"--pyi_out={tmp}",
            f"--grpc_python_out={tmp}",
            PROTO,
        ]
        if protoc.main(args) != 0:
            raise RuntimeError(f"protoc failed on {ROOT / PROTO}")
        written = []
        for name in OUTPUTS:
            text = (Path(tmp) / Path(PROTO).parent / name).read_text()
            for old, new in REWRITES.get(name, []):
                if old not in text:
                    raise RuntimeError(f"{name}: expected to find {old!r}; has protoc's output changed?")
                text = text.replace(old, new)
            (out / name).write_text(text)
            written.append(out / name)
    return written


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=STUBS, help="output folder (default: client/stubs)")
    args = parser.parse_args(argv)
    for path in generate(args.out):
        print(path)
    return 0


if __name__ == "__main__":
    sys.exit(main())
