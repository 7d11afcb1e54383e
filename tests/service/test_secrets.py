"""Secrets never printed: URL passwords with any character SQLAlchemy and Redis accept, and the
admin token; and no caller told where a server that is down lives."""

from __future__ import annotations

import json
import logging
import socket
import sys
import time
from urllib.parse import quote

import pytest
from fastapi.testclient import TestClient
from redis.connection import parse_url as parse_redis_url
from sqlalchemy.engine import URL, make_url

from service.api import create_app
from service.dispatch import publish
from service.errors import BrokerUnavailable
from service.queue import check_broker
from service.settings import MaskSecrets, Settings, hide_passwords
from tests.samples import ADMIN, bearer, invoke, make_settings, study_document, thesis_sets

HOSTILE = [
    "s3cret",
    "pa/ss",
    "p@ss",
    "a:b:c",
    "pa#ss",
    "pa?ss=1&x",
    "%2F%40",
    "50%off",
    "@@@",
    "//",
    "'\"`",
    "pa;ss,x",
    "ü∂ß密码",
    "[::1]",
    "with space",
]


def closed_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def leaks(text: str, password: str) -> bool:
    """The password, raw or percent-encoded as a URL carries it, is in the text."""
    encoded = URL.create("postgresql", username="u", password=password, host="h").render_as_string(hide_password=False)
    encoded = encoded.split("://u:", 1)[1].rsplit("@", 1)[0]
    text = text.split("://", 1)[-1]
    return any(len(p) >= 2 and p in text for p in (password, encoded))


@pytest.mark.parametrize("password", HOSTILE)
def test_a_sqlalchemy_url_is_masked_whatever_its_password(password):
    url = URL.create("postgresql", username="lab", password=password, host="db.example", port=5432, database="p")
    text = url.render_as_string(hide_password=False)
    assert make_url(text).password == password  # the URL SQLAlchemy reads carries the password
    message = hide_passwords(f"cannot reach the database {text}: connection refused")
    assert not leaks(message, password), message
    assert "postgresql://lab:***@" in message and "connection refused" in message


@pytest.mark.parametrize("password", [p for p in HOSTILE if " " not in p])
def test_a_raw_password_sqlalchemy_accepts_is_masked(password):
    """Written straight into the URL (``postgresql://user:pa/ss@host/db``), unencoded."""
    text = f"postgresql://lab:{password}@db.example/p"
    message = hide_passwords(f"error: {text!r} failed")
    after_scheme = message.split("://", 1)[1]
    assert password not in after_scheme and "lab:***@" in message, message


@pytest.mark.parametrize("password", HOSTILE)
def test_a_redis_url_is_masked_whatever_its_password(password):
    text = f"redis://:{quote(password, safe='')}@cache:6379/0"  # Redis's form: no user, the password
    assert parse_redis_url(text)["password"] == password
    message = hide_passwords(f"cannot reach the broker {text}: Error 111 connecting to cache:6379.")
    assert not leaks(message, password), message
    assert message.startswith("cannot reach the broker redis://:***@cache:6379/0")


def test_text_without_credentials_is_unchanged():
    text = "cannot reach redis://cache:6379/0 or http://mlflow:5000/api: user lab@example.org, sqlite:///x.db"
    assert hide_passwords(text) == text
    assert hide_passwords("redis://:6379@cache:6379/0") == "redis://:***@cache:6379/0"  # a number as password


def test_config_hides_passwords_and_the_token():
    environ = {
        "PREFEVAL_DATABASE_URL": "postgresql://lab:pa/ss@db/prefeval",
        "PREFEVAL_BROKER_URL": "redis://:p@ss#1@cache:6379/0",
        "MLFLOW_TRACKING_URI": "http://ml:t0k:en@mlflow:5000",
        "PREFEVAL_ADMIN_TOKEN": "admin-secret-token",
    }
    settings = Settings.from_env(environ)
    shown = " ".join(value for _, value, _ in settings.describe(environ))
    for secret in ("pa/ss", "p@ss#1", "t0k:en", "admin-secret-token"):
        assert secret not in shown, shown
        assert secret not in repr(settings) and secret not in str(settings)
    assert "admin-secret-token" not in settings.model_dump_json()
    assert settings.admin_token_value() == "admin-secret-token"
    assert settings.admin_token.encode() == b"admin-secret-token"  # hmac.compare_digest's bytes


def test_a_bad_token_setting_is_never_echoed(tmp_path):
    from prefeval.errors import ConfigError

    with pytest.raises(ConfigError) as error:
        Settings.from_env({"PREFEVAL_ADMIN_TOKEN": "x", "PREFEVAL_CHUNK_SIZE": "0"}, cwd=tmp_path)
    assert "PREFEVAL_CHUNK_SIZE" in str(error.value)


def test_broker_errors_hide_the_password(tmp_path):
    url = f"redis://:pa/ss@w0rd@127.0.0.1:{closed_port()}/0"
    settings, _ = make_settings(tmp_path, PREFEVAL_BROKER_URL=url)
    with pytest.raises(BrokerUnavailable) as error:
        check_broker(settings)
    assert str(error.value) == "the broker is unavailable"
    assert "cannot reach the broker redis://:***@127.0.0.1" in error.value.detail
    assert "pa/ss" not in error.value.detail and "w0rd" not in error.value.detail


def test_a_failed_publish_hides_the_password(tmp_path):
    from service.context import Context
    from service.store.db import Database, upgrade

    url = f"redis://:pa/ss@w0rd@127.0.0.1:{closed_port()}/0"
    settings, _ = make_settings(tmp_path, PREFEVAL_BROKER_URL=url)
    upgrade(settings)
    db = Database(settings)
    with pytest.raises(BrokerUnavailable) as error:
        publish(Context(settings=settings, database=db), job_ids=[1])
    db.dispose()
    assert str(error.value) == "the broker is unavailable"
    assert "cannot publish to the broker redis://:***@127.0.0.1" in error.value.detail
    assert "pa/ss" not in error.value.detail and "w0rd" not in error.value.detail


# Every form of URL the settings take, each (text, the secret in it, what is left showing).
URL_FORMS = [
    ("postgresql://lab:2024/S3cr@db/p", "2024/S3cr", "postgresql://lab:***@db/p"),  # digits, then '/'
    ("postgresql://lab:2024?S3cr@db/p", "2024?S3cr", "postgresql://lab:***@db/p"),
    ("postgresql://lab:2024#S3cr@db/p", "2024#S3cr", "postgresql://lab:***@db/p"),
    ("postgresql://lab:2024/S3cr#t@x@db/p", "S3cr#t@x", "postgresql://lab:***@db/p"),
    ("postgresql://lab:2024%2FS3cr%23t%40x@db:5432/p", "2024%2FS3cr", "postgresql://lab:***@db:5432/p"),
    ("postgresql+psycopg://lab:50%off@db/p", "50%off", "postgresql+psycopg://lab:***@db/p"),
    ("postgres://lab:p@ss:w@rd@db/p", "ss:w@rd", "postgres://lab:***@db/p"),
    ("postgresql://:only-pw@db/p", "only-pw", "postgresql://:***@db/p"),  # an empty user
    ("postgresql://lab@db/p?password=S3cr3t&sslmode=require", "S3cr3t", "?password=***&sslmode=require"),
    ("postgresql://lab@db/p?sslmode=require&password=2024/S3cr#x", "2024/S3cr", "&password=***"),
    ("redis://:2024/S3cr@cache:6379/0", "2024/S3cr", "redis://:***@cache:6379/0"),
    ("redis://:6379@cache:6379/0", ":6379@", "redis://:***@cache:6379/0"),  # a password that looks like a port
    ("rediss://default:S3cr3t@cache:6380/0?ssl_cert_reqs=none", "S3cr3t", "rediss://default:***@cache:6380/0"),
    ("amqp://guest:2024/S3cr@rabbit:5672//", "2024/S3cr", "amqp://guest:***@rabbit:5672//"),
    ("http://ml:t0k:en@mlflow:5000", "t0k:en", "http://ml:***@mlflow:5000"),
    ("https://mlflow.example/api?token=S3cr3t", "S3cr3t", "https://mlflow.example/api?token=***"),
    ("postgresql://lab:S3cr3t", "S3cr3t", "postgresql://lab:***"),  # cut before its '@': masked to the end
]


@pytest.mark.parametrize(("url", "secret", "shown"), URL_FORMS)
def test_every_url_form_is_masked_alone_and_in_free_text(url, secret, shown):
    alone = hide_passwords(url)
    assert secret not in alone and shown in alone, alone
    assert alone.startswith(url.split("://", 1)[0] + "://") and "***" in alone  # the scheme, and that one was there
    for text in (
        f"connection to {url} failed: Connection refused",  # a driver's message
        f"Error 111 connecting to {url!r}.\nNext line",  # repr'd, over two lines
        f"({url}, retrying)",
    ):
        masked = hide_passwords(text)
        assert secret not in masked and "***" in masked, masked
        assert masked.split()[-1] == text.split()[-1], masked  # the message after the URL stays


@pytest.mark.parametrize(
    "text",
    [
        "cannot reach redis://cache:6379/0 or http://mlflow:5000/api/2.0: timed out",
        "sqlite:////var/lib/prefeval/prefeval.db is locked",
        "http://[::1]:5000/health answered 502",
        "postgresql://lab@db:5432/p?sslmode=require refused",
    ],
)
def test_urls_without_a_password_are_left_alone(text):
    assert hide_passwords(text) == text


def test_libpq_key_value_passwords_are_masked():
    masked = hide_passwords("dbname=p host=db password='2024 S3cr' user=lab and passwd=x1")
    assert "S3cr" not in masked and "x1" not in masked and "host=db" in masked and "user=lab" in masked


def test_the_log_filter_masks_message_arguments_and_traceback():
    url = "postgresql://lab:2024/S3cr@db/p"
    try:
        raise RuntimeError(f"could not connect to {url}")
    except RuntimeError:
        args = (url, {"u": url})
        record = logging.LogRecord("t", logging.WARNING, __file__, 1, "reaching %s: %s", args, sys.exc_info())
    assert MaskSecrets().filter(record)
    text = logging.Formatter().format(record)
    assert "S3cr" not in text and text.count("postgresql://lab:***@db/p") == 3, text



def test_the_log_filter_keeps_the_arguments_formatters_read():
    """uvicorn's access formatter unpacks a record's five arguments: a record with no password
    keeps them, and one whose password is in an argument keeps its shape, masked."""
    plain = logging.LogRecord("uvicorn.access", logging.INFO, __file__, 1, '%s - "%s %s HTTP/%s" %d',
                              ("127.0.0.1:5", "GET", "/health", "1.1", 200), None)
    assert MaskSecrets().filter(plain) and plain.args == ("127.0.0.1:5", "GET", "/health", "1.1", 200)
    url = "redis://:2024/S3cr@broker:6379/0"
    secret = logging.LogRecord("t", logging.INFO, __file__, 1, "%s took %d ms", (url, 12), None)
    assert MaskSecrets().filter(secret)
    assert secret.args == ("redis://:***@broker:6379/0", 12)
    assert secret.getMessage() == "redis://:***@broker:6379/0 took 12 ms"
    split = logging.LogRecord("t", logging.INFO, __file__, 1, "postgresql://lab:%s@db/p", ("2024/S3cr",), None)
    assert MaskSecrets().filter(split) and "S3cr" not in split.getMessage()

# -- a fault run: nothing of the password, the host or the database reaches a caller -----------
DB_PASSWORD, BROKER_PASSWORD = "2024/S3cr#t@x", "2024/Br0k#r@y"
DB_HOST, BROKER_HOST, DB_USER, DB_NAME = "db-internal.example", "broker-internal.example", "fault_user", "fault_db"
# Not resolvable (.example): the driver fails at once. Raw, as an operator might write it, and encoded.
DB_URLS = [
    f"postgresql://{DB_USER}:2024/S3cr#t@{DB_HOST}:5432/{DB_NAME}",
    f"postgresql://{DB_USER}:{quote(DB_PASSWORD, safe='')}@{DB_HOST}:5432/{DB_NAME}",
]
BROKER_URL = f"redis://:{quote(BROKER_PASSWORD, safe='')}@{BROKER_HOST}:{closed_port()}/0"
SECRETS = ("S3cr", "Br0k", quote(DB_PASSWORD, safe=""), quote(BROKER_PASSWORD, safe=""))


def secrets_in(text: str) -> list[str]:
    return [s for s in SECRETS if s in text]


def names_in(text: str, *more: str) -> list[str]:
    """The internal names a caller must not see: hosts, user, database, files, the broker's port."""
    return [n for n in (DB_HOST, BROKER_HOST, DB_USER, DB_NAME, BROKER_URL.rsplit(":", 1)[1], *more) if n in text]


@pytest.fixture
def down(tmp_path, monkeypatch, caplog):
    """The environment of a deployment whose database and broker are both down."""
    caplog.set_level(logging.DEBUG)
    previous = logging.getLogRecordFactory()
    yield lambda db_url: make_settings(
        tmp_path, PREFEVAL_DATABASE_URL=db_url, PREFEVAL_BROKER_URL=BROKER_URL, PREFEVAL_ADMIN_TOKEN=ADMIN
    )
    logging.setLogRecordFactory(previous)  # the CLI and the app install masking process-wide


@pytest.mark.parametrize("db_url", DB_URLS, ids=["raw", "encoded"])
def test_the_api_says_which_server_is_down_and_nothing_of_where(down, db_url, caplog):
    settings, _ = down(db_url)
    bodies = []
    with TestClient(create_app(settings), raise_server_exceptions=False) as client:
        for token in (None, ADMIN):
            bodies.append(client.get("/health", headers=bearer(token) if token else {}))
        for token in ("pfv_" + "a" * 40, ADMIN):  # a study token's look-up, the admin's route
            bodies.append(client.get("/studies", headers=bearer(token)))
        bodies.append(client.post("/studies", json=study_document(), headers=bearer(ADMIN)))
    assert [r.status_code for r in bodies] == [503] * 5
    assert bodies[1].json() == {
        "status": "degraded", "database": "error: the database is unavailable",
        "broker": "error: the broker is unavailable", "tracking": "ok",
    }
    assert {r.json()["detail"] for r in bodies[2:]} == {"the database is unavailable"}
    for response in bodies:
        assert not secrets_in(response.text) and not names_in(response.text), response.text
    log = caplog.text
    assert "cannot reach the database postgresql://fault_user:***@" in log and DB_HOST in log  # where: in the log
    assert not secrets_in(log), log


def test_a_submit_whose_broker_is_down_names_it_in_the_log_only(tmp_path, caplog):
    caplog.set_level(logging.DEBUG)
    settings, _ = make_settings(tmp_path, PREFEVAL_BROKER_URL=BROKER_URL, PREFEVAL_ADMIN_TOKEN=ADMIN)
    from service.store.db import upgrade

    upgrade(settings)
    with TestClient(create_app(settings), raise_server_exceptions=False) as client:
        assert client.post("/studies", json=study_document(), headers=bearer(ADMIN)).status_code == 201
        body = [s.to_json() for s in thesis_sets()]
        answer = client.post("/studies/thesis-sample/batches", json=body, headers=bearer(ADMIN))
    assert answer.status_code == 202, answer.text
    assert answer.json()["published"] is False, answer.text
    assert not secrets_in(answer.text) and not names_in(answer.text, str(tmp_path)), answer.text
    assert "not published: cannot publish to the broker redis://:***@broker-internal" in caplog.text
    assert not secrets_in(caplog.text), caplog.text


def run_main(monkeypatch, capsys, environ: dict[str, str], *args: str) -> tuple[int, str]:
    """``prefeval ARGS`` through the entry point in this process: (exit code, stdout + stderr)."""
    from cli.main import main

    for name, value in environ.items():
        monkeypatch.setenv(name, value)
    monkeypatch.setattr(sys, "argv", ["prefeval", *args])
    with pytest.raises(SystemExit) as exited:
        main()
    out = capsys.readouterr()
    return exited.value.code, out.out + out.err


@pytest.mark.parametrize("db_url", DB_URLS, ids=["raw", "encoded"])
def test_the_cli_hides_the_password_everywhere_and_names_servers_only_when_asked(
    down, db_url, monkeypatch, capsys, caplog
):
    _, environ = down(db_url)
    for args in (["status", "thesis-sample"], ["db", "upgrade"], ["study", "list"]):
        code, output = run_main(monkeypatch, capsys, environ, *args)
        assert code == 3 and output == "error: the database is unavailable (run with --debug for the reason)\n"
    code, output = run_main(monkeypatch, capsys, environ, "--debug", "status", "thesis-sample")
    assert code == 3 and "Traceback (most recent call last)" in output, output
    assert "StoreUnavailable: the database is unavailable" in output
    assert output.splitlines()[-1].startswith("reason: cannot reach the database postgresql://fault_user:***@db-")
    assert not secrets_in(output), output
    shown = invoke(environ, "config", "--json").output
    assert json.loads(shown)["PREFEVAL_DATABASE_URL"].startswith("postgresql://fault_user:***@db-internal")
    assert json.loads(shown)["PREFEVAL_BROKER_URL"].startswith("redis://:***@broker-internal")
    assert not secrets_in(shown + invoke(environ, "config").output), shown
    assert not secrets_in(caplog.text), caplog.text


def test_the_worker_sweep_logs_the_masked_reason(down, caplog):
    from service.context import Context
    from workers.worker import Sweep

    settings, _ = down(DB_URLS[0])
    settings = settings.replace(sweep_seconds=0.01)
    sweep = Sweep(Context.of(settings))
    sweep.start()
    try:
        deadline = time.monotonic() + 10
        while "lease sweep failed" not in caplog.text and time.monotonic() < deadline:
            time.sleep(0.05)
    finally:
        sweep.stop()
    assert "lease sweep failed: cannot reach the database postgresql://fault_user:***@" in caplog.text
    assert not secrets_in(caplog.text), caplog.text
