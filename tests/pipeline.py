"""The whole pipeline as real processes, for end-to-end and fault tests.

``Pipeline`` is one test's environment: a fresh PostgreSQL database, a broker, a Celery queue
of its own, ``prefeval`` commands run as subprocesses and real ``prefeval worker`` processes
(no eager mode, tests/harness.py), each in a process group of its own so that a test can kill
it whole.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
from collections.abc import Sequence
from pathlib import Path

from sqlalchemy import func, select

from service.store.db import Database
from service.store.models import EvaluationRow, Job
from tests.harness import Worker, command_environment, wait_for
from tests.samples import make_settings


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
        self.env = command_environment(self.environ)
        self.workers: list[Worker] = []
        self.db = Database(self.settings.replace(database_url=postgres_url))

    def cli(self, *args: str, check: bool = True, timeout: float = 300) -> subprocess.CompletedProcess:
        result = subprocess.run(
            [sys.executable, "-m", "cli.main", *args], env=self.env, cwd=self.tmp_path,
            capture_output=True, text=True, timeout=timeout,
        )
        if check:
            assert result.returncode == 0, result.stdout + result.stderr
        return result

    def invoke(self, *args: str, check: bool = True) -> subprocess.CompletedProcess:
        """``prefeval ARGS`` in this process (click's CliRunner) with the commands' environment
        and folder: what ``cli`` does without an interpreter's start-up and imports each time.
        For what a command prints or stores; where its exit as a process is what is checked
        (exit code, one-line error), use ``cli``: here errors are raised, not printed.
        """
        from click.testing import CliRunner

        from cli.main import cli

        env: dict[str, str | None] = {k: None for k in os.environ if k.startswith(("PREFEVAL_", "MLFLOW_"))}
        env.update(self.environ, MLFLOW_DISABLE_TELEMETRY="true")
        saved = dict(os.environ)  # commands set variables of their own (MLflow's timeouts): none outlive it
        try:
            with contextlib.chdir(self.tmp_path):
                result = CliRunner().invoke(cli, list(args), env=env, catch_exceptions=False)
        finally:
            os.environ.clear()
            os.environ.update(saved)
        if check:
            assert result.exit_code == 0, result.stdout + result.stderr
        return subprocess.CompletedProcess(["prefeval", *args], result.exit_code, result.stdout, result.stderr)

    def start_worker(self, prefix: Sequence[str] = (), **overrides) -> Worker:
        """A worker with this pipeline's environment plus ``overrides``, its command after ``prefix``."""
        env = {**self.env, **{k: str(v) for k, v in overrides.items()}}
        log = self.tmp_path / f"worker-{len(self.workers)}.log"
        worker = Worker(env=env, cwd=self.tmp_path, log=log, prefix=prefix)
        self.workers.append(worker.start())
        return worker

    def log_of(self, worker: Worker) -> str:
        return worker.text()

    def wait_ready(self, timeout: float = 90) -> None:
        """Every worker still running has said it is ready."""
        for worker in self.workers:
            if worker.running:
                worker.wait_ready(timeout)

    def wait_for(self, condition, timeout: float, what: str):
        return wait_for(condition, timeout=timeout, what=what, describe=self._describe)

    def _describe(self) -> str:
        logs = "\n".join(f"--- {w.log.name}\n" + w.text()[-3000:] for w in self.workers)
        return f"jobs: {self.job_states()}\n{logs}"

    def wait_all_finished(self, n_jobs: int, timeout: float) -> list[Job]:
        """Waits until the database holds ``n_jobs`` jobs, every one succeeded or failed."""
        def finished():
            jobs = self.jobs()
            done = len(jobs) == n_jobs and all(j.state in ("succeeded", "failed") for j in jobs)
            return jobs if done else None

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
                    select(EvaluationRow.demonstration_set_id, func.count())
                    .group_by(EvaluationRow.demonstration_set_id)
                ).all()
            )

    def results(self, study: str) -> list[dict]:
        """``prefeval results STUDY --format jsonl``, one dict per evaluation."""
        out = self.invoke("results", study, "--format", "jsonl").stdout
        return [json.loads(line) for line in out.splitlines() if line.strip()]

    def stored_results(self, study: str) -> list[dict]:
        """What ``prefeval results STUDY --format json`` prints, read in this process."""
        from service.read.queries import study_results

        return study_results(self.db, study=study)

    def kill_worker(self, worker: Worker, sig: int = signal.SIGKILL) -> None:
        """Signal the worker's whole process group (main process and pool processes)."""
        worker.signal(sig)
        worker.wait(timeout=30)

    def stop(self) -> None:
        """Kills every worker: the test is over, and a warm shutdown would wait for its task."""
        for worker in self.workers:  # all groups at once, then reap each
            worker.signal(signal.SIGKILL)
        for worker in self.workers:
            worker.kill()
        self.db.dispose()


def write_sets(path: Path, sets) -> Path:
    path.write_text("\n".join(json.dumps(s.to_json()) for s in sets) + "\n")
    return path
