"""Fixtures of the fault tests: one MLflow server for the session, servers a test owns, the pipeline.

Every test runs the real thing: PostgreSQL (a database of its own), Redis (the shared one's
db 12, or a ``redis-server`` of the test's own when the test restarts it), an ``mlflow
server`` process as the tracking server, and ``prefeval worker`` processes.
"""

from __future__ import annotations

from urllib.parse import urlsplit

import pytest

from tests.pipeline import Pipeline
from tests.reliability.servers import MlflowServer, RedisServer, TcpProxy
from tests.samples import POSTGRES


@pytest.fixture(scope="session")
def mlflow_server(tmp_path_factory):
    """A tracking server shared by the tests that do not break it (each uses its own experiment)."""
    server = MlflowServer(tmp_path_factory.mktemp("mlflow-shared")).start()
    yield server
    server.kill()


@pytest.fixture
def pipeline(request, tmp_path, migrated_postgres_url):
    """``pipeline(**environment)``: a Pipeline on the test's database (at head), tracking to an MLflow server.

    Unless the test names its own, the broker is the shared Redis (db 12) and the tracking
    server the session's.
    """
    made = []

    def make(**overrides) -> Pipeline:
        broker = overrides.pop("PREFEVAL_BROKER_URL", None) or request.getfixturevalue("redis_url")
        if "MLFLOW_TRACKING_URI" not in overrides:
            overrides["MLFLOW_TRACKING_URI"] = request.getfixturevalue("mlflow_server").url
        p = Pipeline(tmp_path, migrated_postgres_url, broker, **overrides)
        made.append(p)
        return p

    yield make
    for p in made:
        p.stop()


@pytest.fixture
def own_redis(tmp_path):
    """A redis-server of this test's own, on a free port, without persistence."""
    folder = tmp_path / "redis"
    folder.mkdir()
    server = RedisServer(folder).start()
    yield server
    server.kill()


@pytest.fixture
def postgres_proxy():
    """A TCP proxy in front of the test PostgreSQL, started; ``proxy.url(database_url)`` goes through it."""
    target = urlsplit(POSTGRES)
    proxy = TcpProxy((target.hostname or "127.0.0.1", target.port or 5432)).start()
    yield proxy
    proxy.stop()
