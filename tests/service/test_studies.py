"""service/studies.py on its own: parsing study definitions, creating (inline and preparing),
β and the description; and the migration that adds the study state."""

from __future__ import annotations

import pytest
from sqlalchemy import select

from prefeval.demonstrations import read_demonstration_file
from prefeval.errors import LimitExceeded
from service.api.common import HTTP_STATUS
from service.errors import Conflict, StudyFileError
from service.jobs import submit_batch
from service.store.db import Database, schema_differences, upgrade
from service.store.models import Job, Study
from service.studies import (
    create_study,
    describe_study,
    list_studies,
    load_study_file,
    parse_study,
    resource_limits,
    study_beta,
)
from tests.samples import THESIS, make_settings

ENVIRONMENT = str(THESIS / "environment.yaml")


def definition(**changes):
    data = {"name": "pilot", "environment": ENVIRONMENT, "reward_observability": "full", **changes}
    return {k: v for k, v in data.items() if v is not None}


@pytest.fixture
def limits(tmp_path):
    settings, _ = make_settings(tmp_path)
    return resource_limits(settings)


def open_db(tmp_path, **overrides):
    settings, _ = make_settings(tmp_path, **overrides)
    upgrade(settings)
    return settings, Database(settings)


# -- parse_study ---------------------------------------------------------------------------


@pytest.mark.parametrize(
    "data, message",
    [
        ([1, 2], "a study must be a mapping"),
        (definition(name=None, reward_observability=None), "missing 'name', 'reward_observability'"),
        (definition(name=" padded "), "'name' must be a non-empty string"),
        (definition(name="x" * 201), "at most 200 characters"),
        (definition(name=7), "'name' must be a non-empty string"),
        (definition(environment=42), "'environment' must be a path or an inline specification"),
        (definition(environment="missing.yaml"), "cannot read the environment file"),
        (definition(environment={"kind": "moonworld"}), "unknown environment kind 'moonworld'"),
        (definition(environment={"kind": "tabular", "n_states": 2}), "tabular: give 'n_actions' or 'actions'"),
        (definition(irl={"iterations": 0}), "irl: 'iterations' must be a positive integer"),
        (definition(irl={"tolerance": -1}), "irl: 'tolerance' must be a finite number >= 0"),
        (definition(irl={"learning_rate": 1e308}), "irl: 'learning_rate' must be a finite number in (0, 1]"),
        (definition(reward_observability="partial", known={"no_such_term": True}), "no_such_term"),
        (definition(description=3), "'description' must be a string"),
    ],
)
def test_parse_study_refuses_with_the_key(data, message, limits, tmp_path):
    with pytest.raises(StudyFileError) as info:
        parse_study(data, source="study.yaml", base_dir=tmp_path, limits=limits)
    assert str(info.value).startswith("study.yaml: ")
    assert message in str(info.value)


@pytest.mark.parametrize(
    "changes, setting",
    [
        ({"environment": {"kind": "tabular", "n_states": 10**12, "n_actions": 1, "transitions": [[0, 0, 0, 1, 0]]}},
         "PREFEVAL_MAX_STATES"),
        ({"environment": {"kind": "objectworld", "size": 2000}}, "PREFEVAL_MAX_STATES"),
        ({"irl": {"iterations": 10**9}}, "PREFEVAL_MAX_IRL_ITERATIONS"),
        # 991,713 parameters on 1 feature, 1,012,193 on the world's 6; each layer under PREFEVAL_MAX_LAYER_WIDTH
        ({"irl": {"hidden_sizes": [4096, 240]}}, "PREFEVAL_MAX_NETWORK_PARAMETERS"),
        ({"solver": "q_learning", "q_learning": {"episodes": 10**9}}, "PREFEVAL_MAX_Q_LEARNING_EPISODES"),
    ],
)
def test_parse_study_refuses_what_is_over_a_limit(changes, setting, limits):
    with pytest.raises(LimitExceeded) as info:
        parse_study(definition(**changes), source="study.yaml", limits=limits)
    assert str(info.value).startswith("study.yaml: ") and f"({setting})" in str(info.value)
    assert HTTP_STATUS[LimitExceeded.code] == 422


def test_limits_follow_the_settings(tmp_path):
    settings, _ = make_settings(tmp_path, PREFEVAL_MAX_STATES="20")
    with pytest.raises(LimitExceeded, match=r"over the limit of 20 states \(PREFEVAL_MAX_STATES\)"):
        parse_study(definition(), limits=resource_limits(settings))
    parse_study(definition(), limits=resource_limits(make_settings(tmp_path)[0]))  # 31 states: fine by default


# -- create_study --------------------------------------------------------------------------


def test_create_the_same_definition_twice_and_a_conflicting_one(tmp_path, limits):
    _, db = open_db(tmp_path)
    study, created = create_study(db, parse_study(definition(), limits=limits))
    again, created_again = create_study(db, parse_study(definition(), limits=limits))
    assert (created, created_again) == (True, False) and again.id == study.id and study.state == "ready"
    with pytest.raises(Conflict, match="a study named 'pilot' already exists"):
        create_study(db, parse_study(definition(irl={"iterations": 7}), limits=limits))
    with db.reading() as session:
        assert session.scalars(select(Study)).all()[0].config["irl"]["iterations"] == 100
    db.dispose()


def test_study_beta_and_describe_study(tmp_path, limits):
    _, db = open_db(tmp_path)
    create_study(db, load_study_file(THESIS / "study.yaml", limits=limits))
    create_study(db, parse_study(definition(name="fixed", beta=0.5), limits=limits))
    with db.reading() as session:
        thesis = session.scalar(select(Study).where(Study.name == "thesis-sample"))
        fixed = session.scalar(select(Study).where(Study.name == "fixed"))
        assert study_beta(thesis) == pytest.approx(23 / 30)  # thesis 3.3: β = 0.7667
        assert study_beta(fixed) == 0.5
        listed = {row["name"]: row for row in list_studies(session)}
    described = describe_study(db, "thesis-sample")
    assert described["state"] == "ready" and described["state_reason"] is None
    assert described["beta"] == pytest.approx(23 / 30) and not described["beta_fixed"]
    assert described["environment"]["n_states"] == 31 and described["optimal_return"] == 150
    assert described["jobs"] == {"queued": 0, "running": 0, "succeeded": 0, "failed": 0}
    assert listed["fixed"]["state"] == "ready" and listed["fixed"]["beta"] == 0.5
    db.dispose()


def test_a_large_study_prepares_inline_in_the_embedded_mode(tmp_path, limits):
    _, db = open_db(tmp_path, PREFEVAL_INLINE_SOLVE_STATES="10")
    study, created = create_study(db, parse_study(definition(), limits=limits))
    assert created and study.state == "ready" and study.solution_id is not None
    db.dispose()


def test_a_large_study_is_preparing_and_its_waiting_jobs_run_once_it_is_ready(tmp_path, limits):
    """31 states over inline_solve_states 10: created preparing at once, solved by its own job."""
    from service import running
    from service.context import Context
    from service.dispatch import publish

    settings, db = open_db(tmp_path, PREFEVAL_INLINE_SOLVE_STATES="10", PREFEVAL_BROKER_URL="memory://")
    context = Context(settings=settings, database=db)
    study, created = create_study(db, parse_study(definition(), limits=limits))
    assert created and study.state == "preparing" and study.solution_id is None
    described = describe_study(db, "pilot")
    assert described["state"] == "preparing" and described["beta"] is None and described["optimal_return"] is None

    # A batch submitted meanwhile is accepted; its message reaches a worker, which leaves it waiting.
    submitted = submit_batch(db, study="pilot", raw_sets=read_demonstration_file(THESIS / "participants.jsonl"))
    publish(context, job_ids=submitted.to_publish)
    waiting = list(submitted.to_publish)
    assert running.evaluate_jobs(context, waiting) == {"claimed": 0, "waiting": waiting}
    with db.reading() as session:
        jobs = session.scalars(select(Job)).all()
        assert {j.state for j in jobs} == {"queued"} and all(j.published_at is None and j.attempts == 0 for j in jobs)

    # The prepare job stores the solution, makes the study ready and publishes the waiting jobs.
    assert running.prepare_study_job(context, study.id) == {"study": study.id, "published": 3}
    described = describe_study(db, "pilot")
    assert described["state"] == "ready" and described["beta"] == pytest.approx(23 / 30)
    with db.reading() as session:
        assert all(j.published_at is not None for j in session.scalars(select(Job)))
    result = running.evaluate_jobs(context, list(submitted.to_publish))
    assert result["succeeded"] == 3
    assert describe_study(db, "pilot")["jobs"]["succeeded"] == 3
    assert running.prepare_study_job(context, study.id) == {"study": study.id, "published": 0}  # idempotent
    db.dispose()


def test_a_study_that_cannot_be_solved_fails_with_the_reason_and_so_do_its_jobs(tmp_path, limits):
    from service import running
    from service.context import Context

    settings, db = open_db(tmp_path, PREFEVAL_INLINE_SOLVE_STATES="10", PREFEVAL_BROKER_URL="memory://")
    context = Context(settings=settings, database=db)
    # Q-learning with 1 episode is far from the optimum: refused when the solution is computed.
    spec = definition(solver="q_learning", q_learning={"episodes": 1})
    study, _ = create_study(db, parse_study(spec, limits=limits))
    submitted = submit_batch(db, study="pilot", raw_sets=read_demonstration_file(THESIS / "participants.jsonl"))
    assert running.prepare_study_job(context, study.id)["published"] == 0
    described = describe_study(db, "pilot")
    assert described["state"] == "failed" and "max_optimality_gap" in described["state_reason"]
    with db.reading() as session:
        jobs = session.scalars(select(Job).where(Job.id.in_(submitted.job_ids))).all()
        assert {j.state for j in jobs} == {"failed"} and all("preparing the study failed" in j.error for j in jobs)
    db.dispose()


def test_migration_0004_matches_the_models_and_keeps_studies_ready(empty_settings):
    from sqlalchemy import create_engine, text

    settings = empty_settings
    assert upgrade(settings, "0003")[1] == "0003"
    engine = create_engine(settings.sqlalchemy_url)
    now = "2026-01-01 00:00:00+00:00"
    with engine.begin() as connection:  # a study as 0003 stored it
        connection.execute(text(
            "INSERT INTO environments (id, spec_hash, name, kind, spec, n_states, n_actions, created_at) "
            f"VALUES (1, 'h', 'e', 'coinworld', '{{}}', 1, 1, '{now}')"
        ))
        connection.execute(
            text(
                "INSERT INTO solutions (id, environment_id, solver_hash, solver, optimal_return, least_ideal_return, "
                "worst_return, completion_probability, has_ties, ties, optimal_policy, least_ideal_policy, arrays, "
                "created_at) "
                f"VALUES (1, 1, 's', '{{}}', 1, 0, 0, 1, false, '[]', :b, :b, :b, '{now}')"
            ),
            {"b": b"x"},
        )
        connection.execute(text(
            "INSERT INTO studies (id, name, environment_id, solution_id, reward_observability, score, config, "
            f"config_hash, created_at) VALUES (1, 'old', 1, 1, 'full', 'ratio', '{{}}', 'c', '{now}')"
        ))
    upgrade(settings)
    with engine.connect() as connection:
        assert connection.execute(text("SELECT state, state_reason FROM studies")).all() == [("ready", None)]
    engine.dispose()
    assert schema_differences(settings) == []
