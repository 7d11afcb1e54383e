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
