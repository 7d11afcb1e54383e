"""Migration 0008: the audit log, exclusion reasons on participants and batches, the archived
state; down again, an archived study is ready and the rest goes."""

from __future__ import annotations

from alembic import command
from sqlalchemy import create_engine, inspect, select, text

from service.jobs import submit_batch
from service.read.reports import study_summary
from service.stewardship import archive_study, exclude
from service.store.db import Database, alembic_config, schema_differences, upgrade
from service.store.models import Participant, Study
from service.studies import create_study, load_study_file
from tests.samples import THESIS, thesis_sets


def test_migration_0008_adds_the_audit_log_and_exclusions_and_goes_back(empty_settings):
    settings = empty_settings
    upgrade(settings)
    db = Database(settings)
    create_study(db, load_study_file(THESIS / "study.yaml"))
    submit_batch(db, study="thesis-sample", raw_sets=thesis_sets())
    exclude(db, study="thesis-sample", participant="P0-P01-adaptable", reason="test", operator="x")
    archive_study(db, study="thesis-sample", operator="x")
    db.dispose()

    command.downgrade(alembic_config(settings), "0007")
    engine = create_engine(settings.sqlalchemy_url)
    with engine.connect() as connection:
        tables = inspect(connection).get_table_names()
        columns = {t: [c["name"] for c in inspect(connection).get_columns(t)] for t in ("participants", "batches")}
        state = connection.execute(text("SELECT state FROM studies")).scalar()
        participants = connection.execute(text("SELECT count(*) FROM participants")).scalar()
    engine.dispose()
    assert "audit_log" not in tables and state == "ready" and participants == 3
    assert all("excluded_reason" not in c and "excluded_at" not in c for c in columns.values())

    upgrade(settings)  # up again from 0007 with its rows: nobody excluded, nothing audited
    assert schema_differences(settings) == []
    db = Database(settings)
    with db.reading() as session:
        assert session.scalars(select(Participant.excluded_reason)).all() == [None] * 3
        assert session.scalar(select(Study.state)) == "ready"
    exclude(db, study="thesis-sample", participant="P0-P01-adaptable", reason="again", operator="x")
    assert study_summary(db, study="thesis-sample")["excluded"] == 0  # no evaluation yet to leave out
    db.dispose()
