"""The client side of reward_server never imports JAX (the trainer shares its GPU)."""

import json
import pathlib
import subprocess
import sys

CLIENT_MODULES = [
    "reward_server",
    "reward_server.proto.reward_pb2",
    "reward_server.proto.reward_pb2_grpc",
    "reward_server.convert",
    "reward_server.config",
    "reward_server.client",
    "reward_server.trl_reward",
    "reward_server.csvio",
    "reward_server.__main__",
]
_HEAVY = ("jax", "jaxlib", "jaxsim", "torch")


def _imports(modules: list[str]) -> dict[str, list[str]]:
    """In a fresh interpreter, import each module in turn; heavy modules seen after each."""
    code = f"""
import importlib, json, sys
seen = {{}}
for name in {modules!r}:
    importlib.import_module(name)
    seen[name] = sorted(m for m in sys.modules if m.split('.')[0] in {_HEAVY!r})
print(json.dumps(seen))
"""
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True
    )
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_client_side_does_not_import_jax():
    seen = _imports(CLIENT_MODULES)
    assert seen == {name: [] for name in CLIENT_MODULES}


def test_detector_sees_jaxsim_on_the_server_side():
    # The check above means something only if importing the server side is detected.
    seen = _imports(["reward_server.client", "reward_server.service"])
    assert seen["reward_server.client"] == []
    assert (
        "jaxsim" in seen["reward_server.service"]
        and "jax" in seen["reward_server.service"]
    )


def test_package_init_is_empty():
    import reward_server

    assert pathlib.Path(reward_server.__file__).read_text().strip() == ""
