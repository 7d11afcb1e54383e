"""Studies, batches and the job lifecycle in SQL, on SQLite and on the real PostgreSQL."""

from __future__ import annotations

import dataclasses

import pytest
from sqlalchemy import func, select

from prefeval.demonstrations import DemonstrationError, parse_demonstration_sets
from service.errors import Conflict, NotFound, StudyFileError
from service.jobs import (
    claim_jobs,
    finish_jobs,
    jobs_to_republish,
    release_jobs,
    submit_batch,
)
from service.read.queries import study_results
from service.store.models import EvaluationRow, Job, Participant
from service.studies import create_study, load_study_file, mdp_of, parse_study, solution_of
from tests.samples import STUDY_FILE, THESIS, evaluations_for, row_counts, thesis_sets


def test_study_is_stored_with_its_solution_once(store):
    _settings, db = store
    definition = load_study_file(STUDY_FILE)
    first, created = create_study(db, definition)
    again, created_again = create_study(db, definition)
    assert created and not created_again and first.id == again.id
    with db.reading() as session:
        row = session.get(type(first), first.id)
        assert row.solution.optimal_return == 150 and row.solution.least_ideal_return == 115
        assert row.solution.has_ties
        mdp = mdp_of(row.environment)
        solution = solution_of(row.solution)
    assert solution.optimal.best.shape == (mdp.horizon, mdp.n_states, mdp.n_actions, 1)
    # Another study on the same environment shares the environment row and its solution.
    other = dataclasses.replace(definition, name="second")
    second, _ = create_study(db, other)
    assert second.environment_id == first.environment_id and second.solution_id == first.solution_id


def test_a_taken_name_with_another_definition_is_a_conflict(store):
    _settings, db = store
    definition = load_study_file(STUDY_FILE)
    create_study(db, definition)
    changed = parse_study(
        {"name": definition.name, "environment": definition.environment_spec, "reward_observability": "unknown"}
    )
    with pytest.raises(Conflict, match="already exists"):
        create_study(db, changed)


def test_study_file_errors_name_the_file_and_the_key(tmp_path):
    path = tmp_path / "bad.yaml"
    path.write_text("name: x\nenvironment: nowhere.yaml\nreward_observability: full\n")
    with pytest.raises(StudyFileError, match=r"bad.yaml: .*nowhere.yaml"):
        load_study_file(path)
    path.write_text("name: x\nenvironment: nowhere.yaml\n")
    with pytest.raises(StudyFileError, match="missing 'reward_observability'"):
        load_study_file(path)
    path.write_text(f"name: x\nenvironment: {THESIS / 'environment.yaml'}\nreward_observability: sometimes\n")
    with pytest.raises(StudyFileError, match="reward_observability"):
        load_study_file(path)


def test_same_batch_sent_again_is_the_same_jobs(study):
    _settings, db, name = study
    sets = thesis_sets(copies=2)
    first = submit_batch(db, study=name, raw_sets=sets)
    assert len(first.new_job_ids) == 6 and first.job_ids == first.new_job_ids
    counts = row_counts(db)
    again = submit_batch(db, study=name, raw_sets=list(reversed(sets)))
    assert again.batch_id == first.batch_id and again.new_job_ids == []
    assert sorted(again.job_ids) == sorted(first.job_ids)
    assert row_counts(db) == counts
    # A batch that overlaps: only the new set becomes a job, in a batch of its own.
    extra = thesis_sets(prefix="Q")[:1]
    overlap = submit_batch(db, study=name, raw_sets=sets[:2] + extra)
    assert overlap.batch_id != first.batch_id and len(overlap.new_job_ids) == 1
    assert overlap.job_ids[:2] == first.job_ids[:2]



def test_a_participants_next_set_merges_into_its_stored_metadata(study):
    """The submit reads the participants it finds in the same round trip as the batch and its
    sets (metadata as JSON text there): a later set of the same participant updates the stored
    metadata key by key, and a set with the same values writes nothing."""
    _settings, db, name = study
    first, second, third = (
        dataclasses.replace(s, participant="M1", metadata=m)
        for s, m in zip(thesis_sets(), ({"group": "a", "note": "é \u2603", "n": [1, 2]}, {"age": 31}, {"group": "b"}))
    )
    submit_batch(db, study=name, raw_sets=[first])
    submit_batch(db, study=name, raw_sets=[second])
    assert _metadata(db) == {"group": "a", "note": "é \u2603", "n": [1, 2], "age": 31}
    submit_batch(db, study=name, raw_sets=[third])
    merged = {"group": "b", "note": "é \u2603", "n": [1, 2], "age": 31}
    assert _metadata(db) == merged
    again = submit_batch(db, study=name, raw_sets=[second])  # stored: the same job, nothing merged back
    assert again.new_job_ids == [] and _metadata(db) == merged
    assert row_counts(db)["participants"] == 1


def _metadata(db) -> dict:
    with db.reading() as session:
        return session.scalars(select(Participant.metadata_)).one()

def test_a_bad_batch_is_refused_whole_and_writes_nothing(study):
    _settings, db, name = study
    good = thesis_sets(copies=3)
    bad = parse_demonstration_sets(
        {
            "participant": "B7",
            "trajectories": [{"actions": ["Down", "Up"]}, {"actions": ["Down", "Jump", "Right", "Left"]}],
        }
    )
    before = row_counts(db)
    with pytest.raises(DemonstrationError) as error:
        submit_batch(db, study=name, raw_sets=good + bad)
    message = str(error.value)
    assert "participant B7, trajectory 2, step 2" in message and "Jump" in message
    assert "participant B7, trajectory 1" in message  # every problem is listed, not only the first
    assert row_counts(db) == before


def test_unknown_study_is_not_found(store):
    _settings, db = store
    with pytest.raises(NotFound, match="no study named 'nope'"):
        submit_batch(db, study="nope", raw_sets=thesis_sets())


def test_claim_lease_and_exactly_one_evaluation(study, clock):
    settings, db, name = study
    settings = settings.replace(lease_seconds=0.5)
    submitted = submit_batch(db, study=name, raw_sets=thesis_sets())
    first = claim_jobs(db, job_ids=submitted.job_ids, settings=settings, worker="elsewhere:1")
    assert [j.job_id for j in first.jobs] == submitted.job_ids
    # A redelivered message finds the jobs held: nothing to do while the lease runs.
    assert claim_jobs(db, job_ids=submitted.job_ids, settings=settings, worker="elsewhere:2").jobs == []
    clock.advance(0.6)
    second = claim_jobs(db, job_ids=submitted.job_ids, settings=settings, worker="elsewhere:2")
    assert len(second.jobs) == 3 and second.token != first.token
    evaluations = evaluations_for(db, name, second)
    # The first holder comes back late: its lease was taken over, so it stores nothing.
    assert finish_jobs(db, claim=first, evaluations=evaluations) == []
    ids = finish_jobs(db, claim=second, evaluations=evaluations)
    assert len(ids) == 3
    assert finish_jobs(db, claim=second, evaluations=evaluations) == []  # a second finish neither
    with db.reading() as session:
        jobs = session.scalars(select(Job).order_by(Job.id)).all()
        assert [(j.state, j.attempts) for j in jobs] == [("succeeded", 2)] * 3
        assert session.scalar(select(func.count()).select_from(EvaluationRow)) == 3
    rows = study_results(db, study=name)
    assert [r["verdict"] for r in rows] == [e.verdict for e in evaluations]
    assert [r["alpha"] for r in rows] == pytest.approx([e.alpha for e in evaluations])


def test_a_job_past_its_attempt_cap_fails_with_the_reason(study, clock):
    settings, db, name = study
    settings = settings.replace(lease_seconds=0.2, max_attempts=2)
    job_ids = submit_batch(db, study=name, raw_sets=thesis_sets()[:1]).job_ids
    for _ in range(2):
        assert len(claim_jobs(db, job_ids=job_ids, settings=settings, worker="gone:1").jobs) == 1
        clock.advance(0.3)  # the worker dies: its lease runs out
    third = claim_jobs(db, job_ids=job_ids, settings=settings)
    assert third.jobs == [] and third.failed == job_ids
    with db.reading() as session:
        job = session.get(Job, job_ids[0])
        assert job.state == "failed" and job.attempts == 2
        assert "gave up after 2 attempt(s)" in job.error and "worker was lost" in job.error


def test_a_released_job_is_queued_again_under_the_cap_then_failed(study):
    settings, db, name = study
    settings = settings.replace(max_attempts=2)
    job_ids = submit_batch(db, study=name, raw_sets=thesis_sets()[:1]).job_ids
    claim = claim_jobs(db, job_ids=job_ids, settings=settings)
    assert release_jobs(db, claim=claim, job_ids=job_ids, error="diverged", settings=settings) == (job_ids, [])
    claim = claim_jobs(db, job_ids=job_ids, settings=settings)
    assert release_jobs(db, claim=claim, job_ids=job_ids, error="diverged", settings=settings) == ([], job_ids)
    with db.reading() as session:
        job = session.get(Job, job_ids[0])
        assert (job.state, job.attempts) == ("failed", 2) and job.error == "failed after 2 attempt(s): diverged"


def test_sweep_republishes_an_expired_lease_once_and_stale_queued_jobs(study, clock):
    settings, db, name = study
    settings = settings.replace(lease_seconds=0.2, requeue_after_seconds=0.2)
    running = submit_batch(db, study=name, raw_sets=thesis_sets("R")[:1]).job_ids
    queued = submit_batch(db, study=name, raw_sets=thesis_sets("W")[:2]).job_ids
    from service.jobs import mark_published

    mark_published(db, running + queued)
    claim_jobs(db, job_ids=running, settings=settings, worker="gone:1")
    assert jobs_to_republish(db, settings=settings, queued="stale") == []  # nothing is late yet
    clock.advance(0.3)
    assert jobs_to_republish(db, settings=settings, queued="unpublished") == [(1, running)]
    assert jobs_to_republish(db, settings=settings, queued="unpublished") == []  # once per expiry
    assert jobs_to_republish(db, settings=settings, queued="stale") == [(1, queued)]


def test_a_claim_fills_its_chunk_with_other_queued_jobs_of_the_study(study):
    settings, db, name = study
    settings = settings.replace(chunk_size=4)
    ids = submit_batch(db, study=name, raw_sets=thesis_sets(copies=2)).job_ids  # 6 jobs
    alone = claim_jobs(db, job_ids=ids[5:], settings=settings, fill=False)
    assert [j.job_id for j in alone.jobs] == ids[5:]
    filled = claim_jobs(db, job_ids=ids[2:3], settings=settings, fill=True)
    # The message's own job first, then the oldest queued ones, up to the chunk size.
    assert sorted(j.job_id for j in filled.jobs) == sorted([ids[2], ids[0], ids[1], ids[3]])
    assert claim_jobs(db, job_ids=ids[:1], settings=settings, fill=True).jobs == []  # taken: nothing to do
    rest = claim_jobs(db, job_ids=ids[4:5], settings=settings, fill=True)
    assert [j.job_id for j in rest.jobs] == [ids[4]]


def test_the_embedded_mode_finds_the_task_without_anyone_importing_workers(tmp_path):
    """The queue's app names its task modules; nothing imports workers.tasks first."""
    import subprocess
    import sys

    from tests.samples import ROOT

    script = (
        "import sys\n"
        "from service.queue import embedded_task\n"
        "assert 'workers.tasks' not in sys.modules\n"
        "print(embedded_task().name)\n"
    )
    result = subprocess.run([sys.executable, "-c", script], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "prefeval.evaluate_jobs"
