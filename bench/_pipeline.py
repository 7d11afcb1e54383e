"""Helpers of the pipeline benchmarks: a scratch PostgreSQL database, real ``prefeval worker``
processes (tests/harness.py), waiting for a study's jobs, checking that each set was evaluated exactly once, and
removing a benchmark queue's keys from Redis.

Everything made here is the benchmark's own and is removed by it: databases are named
``bench_*`` and dropped, workers are stopped by their process group, and only the Redis keys of
the benchmark's queue (and its workers' entries in Celery's shared binding sets) are deleted.
"""

from __future__ import annotations

import json
import re
import sqlite3
import time
from collections.abc import Iterable
from datetime import datetime

SAFE_DATABASE = re.compile(r"^bench_[a-z0-9_]{1,50}$")


# -- PostgreSQL ----------------------------------------------------------------------------------
def _admin_connect(server_url: str):
    import psycopg

    return psycopg.connect(server_url.rstrip("/") + "/postgres", autocommit=True, connect_timeout=10)


def create_database(server_url: str, name: str) -> str:
    """Create the empty database ``name`` (must be ``bench_*``); returns its URL."""
    if not SAFE_DATABASE.match(name):
        raise ValueError(f"refusing to create {name!r}: benchmark databases are named bench_[a-z0-9_]+")
    with _admin_connect(server_url) as connection:
        connection.execute(f'CREATE DATABASE "{name}"')
    return server_url.rstrip("/") + "/" + name


def drop_database(server_url: str, name: str) -> None:
    if not SAFE_DATABASE.match(name):
        raise ValueError(f"refusing to drop {name!r}: only bench_* databases")
    with _admin_connect(server_url) as connection:
        connection.execute(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)')


# -- jobs ----------------------------------------------------------------------------------------
def study_id(db, name: str) -> int:
    from sqlalchemy import text

    with db.engine.connect() as c:
        return c.execute(text("SELECT id FROM studies WHERE name = :n"), {"n": name}).scalar_one()


def broker_in_flight(redis_url: str, queue: str) -> int:
    """Messages of ``queue`` waiting in Redis or delivered and not yet acknowledged."""
    import redis

    client = redis.Redis.from_url(redis_url)
    waiting = sum(client.llen(key) for key in queue_keys(client.scan_iter(match=queue + "*", count=1000), queue) if client.type(key) == b"list")
    unacked = 0
    for _tag, payload in client.hscan_iter("unacked"):
        try:
            unacked += json.loads(payload)[2] == queue
        except (ValueError, TypeError, IndexError):
            continue
    return waiting + unacked


def wait_for_study(
    db, sid: int, n_jobs: int, *, timeout: float, redis_url: str | None = None, queue: str | None = None,
    poll: float = 0.1, stall: float = 15.0, lost_after: float = 3.0,
) -> dict:
    """Poll until the study's ``n_jobs`` jobs are succeeded or failed and every evaluation is in
    MLflow. Gives up at ``timeout``; ``stall`` seconds after the last job ended when MLflow
    logging makes no progress (the workers leave such evaluations for ``prefeval sync``); and,
    with ``redis_url`` and ``queue``, ``lost_after`` seconds after jobs are left queued with no
    job running and no message of the queue in Redis (waiting or unacknowledged): their
    messages were consumed without the jobs being claimed, so nothing will run them before
    the lease sweep republishes stale jobs (PREFEVAL_REQUEUE_AFTER_SECONDS)."""
    from sqlalchemy import text

    query = text(
        "SELECT count(*) FILTER (WHERE state IN ('succeeded', 'failed')), count(*) FILTER (WHERE state = 'succeeded'),"
        " count(*) FILTER (WHERE state = 'running'), count(*) FILTER (WHERE state = 'queued'),"
        " (SELECT count(*) FROM evaluations WHERE study_id = :s AND in_mlflow) FROM jobs WHERE study_id = :s"
    )
    begin = time.perf_counter()
    last_change, last, idle_since = begin, None, None
    while True:
        with db.engine.connect() as c:
            ended, succeeded, running, queued, logged = c.execute(query, {"s": sid}).one()
        now = time.perf_counter()
        if (ended, logged) != last:
            last, last_change = (ended, logged), now
        if ended >= n_jobs and logged >= succeeded:
            return {"finished": True, "timed_out": False, "lost": 0}
        if now - begin > timeout:
            return {"finished": False, "timed_out": True, "lost": 0}
        if ended >= n_jobs and now - last_change > stall:
            return {"finished": False, "timed_out": False, "lost": 0}
        if redis_url and queue and queued and not running and broker_in_flight(redis_url, queue) == 0:
            idle_since = idle_since or now
            if now - idle_since > lost_after:
                return {"finished": False, "timed_out": False, "lost": queued}
        else:
            idle_since = None
        time.sleep(poll)


def study_figures(db, sid: int, t0: datetime) -> dict:
    """Times (from ``t0``, the submit) and counts of a study's jobs, read from their rows.

    A chunk is the jobs one claim took (same worker and ``started_at``): ``learn`` is the sum
    over chunks of claim -> commit (reading, IRL, storing), ``mlflow`` the sum of commit ->
    the chunk's last evaluation in MLflow.
    """
    from sqlalchemy import text

    with db.engine.connect() as c:
        jobs = c.execute(
            text(
                "SELECT count(*), count(*) FILTER (WHERE state = 'succeeded'), count(*) FILTER (WHERE state = 'failed'),"
                " coalesce(sum(attempts), 0), coalesce(max(attempts), 0), min(published_at), min(started_at),"
                " max(finished_at), count(DISTINCT worker) FROM jobs WHERE study_id = :s"
            ),
            {"s": sid},
        ).one()
        evaluations = c.execute(
            text(
                "SELECT count(*), count(DISTINCT job_id), count(DISTINCT demonstration_set_id),"
                " count(*) FILTER (WHERE in_mlflow), max(logged_at), count(DISTINCT mlflow_run_id)"
                " FROM evaluations WHERE study_id = :s"
            ),
            {"s": sid},
        ).one()
        chunks = c.execute(
            text(
                "SELECT j.worker, j.started_at, count(*), max(j.finished_at), max(e.logged_at)"
                " FROM jobs j LEFT JOIN evaluations e ON e.job_id = j.id"
                " WHERE j.study_id = :s AND j.state = 'succeeded' GROUP BY j.worker, j.started_at"
            ),
            {"s": sid},
        ).all()
        errors = [r[0] for r in c.execute(text("SELECT DISTINCT error FROM jobs WHERE study_id = :s AND error IS NOT NULL"), {"s": sid})]
        experiment = c.execute(text("SELECT mlflow_experiment_id FROM studies WHERE id = :s"), {"s": sid}).scalar()

    def since(t):
        return None if t is None else (t - t0).total_seconds()

    learn = sum((finished - started).total_seconds() for _, started, _, finished, _ in chunks if finished and started)
    mlflow = sum((logged - finished).total_seconds() for _, _, _, finished, logged in chunks if finished and logged)
    return {
        "jobs": jobs[0], "succeeded": jobs[1], "failed": jobs[2], "attempts": jobs[3], "max_attempts": jobs[4],
        "first_published_s": since(jobs[5]), "first_started_s": since(jobs[6]), "all_succeeded_s": since(jobs[7]),
        "worker_processes": jobs[8],
        "evaluations": evaluations[0], "evaluated_jobs": evaluations[1], "evaluated_sets": evaluations[2],
        "in_mlflow": evaluations[3], "all_in_mlflow_s": since(evaluations[4]), "mlflow_run_ids": evaluations[5],
        "chunks": len(chunks), "learn_s": learn, "mlflow_s": mlflow,
        "errors": errors, "mlflow_experiment_id": experiment,
    }


def mlflow_runs(tracking_uri: str, experiment_id: str | None) -> dict:
    """What a local sqlite MLflow store holds for one study's experiment (None for other stores):
    ``runs`` the runs tagged prefeval.evaluation_id, ``distinct_evaluations`` their distinct
    ids, ``nested`` those under a parent run (prefeval makes every run in the experiment
    itself: 0)."""
    none = {"runs": None, "distinct_evaluations": None, "nested": None}
    if experiment_id is None or not tracking_uri.startswith("sqlite:///"):
        return none
    path = tracking_uri[len("sqlite:///"):]
    with sqlite3.connect(f"file:{path}?mode=ro", uri=True, timeout=30) as c:
        runs = c.execute(
            "SELECT t.value, p.value FROM runs r JOIN tags t ON t.run_uuid = r.run_uuid"
            " LEFT JOIN tags p ON p.run_uuid = r.run_uuid AND p.key = 'mlflow.parentRunId'"
            " WHERE r.experiment_id = ? AND r.lifecycle_stage = 'active' AND t.key = 'prefeval.evaluation_id'",
            (int(experiment_id),),
        ).fetchall()
    return {
        "runs": len(runs), "distinct_evaluations": len({e for e, _ in runs}),
        "nested": sum(1 for _, parent in runs if parent is not None),
    }


def exactly_once(figures: dict, n_sets: int, mlflow: dict) -> tuple[bool, str]:
    """Every set: one job, succeeded at its first attempt, one evaluation, one MLflow run."""
    checks = [
        ("jobs", figures["jobs"]), ("succeeded", figures["succeeded"]), ("evaluations", figures["evaluations"]),
        ("distinct evaluated jobs", figures["evaluated_jobs"]), ("distinct evaluated sets", figures["evaluated_sets"]),
        ("attempts", figures["attempts"]), ("in MLflow", figures["in_mlflow"]),
    ]
    if mlflow["runs"] is not None:
        checks += [("MLflow runs", mlflow["runs"]), ("distinct MLflow evaluation ids", mlflow["distinct_evaluations"])]
    wrong = [f"{name} {value}" for name, value in checks if value != n_sets]
    if wrong:
        return False, f"NOT exactly once ({n_sets} sets): " + ", ".join(wrong)
    return True, f"exactly once: {n_sets} sets, {n_sets} jobs succeeded at attempt 1, {n_sets} evaluations" + (
        f", {n_sets} MLflow runs" if mlflow["runs"] is not None else ""
    )


# -- Redis ---------------------------------------------------------------------------------------
SHARED_BINDINGS = ("_kombu.binding.celery.pidbox", "_kombu.binding.celeryev", "_kombu.binding.reply.celery.pidbox")
PRIORITY_SEP = "\x06\x16"


def redis_keys(url: str) -> set[bytes]:
    import redis

    client = redis.Redis.from_url(url)
    return set(client.scan_iter(count=1000))


def queue_keys(keys: Iterable[bytes], queue: str) -> list[bytes]:
    """The keys kombu's Redis transport makes for ``queue``: the list (and its priority
    lists ``queue\\x06\\x16N``) and its binding sets."""
    q = queue.encode()
    mine = []
    for key in keys:
        if key == q or key.startswith(q + PRIORITY_SEP.encode()) or key in (b"_kombu.binding." + q, b"_kombu.binding_permanent." + q):
            mine.append(key)
    return mine


def cleanup_redis(url: str, queue: str, hostnames: Iterable[str], existed_before: set[bytes]) -> dict:
    """Delete the queue's keys, our workers' members of the shared binding sets and our
    unacked messages; a shared key that this run created and that is now unused goes too."""
    import redis

    client = redis.Redis.from_url(url)
    hostnames = [h.encode() for h in hostnames]
    deleted = queue_keys(client.scan_iter(count=1000), queue)
    if deleted:
        client.delete(*deleted)
    removed_members = 0
    for key in SHARED_BINDINGS:
        for member in client.smembers(key):
            if any(h in member for h in hostnames):
                removed_members += client.srem(key, member)
    for tag, payload in list(client.hscan_iter("unacked")):
        try:
            _message, _exchange, routing_key = json.loads(payload)
        except (ValueError, TypeError):
            continue
        if routing_key == queue:
            client.hdel("unacked", tag)
            client.zrem("unacked_index", tag)
            removed_members += 1
    # Kombu's shared deadline index, when this run created it and no worker is bound any more
    # (Redis drops a set once it is empty, so the binding sets need nothing more).
    deadlines = b"_kombu.binding_deadlines"
    if deadlines not in existed_before and client.exists(deadlines) and not any(client.exists(k) for k in SHARED_BINDINGS):
        client.delete(deadlines)
        deleted.append(deadlines)
    left = queue_keys(client.scan_iter(count=1000), queue)
    return {"deleted_keys": len(deleted), "removed_members": removed_members, "left": [k.decode(errors="replace") for k in left]}
