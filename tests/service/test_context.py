"""The context each entry point builds (service.context): the worker's from its environment,
the embedded mode's passed to the task it runs, and two of them in one process kept apart."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest
from sqlalchemy import func, select

from service.context import Context
from service.store.models import EvaluationRow, Job
from tests.harness import command_environment
from tests.samples import ROOT, make_settings, thesis_sets


def context_in(folder, templates, **overrides) -> Context:
    folder.mkdir()
    url = templates.sqlite(folder / "prefeval.db", with_study=True)
    return Context.of(make_settings(folder, PREFEVAL_DATABASE_URL=url, **overrides)[0])


def counts(context: Context) -> tuple[int, int]:
    """(succeeded jobs, evaluations) in the context's database."""
    with context.database.reading() as session:
        succeeded = session.scalar(select(func.count()).select_from(Job).where(Job.state == "succeeded"))
        return succeeded or 0, session.scalar(select(func.count()).select_from(EvaluationRow)) or 0


def test_two_contexts_in_one_process_keep_to_their_own_settings(tmp_path, templates, monkeypatch):
    """While A's first chunk learns, B takes a batch (another request of the same process): A's
    next chunk still runs on A. With the settings on the Celery app it ran on B's, the last set."""
    from service import running
    from service.queue import app
    from service.submission import submit_and_publish
    from workers import tasks

    a = context_in(tmp_path / "a", templates, PREFEVAL_CHUNK_SIZE="1", PREFEVAL_DEVICE="cpu")
    b = context_in(tmp_path / "b", templates, PREFEVAL_DEVICE="auto")
    chunks, devices = [], []
    real_jobs, real_evaluate = tasks.evaluate_jobs, running.evaluate

    def evaluate_jobs(context, job_ids, **kwargs):
        chunks.append((context, list(job_ids)))
        return real_jobs(context, job_ids, **kwargs)

    def evaluate(**kwargs):
        devices.append(kwargs["auto_device"])
        if len(devices) == 1:
            submit_and_publish(b, study="thesis-sample", raw_sets=thesis_sets("B")[:1])
        return real_evaluate(**kwargs)

    monkeypatch.setattr(tasks, "evaluate_jobs", evaluate_jobs)
    monkeypatch.setattr(running, "evaluate", evaluate)
    try:
        submitted = submit_and_publish(a, study="thesis-sample", raw_sets=thesis_sets("A")[:2])
        assert [c for c, _ in chunks] == [a, b, a]
        assert [ids for c, ids in chunks if c is a] == [[i] for i in submitted.job_ids]  # A's chunk size, 1
        assert devices == ["cpu", "auto", "cpu"]  # each chunk's PREFEVAL_DEVICE is its context's
        assert counts(a) == (2, 2) and counts(b) == (1, 1)
        assert "prefeval_settings" not in app.conf
    finally:
        a.database.dispose()
        b.database.dispose()


def test_a_worker_runs_on_the_context_of_the_environment_it_started_with(tmp_path):
    """A task taken from a message runs on the worker process's context: built from its
    environment once, whatever the environment says later or a message carries."""
    url = f"sqlite:///{tmp_path / 'worker.db'}"
    script = (
        "import json, os\n"
        "from workers import tasks\n"
        "seen = []\n"
        "tasks.evaluate_jobs = lambda context, job_ids, **kw: seen.append(context) or {}\n"
        "tasks.evaluate_jobs_task([1])\n"
        "os.environ['PREFEVAL_CHUNK_SIZE'] = '9'\n"
        "tasks.evaluate_jobs_task([2], True, 'not a context')\n"  # a message cannot bring one
        "first, second = seen\n"
        "s = first.settings\n"
        "print(json.dumps([s.device, s.chunk_size, s.database_url, s.embedded,"
        " first is second is tasks.worker_context(), first.database.settings is s]))\n"
    )
    env = command_environment({
        "PREFEVAL_DEVICE": "cpu", "PREFEVAL_CHUNK_SIZE": "5", "PREFEVAL_DATABASE_URL": url,
        "PREFEVAL_BROKER_URL": "redis://127.0.0.1:1/0",
    })
    done = subprocess.run(
        [sys.executable, "-c", script], cwd=ROOT, env=env, capture_output=True, text=True, timeout=180
    )
    assert done.returncode == 0, done.stderr
    assert json.loads(done.stdout.splitlines()[-1]) == ["cpu", 5, url, False, True, True]


def test_a_task_run_in_process_needs_its_callers_context():
    from service.queue import embedded_task

    with pytest.raises(RuntimeError, match="needs its caller's context"):
        embedded_task().apply(args=[[1], True], throw=True)


def test_each_app_has_the_context_of_its_own_settings(tmp_path):
    from service.api import create_app

    (tmp_path / "one").mkdir()
    (tmp_path / "other").mkdir()
    one, _ = make_settings(tmp_path / "one")
    other, _ = make_settings(tmp_path / "other", PREFEVAL_CHUNK_SIZE="3")
    first, second = create_app(one).state.context, create_app(other).state.context
    assert (first.settings, second.settings) == (one, other)
    assert first.database.settings is one and second.database.settings is other
