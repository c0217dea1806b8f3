"""Regenerate the checked-in gRPC stubs: ``python -m reward_server.codegen``.

The only way the files under ``reward_server/proto/`` are produced. It runs the
protoc bundled with grpcio-tools once, with ``protos/`` as the include root, so the
path of the .proto under ``protos/`` is the Python import path of its output and the
generated ``reward_pb2_grpc.py`` imports ``from reward_server.proto import reward_pb2``.
"""

from __future__ import annotations

import argparse
import pathlib
import sys

REPO_ROOT = pathlib.Path(__file__).resolve().parents[1]
PROTO_ROOT = REPO_ROOT / "protos"
PROTO_FILES = ("reward_server/proto/reward.proto",)
GENERATED_FILES = (
    "reward_server/proto/reward_pb2.py",
    "reward_server/proto/reward_pb2.pyi",
    "reward_server/proto/reward_pb2_grpc.py",
)


def generate(out_dir: pathlib.Path = REPO_ROOT) -> list[pathlib.Path]:
    """Write the stubs under ``out_dir`` and return their paths.

    Raises:
      RuntimeError: protoc failed.
    """
    from grpc_tools import protoc  # dev-only dependency

    out_dir = pathlib.Path(out_dir)
    (out_dir / "reward_server" / "proto").mkdir(parents=True, exist_ok=True)
    # protoc resolves imports against -I paths; the well-known types ship with grpc_tools.
    well_known = pathlib.Path(protoc.__file__).parent / "_proto"
    args = [
        "grpc_tools.protoc",
        f"-I{PROTO_ROOT}",
        f"-I{well_known}",
        f"--python_out={out_dir}",
        f"--pyi_out={out_dir}",
        f"--grpc_python_out={out_dir}",
        *(str(PROTO_ROOT / p) for p in PROTO_FILES),
    ]
    rc = protoc.main(args)
    if rc != 0:
        raise RuntimeError(f"protoc failed with exit code {rc}: {' '.join(args)}")
    return [out_dir / f for f in GENERATED_FILES]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m reward_server.codegen",
        description="Regenerate reward_server/proto/*.py(i) from protos/reward_server/proto/reward.proto.",
    )
    parser.add_argument(
        "--out",
        type=pathlib.Path,
        default=REPO_ROOT,
        help="root folder to write into (default: the repository root, i.e. in place)",
    )
    args = parser.parse_args(argv)
    for path in generate(args.out):
        print(path)
    return 0


if __name__ == "__main__":
    sys.exit(main())
