"""The submit's hot path: one pooled connection for a batch, and workers below the API's priority."""

from __future__ import annotations

import subprocess
import sys

import pytest
from sqlalchemy import event, func, select, text

from prefeval.errors import ConfigError
from service.context import Context
from service.settings import Settings
from service.store.models import Job
from service.submission import submit_and_publish
from tests.samples import ROOT, thesis_sets


def checkouts(db) -> list[int]:
    """A list that grows by one each time ``db``'s pool hands out a connection."""
    seen: list[int] = []
    event.listen(db.engine, "checkout", lambda *_: seen.append(1))
    return seen


def test_one_connection_runs_each_block_as_its_own_transaction_on_one_checkout(study):
    _settings, db, _name = study
    with db.connection() as sql:
        sql.execute(text("CREATE TABLE scratch (x INTEGER)"))
    seen = checkouts(db)
    with db.one_connection() as pinned:
        with pinned.connection() as sql:
            sql.execute(text("INSERT INTO scratch VALUES (1)"))
        with pytest.raises(RuntimeError), pinned.transaction() as session:
            session.execute(text("INSERT INTO scratch VALUES (2)"))
            raise RuntimeError("rolled back alone")
        with pinned.reading() as session:
            inside = session.scalars(text("SELECT x FROM scratch")).all()
    assert len(seen) == 1
    assert inside == [1]  # the first block committed, the failed one left nothing
    with db.reading() as session:  # and another connection sees the commit
        assert session.scalars(text("SELECT x FROM scratch")).all() == [1]
    assert pinned.root is db and db.root is db


def test_a_batch_stored_on_one_connection_checks_out_once_and_runs_its_jobs_after_the_block(study):
    settings, db, name = study
    context = Context(settings=settings, database=db)
    sets = thesis_sets()
    submit_and_publish(context, study=name, raw_sets=sets[:1], run_later=lambda *a, **k: None)  # warm
    later = []
    seen = checkouts(db)
    with db.one_connection() as pinned:
        submitted = submit_and_publish(
            context, db=pinned, study=name, raw_sets=sets[1:],
            run_later=lambda fn, *args, **kwargs: later.append((fn, args, kwargs)),
        )
    assert len(seen) == 1 and len(submitted.new_job_ids) == len(sets) - 1
    assert settings.embedded and len(later) == 1
    fn, args, kwargs = later[0]
    # The deferred run gets the context, whose database is the engine's, not the block's ended connection.
    assert args[0] is context and "db" not in kwargs
    fn(*args, **kwargs)
    with db.reading() as session:
        states = session.scalars(select(Job.state).where(Job.id.in_(submitted.new_job_ids))).all()
        assert sorted(states) == ["succeeded"] * (len(sets) - 1)
        assert session.scalar(select(func.count()).select_from(Job)) == len(sets)


@pytest.mark.parametrize(("raw", "expected"), [(None, 10), ("", 10), ("0", 0), (" 19 ", 19)])
def test_worker_nice_reads_the_variable(raw, expected):
    assert Settings.from_env({} if raw is None else {"PREFEVAL_WORKER_NICE": raw}).worker_nice == expected


@pytest.mark.parametrize("raw", ["-1", "20", "ten", "1.5"])
def test_a_bad_worker_nice_is_refused_naming_the_variable(raw):
    with pytest.raises(ConfigError, match="PREFEVAL_WORKER_NICE"):
        Settings.from_env({"PREFEVAL_WORKER_NICE": raw})


@pytest.mark.parametrize(("start", "asked"), [(0, 7), (5, 2)])
def test_lower_priority_lowers_and_never_raises_it(start, asked):
    """In a child process (the test's own priority stays), niceness relative to the test's: it
    never asks for a higher priority than the process has."""
    code = (
        "import os; from workers.worker import lower_priority; g = lambda: os.getpriority(os.PRIO_PROCESS, 0); "
        f"base = g(); os.setpriority(os.PRIO_PROCESS, 0, min(19, base + {start})); "
        f"print(base, lower_priority(min(19, base + {asked})), g())"
    )
    done = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    base, returned, runs_at = map(int, done.stdout.split())
    assert returned == runs_at == min(19, base + max(start, asked))


def test_the_served_app_starts_with_its_objects_out_of_the_collectors_reach(tmp_path):
    """In a child process (freezing is for good): what a submit loads is imported at start, and
    a full collection then has nothing of it to walk."""
    code = (
        "import gc, sys; from service.api import app_from_env; app_from_env(); "
        "print(gc.get_freeze_count() > 100_000, 'torch' in sys.modules, 'celery' in sys.modules)"
    )
    env = {"PATH": "/usr/bin:/bin", "PREFEVAL_DATABASE_URL": f"sqlite:///{tmp_path / 'p.db'}",
           "MLFLOW_TRACKING_URI": f"sqlite:///{tmp_path / 'm.db'}"}
    done = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    assert done.stdout.split() == ["True", "True", "True"]
