"""`prefeval status`'s figures: done of total, the time left at the recent rate, and which
evaluations not yet in MLflow are their workers' to log and which are `prefeval sync`'s."""

from __future__ import annotations

from datetime import timedelta

from sqlalchemy import update

from service.jobs import claim_jobs, finish_jobs, submit_batch
from service.read.queries import LOGGING_GRACE_SECONDS, RATE_WINDOW_SECONDS, study_status
from service.store.models import EvaluationRow, Job, utcnow
from tests.samples import evaluations_for, thesis_sets


def test_status_gives_the_rate_the_time_left_and_who_logs_what(study):
    settings, db, name = study
    sets = thesis_sets()
    submitted = submit_batch(db, study=name, raw_sets=sets)
    claim = claim_jobs(db, job_ids=submitted.job_ids[:2], settings=settings, worker="w:1")
    finished = finish_jobs(db, claim=claim, evaluations=evaluations_for(db, name, claim))
    now = utcnow()
    with db.transaction() as session:  # two finished 60 s apart, the first evaluation long ago
        for job_id, ago in zip(submitted.job_ids[:2], (90, 30), strict=True):
            session.execute(update(Job).where(Job.id == job_id).values(finished_at=now - timedelta(seconds=ago)))
        old = now - timedelta(seconds=LOGGING_GRACE_SECONDS + 1)
        session.execute(update(EvaluationRow).where(EvaluationRow.id == finished[0]).values(created_at=old))
    claim_jobs(db, job_ids=submitted.job_ids[2:], settings=settings, worker="w:2")  # the third one runs
    info = study_status(db, study=name, now=now)
    assert (info["done"], info["failed"], info["running"], info["queued"], info["total"]) == (2, 0, 1, 0, 3)
    assert [j["job"] for j in info["running_jobs"]] == submitted.job_ids[2:] and info["failed_jobs"] == []
    # One job in the 90 s since the first finish: 2/3 of a job a minute, 90 s for the one left.
    assert info["jobs_per_minute"] == round(60 / 90, 2) and info["eta_seconds"] == 90
    assert (info["not_in_mlflow"], info["being_logged"]) == (2, 1)
    # Past the window, no rate and no time left to give.
    later = study_status(db, study=name, now=now + timedelta(seconds=RATE_WINDOW_SECONDS))
    assert later["jobs_per_minute"] is None and later["eta_seconds"] is None
    assert later["being_logged"] == 0


def test_in_the_embedded_mode_every_evaluation_not_in_mlflow_is_syncs(study):
    settings, db, name = study
    submitted = submit_batch(db, study=name, raw_sets=thesis_sets())
    claim = claim_jobs(db, job_ids=submitted.job_ids, settings=settings, worker="w:1")
    finish_jobs(db, claim=claim, evaluations=evaluations_for(db, name, claim))
    assert study_status(db, study=name)["being_logged"] == 3
    info = study_status(db, study=name, workers_log=False)
    assert (info["not_in_mlflow"], info["being_logged"]) == (3, 0)
