"""Migration 0006: what a study stored before it learned R̂ from, and the evaluation's new columns."""

from __future__ import annotations

import dataclasses
import json

from alembic import command
from sqlalchemy import create_engine, select, text

from prefeval.demonstrations import parse_demonstration_sets, resolve_batch
from prefeval.evaluation import evaluate
from service.jobs import claim_jobs, finish_jobs, submit_batch
from service.store.db import Database, alembic_config, schema_differences, upgrade
from service.store.models import EvaluationRow, Study
from service.studies import config_of, create_study, load_study_file, mdp_of, solution_of
from tests.samples import THESIS, THESIS_SETS


def test_migration_0006_says_old_studies_learned_one_seed_and_goes_back(empty_settings):
    settings = empty_settings
    upgrade(settings)
    db = Database(settings)
    definition = load_study_file(THESIS / "study.yaml")
    definition = dataclasses.replace(  # what every study stored before 0006 learned with
        definition, config=dataclasses.replace(definition.config, seed_ensemble=1, reward_inputs="state")
    )
    study, _ = create_study(db, definition)
    submit_batch(db, study="thesis-sample", raw_sets=parse_demonstration_sets(THESIS_SETS[0]))
    claim = claim_jobs(db, job_ids=[1], settings=settings)
    with db.reading() as session:
        row = session.get(Study, study.id)
        mdp, solution, config = mdp_of(row.environment), solution_of(row.solution), config_of(row)
    sets = resolve_batch(mdp=mdp, raw_sets=[j.raw for j in claim.jobs])
    finish_jobs(db, claim=claim, evaluations=evaluate(mdp=mdp, demonstrations=sets, config=config, solution=solution))
    db.dispose()

    command.downgrade(alembic_config(settings), "0005")  # the configuration as 0005's code wrote it
    engine = create_engine(settings.sqlalchemy_url)
    with engine.connect() as connection:
        columns = list(connection.execute(text("SELECT * FROM evaluations")).keys())
        (config_text,) = connection.execute(text("SELECT config FROM studies")).scalars().all()
    engine.dispose()
    assert "alpha_min" not in columns and "reward_inputs" not in columns
    config_then = config_text if isinstance(config_text, dict) else json.loads(config_text)
    assert "seed_ensemble" not in config_then and "reward_inputs" not in config_then

    upgrade(settings)  # up again: the old study learned one seed, its evaluation on states
    assert schema_differences(settings) == []
    db = Database(settings)
    with db.reading() as session:
        stored = session.scalars(select(Study)).one()
        (evaluation,) = session.scalars(select(EvaluationRow)).all()
        assert (config_of(stored).seed_ensemble, config_of(stored).reward_inputs) == (1, "state")
        assert stored.config_hash == study.config_hash
    db.dispose()
    assert (evaluation.reward_inputs, evaluation.alpha_min, evaluation.seed_alphas) == ("state", None, None)
