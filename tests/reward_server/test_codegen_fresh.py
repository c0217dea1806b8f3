"""The checked-in stubs are exactly what `python -m reward_server.codegen` produces."""

import pathlib

import pytest

pytest.importorskip("grpc_tools")

from reward_server import codegen


def test_stubs_match_a_fresh_generation(tmp_path: pathlib.Path):
    fresh = codegen.generate(tmp_path)
    assert [p.relative_to(tmp_path).as_posix() for p in fresh] == list(
        codegen.GENERATED_FILES
    )
    for rel in codegen.GENERATED_FILES:
        checked_in = (codegen.REPO_ROOT / rel).read_bytes()
        regenerated = (tmp_path / rel).read_bytes()
        assert checked_in == regenerated, (
            f"{rel} is stale: run `python -m reward_server.codegen` and commit the result"
        )


def test_generated_grpc_module_imports_the_package_path():
    text = (codegen.REPO_ROOT / "reward_server/proto/reward_pb2_grpc.py").read_text()
    assert "from reward_server.proto import reward_pb2" in text
