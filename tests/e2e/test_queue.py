"""The pipeline on the real PostgreSQL and Redis with real Celery worker processes (no eager mode)."""

from __future__ import annotations

import json
import time

import pytest

from prefeval.demonstrations import parse_demonstration_sets
from tests.e2e.same_answer import assert_identical, in_process, stored
from tests.pipeline import write_sets
from tests.samples import THESIS, row_counts, thesis_sets

pytestmark = pytest.mark.slow


def test_two_workers_finish_every_job_exactly_once(pipeline, tmp_path):
    p = pipeline(upgrade_by_cli=True, PREFEVAL_CHUNK_SIZE=3)
    p.start_worker(), p.start_worker()  # after the upgrade (they check the schema), while the study is made
    p.invoke("study", "create", str(THESIS / "study.yaml"))
    p.wait_ready()
    sets = thesis_sets(copies=8)  # 24 participants, 8 messages of 3
    batch_file = write_sets(tmp_path / "batch.jsonl", sets)
    out = p.invoke("submit", "thesis-sample", str(batch_file), "--wait").stdout
    assert "24 job(s), 24 new" in out
    jobs = p.jobs()
    assert len(jobs) == 24 and {j.state for j in jobs} == {"succeeded"}
    assert all(j.attempts == 1 for j in jobs), "no job ran twice"
    assert sorted(p.evaluations_per_set().values()) == [1] * 24
    assert len({j.worker for j in jobs}) >= 2, "both workers took jobs"
    rows = [json.loads(line) for line in p.invoke("results", "thesis-sample", "--format", "jsonl").stdout.splitlines()]
    verdicts = {r["participant"].split("-", 1)[1]: r["verdict"] for r in rows}
    assert verdicts == {"P01-adaptable": "adaptable", "P02-unadaptable": "unadaptable", "P03-optimal": "adaptable"}
    # One answer on every path: workers learning in chunks of 3 stored what one evaluate call of
    # all 24 computes, bit for bit.
    assert_identical(stored(p.db), in_process(sets))

    # The same batch again: the same jobs, nothing new, nothing run again.
    counts = row_counts(p.db)
    again = p.invoke("submit", "thesis-sample", str(batch_file)).stdout
    assert "24 job(s), 0 new, 24 already submitted" in again
    assert row_counts(p.db) == counts

    # A batch with one bad trajectory is refused whole, naming it, and changes nothing.
    bad = parse_demonstration_sets(
        {
            "participant": "late-1",
            "trajectories": [
                {"actions": ["Down", "Up", "Right", "Left"]},
                {"actions": ["Down", "Up", "Right", "Sideways"]},
            ],
        }
    )
    bad_file = write_sets(tmp_path / "bad.jsonl", thesis_sets("N", copies=2) + bad)
    refused = p.cli("submit", "thesis-sample", str(bad_file), check=False)
    assert refused.returncode == 1
    assert "participant late-1, trajectory 2, step 4: unknown action 'Sideways'" in refused.stderr
    assert "Traceback" not in refused.stderr
    time.sleep(1.0)
    assert row_counts(p.db) == counts


def test_a_worker_killed_mid_job_the_job_still_finishes_once(pipeline, tmp_path):
    # A long IRL run (no early stop), so that the worker is surely killed in the middle of it
    # (it is killed just past 5 %: 1500 iterations leave seconds of margin on a loaded machine).
    study = tmp_path / "slow.yaml"
    study.write_text(
        f"name: slow\nenvironment: {THESIS / 'environment.yaml'}\nreward_observability: full\n"
        "irl: {iterations: 1500, tolerance: 0.0}\n"
    )
    p = pipeline()
    first = p.start_worker()  # it starts up while the study is made
    p.invoke("study", "create", str(study))
    p.wait_ready()
    sets = thesis_sets()[:1]
    p.invoke("submit", "slow", str(write_sets(tmp_path / "one.jsonl", sets)))
    job = p.wait_for(
        lambda: next((j for j in p.jobs() if j.state == "running" and j.progress > 0.05), None), 120, "the job to run"
    )
    assert job.attempts == 1
    second = p.start_worker()  # started now, so the first worker surely holds the job
    p.kill_worker(first)  # the whole worker: main process and pool process
    p.wait_ready()
    done = p.wait_for(lambda: next((j for j in p.jobs() if j.state == "succeeded"), None), 240, "the job to finish")
    assert done.attempts == 2 and done.worker != job.worker
    assert p.evaluations_per_set() == {done.demonstration_set_id: 1}
    assert second.poll() is None
