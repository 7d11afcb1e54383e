"""Settings from the environment, and the migrations that bring a database to the models."""

from __future__ import annotations

import pytest
from sqlalchemy import create_engine, inspect

from prefeval.errors import ConfigError
from service.settings import Settings
from service.store.db import migration_head, schema_differences, upgrade
from service.store.models import Base


def test_defaults_work_with_nothing_set(tmp_path):
    settings = Settings.from_env({}, cwd=tmp_path)
    assert settings.database_url == f"sqlite:///{tmp_path / 'prefeval.db'}"
    assert settings.tracking_uri == f"sqlite:///{tmp_path / 'mlflow.db'}"  # MLflow 3's own default
    assert settings.broker_url is None and settings.embedded
    assert settings.chunk_size == 16


def test_plain_postgresql_url_gets_the_installed_driver():
    settings = Settings.from_env({"PREFEVAL_DATABASE_URL": "postgresql://lab@db.example/prefeval"})
    assert settings.sqlalchemy_url == "postgresql+psycopg://lab@db.example/prefeval"
    assert Settings.from_env({"PREFEVAL_DATABASE_URL": "postgres://lab@h/p"}).sqlalchemy_url.startswith("postgresql+psycopg://")


def test_numbers_are_parsed_and_checked():
    settings = Settings.from_env({"PREFEVAL_CHUNK_SIZE": "4", "PREFEVAL_LEASE_SECONDS": "2.5", "PREFEVAL_BROKER_URL": "redis://r:6379/0"})
    assert (settings.chunk_size, settings.lease_seconds, settings.embedded) == (4, 2.5, False)
    with pytest.raises(ConfigError, match="PREFEVAL_CHUNK_SIZE must be a number"):
        Settings.from_env({"PREFEVAL_CHUNK_SIZE": "many"})
    with pytest.raises(ConfigError, match="PREFEVAL_MAX_ATTEMPTS must be at least 1"):
        Settings.from_env({"PREFEVAL_MAX_ATTEMPTS": "0"})
    with pytest.raises(ConfigError, match="PREFEVAL_DATABASE_URL must be a URL"):
        Settings.from_env({"PREFEVAL_DATABASE_URL": "prefeval.db"})


def test_the_mlflow_ui_is_the_setting_else_a_tracking_server_else_none(tmp_path):
    assert Settings.from_env({}, cwd=tmp_path).mlflow_ui is None  # a local store: prefeval ui serves one
    server = Settings.from_env({"MLFLOW_TRACKING_URI": "https://lab:s3cret@mlflow.lab.org:5000/"})
    assert server.mlflow_ui == "https://mlflow.lab.org:5000"  # a report is shared: no password in its links
    both = {"MLFLOW_TRACKING_URI": "http://mlflow:5000", "PREFEVAL_MLFLOW_UI_URL": "https://ui.lab.org/mlflow"}
    assert Settings.from_env(both).mlflow_ui == "https://ui.lab.org/mlflow"
    with pytest.raises(ConfigError, match="PREFEVAL_MLFLOW_UI_URL must be the http:// or https:// address"):
        Settings.from_env({"PREFEVAL_MLFLOW_UI_URL": "mlflow.lab.org"})


def test_describe_hides_passwords_and_names_the_source():
    environ = {"PREFEVAL_DATABASE_URL": "postgresql://lab:s3cret@db/prefeval"}
    rows = {variable: (value, source) for variable, value, source in Settings.from_env(environ).describe(environ)}
    assert rows["PREFEVAL_DATABASE_URL"] == ("postgresql://lab:***@db/prefeval", "environment")
    assert rows["PREFEVAL_QUEUE"] == ("prefeval", "default")
    assert all("s3cret" not in value for value, _ in rows.values())


def test_upgrade_an_empty_database_to_head_matches_the_models(empty_settings):
    settings = empty_settings
    before, after = upgrade(settings)
    assert (before, after) == (None, migration_head())
    engine = create_engine(settings.sqlalchemy_url)
    tables = set(inspect(engine).get_table_names())
    engine.dispose()
    assert set(Base.metadata.tables) <= tables
    # The same comparison as `alembic check`: nothing autogenerate would change.
    assert schema_differences(settings) == []
    assert upgrade(settings) == (migration_head(), migration_head())  # idempotent


def test_a_given_environment_is_the_only_one_read(tmp_path, monkeypatch):
    monkeypatch.setenv("PREFEVAL_CHUNK_SIZE", "7")
    assert Settings.from_env({}, cwd=tmp_path).chunk_size == 16  # the process's variable is not mixed in
    assert Settings.from_env(cwd=tmp_path).chunk_size == 7  # os.environ when none is given
    assert Settings.from_env({"PREFEVAL_CHUNK_SIZE": "  "}, cwd=tmp_path).chunk_size == 16  # blank is unset


def test_every_bad_value_names_its_variable():
    cases = {
        "PREFEVAL_LEASE_SECONDS": ("nan", "must be a finite number"),
        "PREFEVAL_JOB_TIME_LIMIT_SECONDS": ("0", "must be positive"),
        "PREFEVAL_SWEEP_SECONDS": ("-1", "must be >= 0"),
        "PREFEVAL_MAX_METADATA_KEYS": ("1.5", "must be a number"),
        "PREFEVAL_BROKER_URL": ("cache:6379", "must be a URL"),
        "PREFEVAL_DATABASE_URL": ("postgresql://u:pa ss@h/db", "must not contain whitespace"),
    }
    for variable, (raw, message) in cases.items():
        with pytest.raises(ConfigError, match=f"{variable} {message}") as error:
            Settings.from_env({variable: raw})
        assert "pa ss" not in str(error.value)  # a URL that could not be masked is not echoed


def test_replace_validates_like_the_environment(tmp_path):
    settings = Settings.from_env({"PREFEVAL_ADMIN_TOKEN": "t"}, cwd=tmp_path)
    changed = settings.replace(chunk_size=4, database_url="sqlite:///other.db")
    assert (changed.chunk_size, changed.database_url, changed.admin_token_value()) == (4, "sqlite:///other.db", "t")
    assert settings.chunk_size == 16 and hash(changed) != hash(settings)
    with pytest.raises(ConfigError, match="PREFEVAL_CHUNK_SIZE must be at least 1"):
        settings.replace(chunk_size=0)
    with pytest.raises(Exception, match="frozen"):
        settings.chunk_size = 3  # type: ignore[misc]


def test_every_field_has_its_variable_and_a_description():
    for name, field in Settings.model_fields.items():
        variable = Settings.ENVIRONMENT[name]
        assert variable == ("MLFLOW_TRACKING_URI" if name == "tracking_uri" else f"PREFEVAL_{name.upper()}")
        assert field.description, name
