"""One reward server for the whole reward_server test package (port 0, loopback)."""

import pytest

from reward_server.client import RewardClient
from reward_server.config import ServerConfig
from reward_server.server import create_server

from ._cases import SHORT


@pytest.fixture(scope="package")
def short_cfg() -> ServerConfig:
    return ServerConfig(**SHORT)


@pytest.fixture(scope="package")
def eval_config(short_cfg):
    from reward_server.service import eval_config

    return eval_config(short_cfg)


@pytest.fixture(scope="package")
def server(short_cfg):
    srv, port = create_server("127.0.0.1:0", short_cfg)
    assert port > 0
    srv.start()
    assert srv.wait_until_serving(timeout=900)
    yield srv
    srv.stop(0).wait(10)


@pytest.fixture(scope="package")
def client(server):
    with RewardClient(server.address, timeout=120.0) as c:
        yield c
