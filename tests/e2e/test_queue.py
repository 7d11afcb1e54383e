"""The pipeline on the real PostgreSQL and Redis with real Celery worker processes (no eager mode)."""

from __future__ import annotations

import dataclasses
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from sqlalchemy import func, select

from prefeval.demonstrations import parse_demonstration_sets
from service.db import Database
from service.models import EvaluationRow, Job
from tests.conftest import ROOT, THESIS, make_settings
from tests.service.test_jobs import row_counts, thesis_sets

pytestmark = pytest.mark.slow


class Pipeline:
    """The environment of one test: a fresh database, a Redis db, a queue of its own, and workers."""

    def __init__(self, tmp_path: Path, postgres_url: str, redis_url: str, **overrides):
        self.tmp_path = tmp_path
        self.settings, self.environ = make_settings(
            tmp_path, PREFEVAL_DATABASE_URL=postgres_url, PREFEVAL_BROKER_URL=redis_url,
            PREFEVAL_SWEEP_SECONDS=1, PREFEVAL_LEASE_SECONDS=4, PREFEVAL_REQUEUE_AFTER_SECONDS=5, **overrides,
        )
        self.env = {k: v for k, v in os.environ.items() if not k.startswith(("PREFEVAL_", "MLFLOW_"))}
        self.env.update(self.environ, PYTHONPATH=str(ROOT))
        self.workers: list[tuple[subprocess.Popen, Path]] = []
        self.db = Database(self.settings)

    def cli(self, *args: str, check: bool = True) -> subprocess.CompletedProcess:
        result = subprocess.run(
            [sys.executable, "-m", "cli.main", *args], env=self.env, cwd=self.tmp_path,
            capture_output=True, text=True, timeout=300,
        )
        if check:
            assert result.returncode == 0, result.stdout + result.stderr
        return result

    def start_worker(self) -> subprocess.Popen:
        log = self.tmp_path / f"worker-{len(self.workers)}.log"
        process = subprocess.Popen(
            [sys.executable, "-m", "cli.main", "worker", "--concurrency", "1"], env=self.env, cwd=self.tmp_path,
            stdout=log.open("w"), stderr=subprocess.STDOUT, start_new_session=True,  # its own group, to kill whole
        )
        self.workers.append((process, log))
        return process

    def wait_ready(self, timeout: float = 90) -> None:
        deadline = time.monotonic() + timeout
        for process, log in self.workers:
            while " ready." not in log.read_text():
                assert process.poll() is None, log.read_text()
                assert time.monotonic() < deadline, log.read_text()
                time.sleep(0.2)

    def wait_for(self, condition, timeout: float, what: str):
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            value = condition()
            if value:
                return value
            time.sleep(0.25)
        logs = "\n".join(log.read_text()[-3000:] for _, log in self.workers)
        raise AssertionError(f"timed out waiting for {what}\n{logs}")

    def jobs(self) -> list[Job]:
        with self.db.reading() as session:
            return session.scalars(select(Job).order_by(Job.id)).all()

    def evaluations_per_set(self) -> dict[int, int]:
        with self.db.reading() as session:
            return dict(
                session.execute(
                    select(EvaluationRow.demonstration_set_id, func.count()).group_by(EvaluationRow.demonstration_set_id)
                ).all()
            )

    def stop(self) -> None:
        for process, _ in self.workers:
            if process.poll() is None:
                os.killpg(process.pid, signal.SIGTERM)
        for process, _ in self.workers:
            try:
                process.wait(timeout=20)
            except subprocess.TimeoutExpired:
                os.killpg(process.pid, signal.SIGKILL)
                process.wait()
        self.db.dispose()


@pytest.fixture
def pipeline(tmp_path, postgres_url, redis_url):
    made = []

    def make(**overrides) -> Pipeline:
        p = Pipeline(tmp_path, postgres_url, redis_url, **overrides)
        p.cli("db", "upgrade")
        made.append(p)
        return p

    yield make
    for p in made:
        p.stop()


def write_sets(path: Path, sets) -> Path:
    path.write_text("\n".join(json.dumps(s.to_json()) for s in sets) + "\n")
    return path


def test_two_workers_finish_every_job_exactly_once(pipeline, tmp_path):
    p = pipeline(PREFEVAL_CHUNK_SIZE=3)
    p.cli("study", "create", str(THESIS / "study.yaml"))
    p.start_worker(), p.start_worker()
    p.wait_ready()
    sets = thesis_sets(copies=8)  # 24 participants, 8 messages of 3
    batch_file = write_sets(tmp_path / "batch.jsonl", sets)
    out = p.cli("submit", "thesis-sample", str(batch_file), "--wait").stdout
    assert "24 job(s), 24 new" in out
    jobs = p.jobs()
    assert len(jobs) == 24 and {j.state for j in jobs} == {"succeeded"}
    assert all(j.attempts == 1 for j in jobs), "no job ran twice"
    assert sorted(p.evaluations_per_set().values()) == [1] * 24
    assert len({j.worker for j in jobs}) >= 2, "both workers took jobs"
    rows = [json.loads(line) for line in p.cli("results", "thesis-sample", "--format", "json").stdout.splitlines()]
    verdicts = {r["participant"].split("-", 1)[1]: r["verdict"] for r in rows}
    assert verdicts == {"P01-adaptable": "adaptable", "P02-unadaptable": "unadaptable", "P03-optimal": "adaptable"}

    # The same batch again: the same jobs, nothing new, nothing run again.
    counts = row_counts(p.db)
    again = p.cli("submit", "thesis-sample", str(batch_file)).stdout
    assert "24 job(s), 0 new, 24 already submitted" in again
    assert row_counts(p.db) == counts

    # A batch with one bad trajectory is refused whole, naming it, and changes nothing.
    bad = parse_demonstration_sets(
        {"participant": "late-1", "trajectories": [{"actions": ["Down", "Up", "Right", "Left"]}, {"actions": ["Down", "Up", "Right", "Sideways"]}]}
    )
    bad_file = write_sets(tmp_path / "bad.jsonl", thesis_sets("N", copies=2) + bad)
    refused = p.cli("submit", "thesis-sample", str(bad_file), check=False)
    assert refused.returncode == 1
    assert "participant late-1, trajectory 2, step 4: unknown action 'Sideways'" in refused.stderr
    assert "Traceback" not in refused.stderr
    time.sleep(1.0)
    assert row_counts(p.db) == counts


def test_a_worker_killed_mid_job_the_job_still_finishes_once(pipeline, tmp_path):
    # A long IRL run (no early stop), so that the worker is surely killed in the middle of it.
    study = tmp_path / "slow.yaml"
    study.write_text(
        f"name: slow\nenvironment: {THESIS / 'environment.yaml'}\nreward_observability: full\n"
        "irl: {iterations: 3000, tolerance: 0.0}\n"
    )
    p = pipeline()
    p.cli("study", "create", str(study))
    first = p.start_worker()
    p.wait_ready()
    sets = thesis_sets()[:1]
    p.cli("submit", "slow", str(write_sets(tmp_path / "one.jsonl", sets)))
    job = p.wait_for(lambda: next((j for j in p.jobs() if j.state == "running" and j.progress > 0.05), None), 120, "the job to run")
    assert job.attempts == 1
    second = p.start_worker()  # started now, so the first worker surely holds the job
    os.killpg(first.pid, signal.SIGKILL)  # the whole worker: main process and pool process
    first.wait()
    p.wait_ready()
    done = p.wait_for(lambda: next((j for j in p.jobs() if j.state == "succeeded"), None), 240, "the job to finish")
    assert done.attempts == 2 and done.worker != job.worker
    assert p.evaluations_per_set() == {done.demonstration_set_id: 1}
    assert second.poll() is None
