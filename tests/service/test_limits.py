"""The service applies the settings' limits: to a definition that did not come through
parse_study, and as Celery's time limits and the heartbeat's deadline."""

from __future__ import annotations

import time

import pytest

from prefeval.errors import LimitExceeded, PrefevalError
from prefeval.evaluation import EvaluationConfig
from service.store.db import Database, upgrade
from service.studies import StudyDefinition, create_study
from tests.samples import make_settings


def test_create_study_checks_the_limits_itself(tmp_path):
    settings, _ = make_settings(tmp_path, PREFEVAL_MAX_STATES="100")
    upgrade(settings)
    db = Database(settings)
    definition = StudyDefinition(
        name="big", environment_spec={"kind": "objectworld", "size": 11}, config=EvaluationConfig()
    )
    with pytest.raises(
        LimitExceeded, match=r"objectworld: size 11 makes 121 is over the limit of 100 states \(PREFEVAL_MAX_STATES\)"
    ):
        create_study(db, definition)
    db.dispose()


def test_celery_time_limits_follow_the_setting(tmp_path):
    from workers.tasks import celery_time_limits

    settings, _ = make_settings(tmp_path, PREFEVAL_JOB_TIME_LIMIT_SECONDS="120")
    soft, hard = celery_time_limits(settings)
    assert settings.job_time_limit_seconds < soft < hard <= soft + 60


def test_the_heartbeat_stops_a_chunk_past_its_deadline(tmp_path):
    from service.jobs import Claim
    from service.running import Heartbeat, JobTimeLimit

    settings, _ = make_settings(tmp_path, PREFEVAL_JOB_TIME_LIMIT_SECONDS="0.2")
    heartbeat = Heartbeat(None, Claim(token="t", study_id=1, jobs=[], failed=[]), settings, iterations=10)
    heartbeat.update(1, 1)  # within the limit
    time.sleep(0.3)
    with pytest.raises(JobTimeLimit, match=r"over the time limit of 0.2 s \(PREFEVAL_JOB_TIME_LIMIT_SECONDS\)"):
        heartbeat.update(2, 1)
    assert issubclass(JobTimeLimit, PrefevalError)


@pytest.mark.parametrize(
    ("knobs", "message"),
    [
        ({"learner": "comparisons", "comparisons": {"iterations": 10**9}},
         r"comparisons: iterations 1000000000 is over the limit of 5,000 iterations "
         r"\(PREFEVAL_MAX_COMPARISON_ITERATIONS\)"),
        ({"learner": "comparisons", "comparisons": {"ensemble": 10**9}},
         r"comparisons: ensemble 1000000000 is over the limit of 32 reward models \(PREFEVAL_MAX_ENSEMBLE\)"),
        ({"irl": {"hidden_sizes": [1] * 200_000}},
         r"irl: hidden layers \(hidden_sizes\) 200000 is over the limit of 16 layers \(PREFEVAL_MAX_LAYERS\)"),
        ({"irl": {"hidden_sizes": [100_000]}},
         r"irl: hidden layer width 100000 is over the limit of 4,096 units \(PREFEVAL_MAX_LAYER_WIDTH\)"),
        ({"seed_ensemble": 20}, r"study: seed_ensemble 20 is over the limit of 8 seeds \(PREFEVAL_MAX_SEED_ENSEMBLE\)"),
        ({"solver": "q_learning", "q_learning": {"max_steps": 10**9}},
         r"q_learning: max_steps 1000000000 is over the limit of 10,000 steps \(PREFEVAL_MAX_Q_LEARNING_STEPS\)"),
    ],
)
def test_every_knob_that_multiplies_work_has_a_limit_naming_its_setting(tmp_path, knobs, message):
    from service.studies import parse_study, resource_limits
    from tests.samples import THESIS

    settings, _ = make_settings(tmp_path, PREFEVAL_MAX_SEED_ENSEMBLE="8")
    environment = str(THESIS / "environment.yaml")
    study = {"name": "knobs", "environment": environment, "reward_observability": "full", **knobs}
    started = time.monotonic()
    with pytest.raises(LimitExceeded, match=message):
        parse_study(study, limits=resource_limits(settings))
    assert time.monotonic() - started < 2  # refused before anything of that size is built


def test_steps_of_a_set_are_limited_across_comparisons(tmp_path):
    from prefeval.demonstrations import DemonstrationError, parse_demonstration_sets
    from service.inputs import check_limits

    settings, _ = make_settings(tmp_path, PREFEVAL_MAX_STEPS_PER_SET="100")
    side = {"actions": ["Down"] * 10}
    pair = {"a": side, "b": side, "preferred": "a"}
    fine = parse_demonstration_sets({"participant": "P1", "comparisons": [pair] * 5})
    check_limits(fine, settings=settings)  # 100 steps: at the limit
    over = parse_demonstration_sets({"participant": "P1", "comparisons": [pair] * 6})
    message = r"P1.*120 steps in all .*the limit is 100 \(PREFEVAL_MAX_STEPS_PER_SET\)"
    with pytest.raises(DemonstrationError, match=message):
        check_limits(over, settings=settings)


def test_the_api_refuses_200000_layers_at_once_naming_the_setting(api):
    from tests.samples import ADMIN, bearer, study_document

    started = time.monotonic()
    document = study_document("deep", irl={"hidden_sizes": [1] * 200_000})
    response = api.post("/studies", json=document, headers=bearer(ADMIN))
    assert time.monotonic() - started < 5
    assert response.status_code == 422, response.text
    assert "PREFEVAL_MAX_LAYERS" in response.json()["detail"]
