"""Fixtures for the service tests: a SQLite store, the real PostgreSQL and Redis.

PostgreSQL and Redis tests run against the servers at 127.0.0.1 (override with
PREFEVAL_TEST_POSTGRES / PREFEVAL_TEST_REDIS). Outside CI a missing server skips them; in CI
(CI set) it fails them, so they never pass by not running.
"""

from __future__ import annotations

import os
import uuid
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
THESIS = ROOT / "examples" / "thesis"
POSTGRES = os.environ.get("PREFEVAL_TEST_POSTGRES", "postgresql://postgres@127.0.0.1:5432")
REDIS = os.environ.get("PREFEVAL_TEST_REDIS", "redis://127.0.0.1:6379")


def _unavailable(what: str, exc: Exception):
    message = f"{what} is not reachable: {exc}"
    if os.environ.get("CI"):
        pytest.fail(message + " (CI must start it: see .ci/run)")
    pytest.skip(message)


@pytest.fixture(scope="session")
def postgres_admin():
    """An engine on the server's ``postgres`` database, for creating test databases."""
    from sqlalchemy import create_engine, text

    engine = create_engine(
        POSTGRES.replace("postgresql://", "postgresql+psycopg://") + "/postgres", isolation_level="AUTOCOMMIT"
    )
    try:
        with engine.connect() as connection:
            connection.execute(text("SELECT 1"))
    except Exception as exc:
        _unavailable("PostgreSQL", exc)
    yield engine
    engine.dispose()


@pytest.fixture
def postgres_url(postgres_admin):
    """A new, empty PostgreSQL database (dropped afterwards); the URL as users write it."""
    from sqlalchemy import text

    name = f"prefeval_test_{uuid.uuid4().hex[:12]}"
    with postgres_admin.connect() as connection:
        connection.execute(text(f'CREATE DATABASE "{name}"'))
    yield f"{POSTGRES}/{name}"
    from service.db import database

    database.cache_clear()
    with postgres_admin.connect() as connection:
        connection.execute(text(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)'))


@pytest.fixture
def redis_url():
    """A Redis database number of its own for the test, flushed before and after."""
    import redis

    url = f"{REDIS}/12"
    client = redis.Redis.from_url(url, socket_connect_timeout=3)
    try:
        client.ping()
    except Exception as exc:
        _unavailable("Redis", exc)
    client.flushdb()
    yield url
    client.flushdb()
    client.close()


def make_settings(tmp_path: Path, **overrides):
    """Settings for a test: everything under tmp_path unless overridden (environment variable names)."""
    from service.settings import Settings

    environ = {
        "PREFEVAL_DATABASE_URL": f"sqlite:///{tmp_path / 'prefeval.db'}",
        "MLFLOW_TRACKING_URI": f"sqlite:///{tmp_path / 'mlflow.db'}",
        "PREFEVAL_QUEUE": f"test-{uuid.uuid4().hex[:8]}",
    }
    environ.update({k: str(v) for k, v in overrides.items()})
    return Settings.from_env(environ, cwd=tmp_path), environ


@pytest.fixture(params=["sqlite", "postgresql"])
def empty_settings(request, tmp_path):
    """Settings on an empty database (no schema yet), SQLite and the real PostgreSQL."""
    overrides = {}
    if request.param == "postgresql":
        overrides["PREFEVAL_DATABASE_URL"] = request.getfixturevalue("postgres_url")
    return make_settings(tmp_path, **overrides)[0]


@pytest.fixture
def store(empty_settings):
    """(settings, Database) at head, on SQLite and on the real PostgreSQL."""
    from service.db import Database, upgrade

    settings = empty_settings
    upgrade(settings)
    db = Database(settings)
    yield settings, db
    db.dispose()


@pytest.fixture
def pipeline(tmp_path, postgres_url, redis_url):
    """``pipeline(**environment)``: a tests.pipeline.Pipeline on the test's database and Redis
    db, its database at head; its workers are stopped afterwards."""
    from tests.pipeline import Pipeline

    made = []

    def make(**overrides) -> Pipeline:
        p = Pipeline(tmp_path, postgres_url, redis_url, **overrides)
        p.cli("db", "upgrade")
        made.append(p)
        return p

    yield make
    for p in made:
        p.stop()
