"""Every stored number is finite: a study whose returns or β overflow is refused with the
reason and stores nothing; a job that meets a figure that is not finite fails at once, saying
which, instead of failing in the store (SQLite) or being retried as a lost worker."""

from __future__ import annotations

import dataclasses
import math
import re

import pytest
import yaml
from sqlalchemy import select

from prefeval.errors import NonFiniteError, SpecError
from prefeval.evaluation import EvaluationConfig, check_finite_solution, thresholds
from service.context import Context
from service.errors import StudyFileError
from service.jobs import submit_batch
from service.running import evaluate_jobs
from service.store.models import EvaluationRow, Job, Study
from service.studies import StudyDefinition, create_study, parse_study, solution_of
from tests.samples import THESIS, bearer, row_counts, study_document, thesis_sets
from tests.service.conftest import ADMIN


def overflowing(stay_penalty: float) -> dict:
    return {**yaml.safe_load((THESIS / "environment.yaml").read_text()), "stay_penalty": stay_penalty}


@pytest.mark.parametrize("penalty", [1e308, -1e308])
def test_a_study_whose_returns_overflow_is_refused_and_stores_nothing(store, penalty):
    _, db = store
    before = row_counts(db)
    message = re.escape(f"coinworld: stay_penalty {penalty:g} overflows: rewards up to 1e+308 over 4 steps")
    with pytest.raises(StudyFileError, match="study: " + message):
        parse_study({"name": "overflow", "environment": overflowing(penalty), "reward_observability": "full"})
    definition = StudyDefinition(name="overflow", environment_spec=overflowing(penalty), config=EvaluationConfig())
    with pytest.raises(SpecError, match=message):  # a definition that did not come through parse_study
        create_study(db, definition)
    assert row_counts(db) == before


def test_a_solution_whose_figures_are_not_finite_is_refused_naming_them(study):
    _, db, name = study
    with db.reading() as session:
        stored = session.scalar(select(Study).where(Study.name == name))
        solution = solution_of(stored.solution)
    spec = overflowing(1e308)
    scored = thresholds(solution=solution, options=EvaluationConfig().study)
    check_finite_solution(solution=solution, scored=scored, spec=spec)  # the stored one is finite
    with pytest.raises(NonFiniteError, match=r"optimal_return is inf: stay_penalty 1e\+308 overflows"):
        check_finite_solution(solution=dataclasses.replace(solution, optimal_return=math.inf), scored=scored, spec=spec)
    with pytest.raises(NonFiniteError, match=r"beta is nan: the environment's rewards overflow"):
        check_finite_solution(solution=solution, scored=dataclasses.replace(scored, beta=math.nan), spec={"kind": "x"})


def test_the_api_refuses_an_overflowing_study_with_422(api):
    document = study_document("overflow", environment=overflowing(1e308))
    response = api.post("/studies", json=document, headers=bearer(ADMIN))
    assert response.status_code == 422, response.text
    assert "stay_penalty 1e+308 overflows" in response.text
    with api.db.reading() as session:
        assert session.scalar(select(Study).where(Study.name == "overflow")) is None


def test_a_job_meeting_a_figure_not_finite_fails_at_once_with_it(study, monkeypatch):
    import service.running

    settings, db, name = study
    real = service.running.evaluate

    def overflowing(**kwargs):
        return [dataclasses.replace(e, alpha=math.inf) for e in real(**kwargs)]

    monkeypatch.setattr(service.running, "evaluate", overflowing)
    job_ids = submit_batch(db, study=name, raw_sets=thesis_sets()[:1]).job_ids
    done = evaluate_jobs(Context(settings=settings, database=db), job_ids)
    assert done["failed"] == job_ids and done["requeued"] == []
    with db.reading() as session:
        job = session.get(Job, job_ids[0])
        assert (job.state, job.attempts) == ("failed", 1)
        assert "alpha is inf" in job.error and "not finite" in job.error
        assert "worker was lost" not in job.error
        assert session.query(EvaluationRow).count() == 0
