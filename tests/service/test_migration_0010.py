"""Migration 0010: a participation session's comparison questions; down again, the column goes
and the session stays, up again, it has none."""

from __future__ import annotations

import yaml
from alembic import command
from sqlalchemy import create_engine, inspect, select

from service.participation import open_session
from service.store.db import Database, alembic_config, schema_differences, upgrade
from service.store.models import ParticipationSession
from service.studies import create_study, parse_study
from tests.samples import STUDY_FILE, THESIS

SECTION = {"mode": "open", "id_parameter": "PID", "consent": "Agree?", "instructions": "Play."}


def session_columns_down_to(settings, revision: str) -> list[str]:
    """Up to head, the thesis study with an app and one session, then down to ``revision``: the
    session table's columns there (a later test's migration adds to that table too)."""
    upgrade(settings)
    assert schema_differences(settings) == []
    db = Database(settings)
    create_study(db, parse_study({**yaml.safe_load(STUDY_FILE.read_text()), "participation": SECTION}, base_dir=THESIS))
    assert open_session(db, study="thesis-sample", external_id="p1")
    db.dispose()
    command.downgrade(alembic_config(settings), revision)
    engine = create_engine(settings.sqlalchemy_url)
    with engine.connect() as connection:
        columns = [c["name"] for c in inspect(connection).get_columns("participation_sessions")]
    engine.dispose()
    return columns


def up_again(settings, column) -> list:
    """Back up to head: the sessions' ``column`` as the upgrade leaves it."""
    upgrade(settings)
    assert schema_differences(settings) == []
    db = Database(settings)
    with db.reading() as session:
        values = list(session.scalars(select(column)).all())
    db.dispose()
    return values


def test_migration_0010_adds_the_sessions_questions_and_goes_back(empty_settings):
    columns = session_columns_down_to(empty_settings, "0009")
    assert "comparisons" not in columns and "episodes" in columns
    assert up_again(empty_settings, ParticipationSession.comparisons) == [[]]  # the session of before: no questions
