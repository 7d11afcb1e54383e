"""Migration 0009: the study app's sessions and invites and the study's participation section;
down again, they go and the study stays."""

from __future__ import annotations

import yaml
from alembic import command
from sqlalchemy import create_engine, inspect, select, text

from service.participation import create_invites, open_session
from service.store.db import Database, alembic_config, schema_differences, upgrade
from service.store.models import ParticipationSession, Study
from service.studies import create_study, parse_study
from tests.samples import STUDY_FILE, THESIS

SECTION = {"mode": "invited", "consent": "Agree?", "instructions": "Play.", "demonstrations": 1}


def test_migration_0009_adds_the_app_tables_and_goes_back(empty_settings):
    settings = empty_settings
    upgrade(settings)
    db = Database(settings)
    data = {**yaml.safe_load(STUDY_FILE.read_text()), "participation": SECTION}
    create_study(db, parse_study(data, base_dir=THESIS))
    (_, secret), = create_invites(db, study="thesis-sample", n=1)
    assert open_session(db, study="thesis-sample", invite=secret)
    db.dispose()

    command.downgrade(alembic_config(settings), "0008")
    engine = create_engine(settings.sqlalchemy_url)
    with engine.connect() as connection:
        tables = inspect(connection).get_table_names()
        columns = [c["name"] for c in inspect(connection).get_columns("studies")]
        studies = connection.execute(text("SELECT count(*) FROM studies")).scalar()
    engine.dispose()
    assert "participation_sessions" not in tables and "invites" not in tables
    assert "participation" not in columns and studies == 1

    upgrade(settings)  # up again from 0008 with its study: it has no app
    assert schema_differences(settings) == []
    db = Database(settings)
    with db.reading() as session:
        assert session.scalar(select(Study.participation)) is None
        assert session.scalars(select(ParticipationSession)).all() == []
    db.dispose()
