"""Fixtures of the service tests: a real Redis (our own embedded redis-server, or NFICP_TEST_REDIS_URL
with a unique key prefix), the real app, real worker and API subprocesses.

Nothing here mocks the broker. Each test gets its own key prefix, queue and data dir.
"""

from __future__ import annotations

import os

import pytest

from svc_helpers import Env

# --- fixtures ----------------------------------------------------------------------------------------------
@pytest.fixture(scope="session")
def redis_url(tmp_path_factory):
    url = os.environ.get("NFICP_TEST_REDIS_URL")
    if url:
        yield url
        return
    from jobstore.embedded import EmbeddedRedis

    server = EmbeddedRedis(tmp_path_factory.mktemp("redis"), persist=False).start()
    yield server.url
    server.stop()


@pytest.fixture
def env(redis_url, tmp_path_factory):
    e = Env(redis_url, tmp_path_factory.mktemp("svc"))
    yield e
    e.close()


@pytest.fixture
def make_client(env):
    """TestClient over the real app, wired to the real Redis of ``env``."""
    from fastapi.testclient import TestClient

    from service.main import create_app

    clients = []

    def make(**settings_overrides):
        c = TestClient(create_app(env.settings(**settings_overrides)))
        clients.append(c)
        return c

    yield make
    for c in clients:
        c.close()


@pytest.fixture
def client(make_client):
    return make_client()
