"""Fixtures for the service tests: a SQLite store, the real PostgreSQL and Redis.

PostgreSQL and Redis tests run against the servers at 127.0.0.1 (override with
PREFEVAL_TEST_POSTGRES / PREFEVAL_TEST_REDIS). Outside CI a missing server skips them; in CI
(CI set) it fails them, so they never pass by not running.
"""

from __future__ import annotations

import os
import shutil
import uuid
from pathlib import Path

import pytest

from tests.samples import POSTGRES, REDIS, STUDY_FILE, THESIS, invoke, make_settings, mlflow_store

TIERS = {"prefeval": "unit", "cli": "unit", "service": "service", "e2e": "e2e", "browser": "browser",
         "reliability": "reliability"}
"""Each test folder's tier (a marker): ``make test-fast`` runs ``-m "unit or service"``."""


SLOWEST_FIRST = ("reliability", "e2e", "browser", "service", "cli", "prefeval")
"""The order the folders run in: those whose tests wait longest on servers and workers first,
and before them any file with a test marked ``slow``, so that under pytest-xdist (``make
test``: three processes, a file each at a time) no long file is left running alone at the end."""


def _folder(item) -> str:
    return Path(item.path).relative_to(Path(__file__).parent).parts[0]


def pytest_collection_modifyitems(items):
    for item in items:
        item.add_marker(TIERS[_folder(item)])
    slow_files = {item.path for item in items if item.get_closest_marker("slow")}
    # Stable, and by file: each file's tests stay together and in their order.
    items.sort(key=lambda item: (item.path not in slow_files, SLOWEST_FIRST.index(_folder(item))))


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
    _drop_postgres(postgres_admin, name)


def _redis_database() -> int:
    """Database 12 for a plain run; under pytest-xdist, 12 + the worker's number, so that
    parallel workers never flush each other's queues."""
    worker = int(os.environ.get("PYTEST_XDIST_WORKER", "gw0").removeprefix("gw"))
    if 12 + worker > 15:  # Redis has databases 0-15 by default
        pytest.fail(f"the tests' Redis databases are 12-15: at most 4 pytest-xdist processes, not {worker + 1}")
    return 12 + worker


@pytest.fixture
def redis_url():
    """A Redis database number of its own for the test, flushed before and after."""
    import redis

    url = f"{REDIS}/{_redis_database()}"
    client = redis.Redis.from_url(url, socket_connect_timeout=3)
    try:
        client.ping()
    except Exception as exc:
        _unavailable("Redis", exc)
    client.flushdb()
    yield url
    client.flushdb()
    client.close()


@pytest.fixture(params=["sqlite", "postgresql"])
def empty_settings(request, tmp_path):
    """Settings on an empty database (no schema yet), SQLite and the real PostgreSQL."""
    overrides = {}
    if request.param == "postgresql":
        overrides["PREFEVAL_DATABASE_URL"] = request.getfixturevalue("postgres_url")
    return make_settings(tmp_path, **overrides)[0]


class Templates:
    """Databases made once per session and copied for each test that needs one: a migrated
    database (head), and one holding the thesis study too (solved). Migrating takes about a
    second and solving the study a few; a copy (a file copy, ``CREATE DATABASE … TEMPLATE``)
    takes a fraction of that."""

    def __init__(self, folder: Path, admin_engine=None):
        self.folder, self.admin = folder, admin_engine
        self._sqlite: dict[bool, Path] = {}
        self._postgres: dict[bool, str] = {}

    def sqlite(self, path: Path, *, with_study: bool = False) -> str:
        shutil.copyfile(self._sqlite_template(with_study), path)
        return f"sqlite:///{path}"

    def _sqlite_template(self, with_study: bool) -> Path:
        if with_study not in self._sqlite:
            template = self.folder / f"prefeval-{'study' if with_study else 'head'}.db"
            url = f"sqlite:///{template}"
            if with_study:
                shutil.copyfile(self._sqlite_template(False), template)
                _create_thesis_study(url)
            else:
                from service.settings import Settings
                from service.store.db import upgrade

                upgrade(Settings.from_env({"PREFEVAL_DATABASE_URL": url}, cwd=self.folder))
            self._sqlite[with_study] = template
        return self._sqlite[with_study]

    def postgres(self, name: str, *, with_study: bool = False) -> str:
        from sqlalchemy import text

        with self.admin.connect() as connection:
            connection.execute(text(f'CREATE DATABASE "{name}" TEMPLATE "{self._postgres_template(with_study)}"'))
        return f"{POSTGRES}/{name}"

    def _postgres_template(self, with_study: bool) -> str:
        from sqlalchemy import text

        if with_study not in self._postgres:
            template = f"prefeval_template_{'study' if with_study else 'head'}_{uuid.uuid4().hex[:8]}"
            create = f'CREATE DATABASE "{template}"'
            if with_study:
                create += f' TEMPLATE "{self._postgres_template(False)}"'
            with self.admin.connect() as connection:
                connection.execute(text(create))
            url = f"{POSTGRES}/{template}"
            if with_study:
                _create_thesis_study(url)
            else:
                from service.settings import Settings
                from service.store.db import upgrade

                upgrade(Settings.from_env({"PREFEVAL_DATABASE_URL": url}, cwd=self.folder))
            self._postgres[with_study] = template
        return self._postgres[with_study]

    def drop(self) -> None:
        from sqlalchemy import text

        for template in self._postgres.values():
            with self.admin.connect() as connection:
                connection.execute(text(f'DROP DATABASE IF EXISTS "{template}" WITH (FORCE)'))


def _create_thesis_study(url: str) -> None:
    from service.settings import Settings
    from service.store.db import Database
    from service.studies import create_study, load_study_file

    db = Database(Settings.from_env({"PREFEVAL_DATABASE_URL": url}, cwd=THESIS))
    try:
        _created, is_new = create_study(db, load_study_file(STUDY_FILE))
        assert is_new
    finally:
        db.dispose()  # a PostgreSQL template must have no connection when it is copied


@pytest.fixture(scope="session")
def templates(tmp_path_factory):
    """The session's ``Templates``; PostgreSQL's are made on first use (and dropped at the end)."""
    made = Templates(tmp_path_factory.mktemp("templates"))
    yield made
    if made.admin is not None:
        made.drop()


def _database_url(backend: str, request, templates: Templates, tmp_path: Path, *, with_study: bool) -> str:
    """A database of the test's own, copied from a template, on ``backend``."""
    if backend == "sqlite":
        return templates.sqlite(tmp_path / "prefeval.db", with_study=with_study)
    templates.admin = request.getfixturevalue("postgres_admin")
    name = f"prefeval_test_{uuid.uuid4().hex[:12]}"
    url = templates.postgres(name, with_study=with_study)
    request.addfinalizer(lambda: _drop_postgres(templates.admin, name))
    return url


def _drop_postgres(admin, name: str) -> None:
    from sqlalchemy import text

    from service.store.db import database

    database.cache_clear()
    with admin.connect() as connection:
        connection.execute(text(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)'))


@pytest.fixture
def migrated_postgres_url(request, templates, postgres_admin, tmp_path):
    """A PostgreSQL database of the test's own at head (dropped afterwards)."""
    return _database_url("postgresql", request, templates, tmp_path, with_study=False)


@pytest.fixture(params=["sqlite", "postgresql"])
def store(request, templates, tmp_path):
    """(settings, Database) at head, on SQLite and on the real PostgreSQL."""
    from service.store.db import Database

    url = _database_url(request.param, request, templates, tmp_path, with_study=False)
    settings = make_settings(tmp_path, PREFEVAL_DATABASE_URL=url)[0]
    db = Database(settings)
    yield settings, db
    db.dispose()


@pytest.fixture(params=["sqlite", "postgresql"])
def study(request, templates, tmp_path):
    """(settings, Database, name): a store holding the thesis study, on SQLite and PostgreSQL."""
    from service.store.db import Database

    url = _database_url(request.param, request, templates, tmp_path, with_study=True)
    settings = make_settings(tmp_path, PREFEVAL_DATABASE_URL=url)[0]
    db = Database(settings)
    yield settings, db, "thesis-sample"
    db.dispose()


@pytest.fixture
def pipeline(request, tmp_path, redis_url):
    """``pipeline(**environment)``: a tests.pipeline.Pipeline on the test's database (a copy at
    head) and Redis db; its workers are stopped afterwards. ``pipeline(upgrade_by_cli=True)``
    starts from an empty database and runs ``prefeval db upgrade`` as a user does."""
    from tests.pipeline import Pipeline

    made = []

    def make(upgrade_by_cli: bool = False, **overrides) -> Pipeline:
        url = request.getfixturevalue("postgres_url" if upgrade_by_cli else "migrated_postgres_url")
        p = Pipeline(tmp_path, url, redis_url, **overrides)
        made.append(p)
        if upgrade_by_cli:
            p.cli("db", "upgrade")
        return p

    yield make
    for p in made:
        p.stop()


@pytest.fixture
def thesis_study(tmp_path, monkeypatch, templates):
    """``thesis_study(**variables)``: the thesis study in tmp_path in the embedded mode (SQLite
    holding the study, a local MLflow store, none of the caller's PREFEVAL_ variables;
    ``variables`` set more); returns the environment the CLI then runs with. Creating the
    study through the CLI is tested where that is what a test checks (tests/cli)."""
    for key in list(os.environ):
        if key.startswith("PREFEVAL_"):
            monkeypatch.delenv(key)

    def create(**variables: str) -> dict[str, str]:
        environ = {
            "PREFEVAL_DATABASE_URL": templates.sqlite(tmp_path / "p.db", with_study=True),
            "MLFLOW_TRACKING_URI": mlflow_store(tmp_path / "m.db"),
            **variables,
        }
        assert invoke(environ, "study", "show", "thesis-sample").exit_code == 0
        return environ

    return create
