"""Migration 0007: each set's resolved form beside its JSON; sets stored before have none."""

from __future__ import annotations

from alembic import command
from sqlalchemy import create_engine, select, text

from prefeval.demonstrations import parse_demonstration_sets
from service import running
from service.context import Context
from service.jobs import submit_batch
from service.store.db import Database, alembic_config, schema_differences, upgrade
from service.store.models import DemonstrationSetRow, EvaluationRow
from service.studies import create_study, load_study_file
from tests.samples import THESIS, THESIS_SETS


def test_migration_0007_adds_the_resolved_form_and_goes_back(empty_settings):
    settings = empty_settings
    upgrade(settings)
    db = Database(settings)
    create_study(db, load_study_file(THESIS / "study.yaml"))
    submitted = submit_batch(db, study="thesis-sample", raw_sets=parse_demonstration_sets(THESIS_SETS))
    with db.reading() as session:
        contents = session.scalars(select(DemonstrationSetRow.content).order_by(DemonstrationSetRow.id)).all()
    db.dispose()

    command.downgrade(alembic_config(settings), "0006")  # the sets as 0006's code stored them: JSON alone
    engine = create_engine(settings.sqlalchemy_url)
    with engine.connect() as connection:
        columns = list(connection.execute(text("SELECT * FROM demonstration_sets")).keys())
        count = connection.execute(text("SELECT count(*) FROM demonstration_sets")).scalar()
    engine.dispose()
    assert "resolved" not in columns and "resolved_for" not in columns and count == 3

    upgrade(settings)  # up again from 0006 with its rows: no form until one is made
    assert schema_differences(settings) == []
    db = Database(settings)
    with db.reading() as session:
        rows = session.scalars(select(DemonstrationSetRow).order_by(DemonstrationSetRow.id)).all()
        assert [(r.resolved, r.resolved_for) for r in rows] == [(None, None)] * 3
        assert [r.content for r in rows] == contents
    # Their jobs run: the worker resolves each set from its JSON, once, and keeps the form.
    result = running.evaluate_jobs(Context(settings=settings, database=db), submitted.job_ids)
    assert result["succeeded"] == 3
    with db.reading() as session:
        assert all(r.resolved and r.resolved_for for r in session.scalars(select(DemonstrationSetRow)))
        assert len(session.scalars(select(EvaluationRow)).all()) == 3
    db.dispose()
