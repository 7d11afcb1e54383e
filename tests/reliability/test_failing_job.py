"""Fault 5: one participant's evaluation raises inside the worker.

The batch is submitted (and checked) while no worker runs; then that participant's stored
demonstration set is corrupted in SQL, so that the worker, and only the worker, meets an
action the environment does not have. The whole batch is one chunk: the chunk fails, is split
with the attempt given back, each job is tried alone, and only the corrupted one fails, after
PREFEVAL_MAX_ATTEMPTS attempts, with its reason in ``prefeval status``.
"""

from __future__ import annotations

import copy

import pytest
from sqlalchemy import select

from service.store.models import DemonstrationSetRow, Participant
from tests.pipeline import write_sets
from tests.reliability.helpers import assert_one_run_each, study_file
from tests.samples import thesis_sets

pytestmark = pytest.mark.slow

MAX_ATTEMPTS = 2


def test_one_failing_evaluation_fails_alone_and_the_rest_of_its_chunk_succeeds(pipeline, mlflow_server, tmp_path):
    p = pipeline(PREFEVAL_CHUNK_SIZE=16, PREFEVAL_MAX_ATTEMPTS=MAX_ATTEMPTS)
    study = "failing-job"
    p.invoke("study", "create", str(study_file(tmp_path, study)))
    sets = thesis_sets(copies=2)  # 6 participants
    out = p.invoke("submit", study, str(write_sets(tmp_path / "batch.jsonl", sets))).stdout
    assert "6 job(s), 6 new" in out
    import redis

    broker = redis.Redis.from_url(p.settings.broker_url)
    assert broker.llen(p.settings.queue) == 1, "the whole batch is one chunk, one message"
    broker.close()

    victim = "P1-P02-unadaptable"
    with p.db.transaction() as session:
        row = session.scalar(
            select(DemonstrationSetRow).join(Participant, Participant.id == DemonstrationSetRow.participant_id)
            .where(Participant.external_id == victim)
        )
        content = copy.deepcopy(row.content)
        content["trajectories"][0]["actions"][2] = "Jump"
        row.content = content
        row.resolved = None  # as a set stored before migration 0007: the worker resolves its JSON
        victim_set = row.id

    p.start_worker()
    p.wait_ready()
    jobs = p.wait_all_finished(len(sets), timeout=120)

    failed = [j for j in jobs if j.state == "failed"]
    assert [j.demonstration_set_id for j in failed] == [victim_set], p.job_states()
    job = failed[0]
    assert 1 <= job.attempts <= MAX_ATTEMPTS
    assert job.attempts == MAX_ATTEMPTS, "a failure inside the evaluation is retried up to the cap"
    assert f"failed after {MAX_ATTEMPTS} attempt(s)" in job.error and "unknown action 'Jump'" in job.error
    others = [j for j in jobs if j is not job]
    assert [j.state for j in others] == ["succeeded"] * 5
    assert [j.attempts for j in others] == [1] * 5, "the split gives the chunk's attempt back"
    per_set = p.evaluations_per_set()
    assert victim_set not in per_set
    assert sorted(per_set) == sorted(j.demonstration_set_id for j in others) and set(per_set.values()) == {1}

    status = p.invoke("status", study).stdout
    assert "succeeded 5, failed 1" in status
    line = next(line for line in status.splitlines() if line.strip().startswith("failed"))
    assert f"job {job.id} {victim}: failed after {MAX_ATTEMPTS} attempt(s):" in line
    assert "unknown action 'Jump'" in status
    p.wait_in_mlflow(5)
    assert_one_run_each(mlflow_server, study, p.stored_results(study))
