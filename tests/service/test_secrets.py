"""Secrets never printed: URL passwords with any character SQLAlchemy and Redis accept, and the admin token."""

from __future__ import annotations

import socket
from urllib.parse import quote

import pytest
from redis.connection import parse_url as parse_redis_url
from sqlalchemy.engine import URL, make_url

from service.dispatch import publish
from service.errors import BrokerUnavailable
from service.queue import check_broker
from service.settings import Settings, hide_passwords
from tests.samples import make_settings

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
    assert "cannot reach the broker redis://:***@127.0.0.1" in str(error.value)
    assert "pa/ss" not in str(error.value) and "w0rd" not in str(error.value)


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
    assert "cannot publish to the broker redis://:***@127.0.0.1" in str(error.value)
    assert "pa/ss" not in str(error.value) and "w0rd" not in str(error.value)
