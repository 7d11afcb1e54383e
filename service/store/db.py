"""Engines, sessions and migrations.

``Database.transaction()`` is the one way to write: everything in it commits together or
not at all, so a failed submit leaves nothing half-written. A database that cannot be
reached becomes ``StoreUnavailable``, one clear line, not a driver traceback.
"""

from __future__ import annotations

import contextlib
import sqlite3
from collections.abc import Iterator
from functools import lru_cache
from pathlib import Path

import psycopg
from alembic import command
from alembic.autogenerate import compare_metadata
from alembic.config import Config
from alembic.runtime.migration import MigrationContext
from alembic.script import ScriptDirectory
from alembic.script.revision import RevisionError
from alembic.util import CommandError
from sqlalchemy import create_engine, event, inspect
from sqlalchemy.engine import Connection, Engine
from sqlalchemy.exc import DBAPIError, DisconnectionError, InterfaceError, OperationalError
from sqlalchemy.orm import Session, sessionmaker

from service.errors import SchemaNotReady, StoreUnavailable
from service.settings import Settings, hide_passwords
from service.store.models import Base

# Package data (pyproject.toml), so that a non-editable install has them too.
MIGRATIONS = Path(__file__).resolve().parent / "migrations"


def _sqlite_pragmas(dbapi_connection, _record) -> None:
    cursor = dbapi_connection.cursor()
    cursor.execute("PRAGMA foreign_keys=ON")  # SQLite ignores foreign keys unless asked
    cursor.execute("PRAGMA busy_timeout=30000")  # wait for a writer instead of failing at once
    cursor.close()


POOL_SIZE = 10
"""PostgreSQL connections a process keeps open; 5 more may be opened at a peak."""


def make_engine(url: str) -> Engine:
    if url.startswith("sqlite"):
        engine = create_engine(url, connect_args={"timeout": 30})
        event.listen(engine, "connect", _sqlite_pragmas)
        return engine
    # Connections beyond pool_size are closed when given back, and opening one starts a server
    # process: keep one for each request the API serves at once (8 clients posting together
    # in bench/api_load.py) rather than opening and closing them under load.
    return create_engine(
        url, pool_pre_ping=True, pool_size=POOL_SIZE, max_overflow=5, connect_args={"connect_timeout": 10}
    )


class Database:
    """One engine and its session factory."""

    root: Database
    """The database that owns the engine: itself, or the one a ``one_connection`` block came from."""

    def __init__(self, settings: Settings):
        self.settings, self.root = settings, self
        self.engine = make_engine(settings.sqlalchemy_url)
        self.sessions = sessionmaker(self.engine, expire_on_commit=False)

    @property
    def dialect(self) -> str:
        return self.engine.dialect.name

    @contextlib.contextmanager
    def transaction(self) -> Iterator[Session]:
        """A session whose work commits on leaving the block, or is rolled back whole."""
        with _unavailable_as_error(self.settings), self.sessions.begin() as session:
            yield session

    @contextlib.contextmanager
    def reading(self) -> Iterator[Session]:
        with _unavailable_as_error(self.settings), self.sessions() as session:
            yield session

    @contextlib.contextmanager
    def connection(self) -> Iterator[Connection]:
        """A Core connection in a transaction, committed on leaving the block (or rolled back
        whole): for the hot paths (a submit's token and marks), without an ORM session."""
        with _unavailable_as_error(self.settings), self.engine.begin() as connection:
            yield connection

    @contextlib.contextmanager
    def one_connection(self) -> Iterator[Database]:
        """This database on one pooled connection for a block: each ``transaction``, ``reading``
        and ``connection`` inside is still a transaction of its own, in turn, on that connection.
        A submit (its batch, then its publish marks) then checks a connection out, and pings
        it, once instead of once per transaction."""
        with _unavailable_as_error(self.settings), self.engine.connect() as connection:
            yield _OnOneConnection(self, connection)

    def check_schema(self) -> None:
        """Refuse to work on a database that ``prefeval db upgrade`` has not brought to head;
        a SQLite file that does not exist is refused before connecting, which would create it."""
        upgrade_hint = "run 'prefeval db upgrade'"
        path = self.engine.url.database if self.dialect == "sqlite" else None
        if path and path != ":memory:" and not path.startswith("file:") and not Path(path).exists():
            raise SchemaNotReady(
                f"the database {self.settings.describe_database()} does not exist; {upgrade_hint}",
                hint=f"its file does not exist; {upgrade_hint} to create it",
            )
        with _unavailable_as_error(self.settings):
            head = migration_head()
            with self.engine.connect() as connection:
                tables = inspect(connection).get_table_names()
                current = None
                if "alembic_version" in tables:
                    current = connection.exec_driver_sql("SELECT version_num FROM alembic_version").scalar()
        if current != head:
            state = "is empty" if current is None else f"is at revision {current}, not {head}"
            raise SchemaNotReady(
                f"the database {self.settings.describe_database()} {state}; {upgrade_hint}",
                hint=f"it {'is empty' if current is None else 'is at another revision'}; {upgrade_hint}",
            )

    def dispose(self) -> None:
        self.engine.dispose()


class _OnOneConnection(Database):
    """A ``Database`` whose blocks run on one connection, checked out by ``Database.one_connection``."""

    def __init__(self, root: Database, connection: Connection):  # no engine of its own
        self.settings, self.engine, self.sessions, self.root = root.settings, root.engine, root.sessions, root
        self._connection = connection

    @contextlib.contextmanager
    def transaction(self) -> Iterator[Session]:
        with _unavailable_as_error(self.settings), self.sessions(bind=self._connection) as session, session.begin():
            yield session

    @contextlib.contextmanager
    def reading(self) -> Iterator[Session]:
        with _unavailable_as_error(self.settings), self.sessions(bind=self._connection) as session:
            yield session

    @contextlib.contextmanager
    def connection(self) -> Iterator[Connection]:
        with _unavailable_as_error(self.settings), self._connection.begin():
            yield self._connection

    @contextlib.contextmanager
    def one_connection(self) -> Iterator[Database]:
        yield self

    def dispose(self) -> None:  # the engine is the root's
        pass


@lru_cache(maxsize=8)
def database(settings: Settings) -> Database:
    """The process's Database for these settings (engines are pooled; make one per URL)."""
    return Database(settings)


@contextlib.contextmanager
def _unavailable_as_error(settings: Settings) -> Iterator[None]:
    try:
        yield
    except (OperationalError, InterfaceError, DisconnectionError) as exc:
        if not connection_lost(exc):
            raise
        orig = getattr(exc, "orig", None)
        reason = str(orig or exc).strip().splitlines()[0] if str(orig or exc).strip() else type(exc).__name__
        raise StoreUnavailable(
            f"cannot reach the database {settings.describe_database()}: {hide_passwords(reason)}"
        ) from None


# SQLSTATEs of a server that is going away or refuses connections (classes 08 and 57P, and
# too many connections); other OperationalErrors (a deadlock, a cancelled query) are not.
_LOST_SQLSTATES = ("08", "57P01", "57P02", "57P03", "53300")
# SQLite result codes of a database file that cannot be opened or read, or that stays locked.
_SQLITE_UNAVAILABLE = {
    "SQLITE_CANTOPEN",
    "SQLITE_IOERR",
    "SQLITE_BUSY",
    "SQLITE_LOCKED",
    "SQLITE_NOTADB",
    "SQLITE_FULL",
}


def connection_lost(exc: BaseException) -> bool:
    """Whether a database error means the store is unreachable (not a bad statement), by type.

    SQLAlchemy's ``DisconnectionError`` and ``connection_invalidated``; psycopg's
    ``OperationalError`` without a SQLSTATE (refused, closed, timed out: the client's own) or
    with a connection SQLSTATE, and its ``InterfaceError`` (a closed connection); sqlite3's
    errors whose result code says the file cannot be used.
    """
    if isinstance(exc, DisconnectionError):
        return True
    if isinstance(exc, DBAPIError) and exc.connection_invalidated:
        return True
    orig = getattr(exc, "orig", None)
    if isinstance(orig, psycopg.InterfaceError):
        return True
    if isinstance(orig, psycopg.OperationalError):
        state = orig.sqlstate
        return state is None or state.startswith(_LOST_SQLSTATES)
    if isinstance(orig, sqlite3.OperationalError):
        return getattr(orig, "sqlite_errorname", None) in _SQLITE_UNAVAILABLE
    return False


def alembic_config(settings: Settings):
    config = Config()
    config.set_main_option("script_location", str(MIGRATIONS))
    # ConfigParser interpolation would read a % in a password as a reference.
    config.set_main_option("sqlalchemy.url", settings.sqlalchemy_url.replace("%", "%%"))
    return config


def upgrade(settings: Settings, revision: str = "head") -> tuple[str | None, str | None]:
    """Bring the database to ``revision``; returns (revision before, revision after), None for
    an empty database."""
    db = Database(settings)
    try:
        with _unavailable_as_error(settings):
            with db.engine.connect() as connection:
                before = MigrationContext.configure(connection).get_current_revision()
            command.upgrade(alembic_config(settings), revision)
            with db.engine.connect() as connection:
                after = MigrationContext.configure(connection).get_current_revision()
    finally:
        db.dispose()
    return before, after


def migration_head() -> str | None:
    """The newest revision in service/store/migrations/ (None only were there no revisions at all)."""
    return _migrations().get_current_head()


def _migrations() -> ScriptDirectory:
    config = Config()
    config.set_main_option("script_location", str(MIGRATIONS))
    return ScriptDirectory.from_config(config)


def known_revision(revision: str) -> bool:
    """Whether ``revision`` is one of service/store/migrations/ (an export's, say)."""
    try:
        script = _migrations().get_revision(revision)
    except (CommandError, RevisionError):
        return False
    return script is not None and script.revision == revision  # not a prefix, nor "head"


def schema_differences(settings: Settings) -> list:
    """What Alembic's autogenerate would change to make the database match the models ([] when none)."""
    engine = make_engine(settings.sqlalchemy_url)
    try:
        with engine.connect() as connection:
            context = MigrationContext.configure(connection, opts={"compare_type": True})
            return compare_metadata(context, Base.metadata)
    finally:
        engine.dispose()
