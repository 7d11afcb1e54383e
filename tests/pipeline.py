"""The whole pipeline as real processes, for end-to-end and fault tests.

``Pipeline`` is one test's environment: a fresh PostgreSQL database, a broker, a Celery queue
of its own, ``prefeval`` commands run as subprocesses and real ``prefeval worker`` processes
(no eager mode), each in a process group of its own so that a test can kill it whole.
"""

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

from service.db import Database
from service.models import EvaluationRow, Job
from tests.conftest import ROOT, make_settings


class Pipeline:
    """The environment of one test: a fresh database, a Redis db, a queue of its own, and workers.

    ``overrides`` are environment variables for every command and worker; they may replace
    the database URL (a proxy in front of PostgreSQL, say), while ``db`` always reads the
    database directly, so that a test can look at it whatever it does to the path to it.
    """

    def __init__(self, tmp_path: Path, postgres_url: str, redis_url: str, **overrides):
        self.tmp_path = tmp_path
        environ = {
            "PREFEVAL_DATABASE_URL": postgres_url, "PREFEVAL_BROKER_URL": redis_url,
            "PREFEVAL_SWEEP_SECONDS": 1, "PREFEVAL_LEASE_SECONDS": 4, "PREFEVAL_REQUEUE_AFTER_SECONDS": 5,
        }
        environ.update(overrides)
        self.settings, self.environ = make_settings(tmp_path, **environ)
        self.env = {k: v for k, v in os.environ.items() if not k.startswith(("PREFEVAL_", "MLFLOW_"))}
        self.env.update(self.environ, PYTHONPATH=str(ROOT), MLFLOW_DISABLE_TELEMETRY="true")
        self.workers: list[tuple[subprocess.Popen, Path]] = []
        self.db = Database(dataclasses.replace(self.settings, database_url=postgres_url))

    def cli(self, *args: str, check: bool = True, timeout: float = 300) -> subprocess.CompletedProcess:
        result = subprocess.run(
            [sys.executable, "-m", "cli.main", *args], env=self.env, cwd=self.tmp_path,
            capture_output=True, text=True, timeout=timeout,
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

    def log_of(self, process: subprocess.Popen) -> str:
        return next(log for p, log in self.workers if p is process).read_text()

    def wait_ready(self, timeout: float = 90) -> None:
        """Every worker still running has said it is ready."""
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
        logs = "\n".join(f"--- {log.name}\n" + log.read_text()[-3000:] for _, log in self.workers)
        raise AssertionError(f"timed out waiting for {what}\njobs: {self.job_states()}\n{logs}")

    def wait_all_finished(self, n_jobs: int, timeout: float) -> list[Job]:
        """Waits until the database holds ``n_jobs`` jobs, every one succeeded or failed."""
        def finished():
            jobs = self.jobs()
            return jobs if len(jobs) == n_jobs and all(j.state in ("succeeded", "failed") for j in jobs) else None

        return self.wait_for(finished, timeout, f"all {n_jobs} jobs to finish")

    def wait_in_mlflow(self, n_evaluations: int, timeout: float = 60) -> None:
        """Waits until ``n_evaluations`` evaluations are stored and marked logged to MLflow.

        A job is ``succeeded`` at the SQL commit; its worker logs it to MLflow after that.
        """
        def logged():
            with self.db.reading() as session:
                flags = session.scalars(select(EvaluationRow.in_mlflow)).all()
            return len(flags) == n_evaluations and all(flags)

        self.wait_for(logged, timeout, f"{n_evaluations} evaluations logged to MLflow")

    def jobs(self) -> list[Job]:
        with self.db.reading() as session:
            return session.scalars(select(Job).order_by(Job.id)).all()

    def job_states(self) -> list[tuple[int, str, int, str | None]]:
        return [(j.id, j.state, j.attempts, j.worker) for j in self.jobs()]

    def evaluations_per_set(self) -> dict[int, int]:
        with self.db.reading() as session:
            return dict(
                session.execute(
                    select(EvaluationRow.demonstration_set_id, func.count()).group_by(EvaluationRow.demonstration_set_id)
                ).all()
            )

    def results(self, study: str) -> list[dict]:
        """``prefeval results STUDY --format json``, one dict per evaluation."""
        out = self.cli("results", study, "--format", "json").stdout
        return [json.loads(line) for line in out.splitlines() if line.strip()]

    def stored_results(self, study: str) -> list[dict]:
        """What ``prefeval results STUDY --format json`` prints, read in this process."""
        from service.jobs import study_results

        return study_results(self.db, study=study)

    def kill_worker(self, process: subprocess.Popen, sig: int = signal.SIGKILL) -> None:
        """Signal the worker's whole process group (main process and pool processes)."""
        os.killpg(process.pid, sig)
        process.wait(timeout=30)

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
            try:  # pool processes left behind by a worker killed outright
                os.killpg(process.pid, signal.SIGKILL)
            except (ProcessLookupError, PermissionError):
                pass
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
