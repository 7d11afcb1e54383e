"""Fault 2: the broker restarted without persistence, so every message in it is gone.

The database still knows the jobs: a worker's lease sweep finds queued jobs older than
PREFEVAL_REQUEUE_AFTER_SECONDS while the broker's queue is empty and publishes them again.
Workers that were connected across the restart reconnect and take new messages.
"""

from __future__ import annotations

import pytest

from tests.pipeline import write_sets
from tests.reliability.helpers import SLOW_IRL, assert_once_each, assert_one_run_each, study_file
from tests.samples import thesis_sets

pytestmark = pytest.mark.slow


def test_jobs_whose_messages_a_redis_restart_lost_are_published_again(own_redis, pipeline, mlflow_server, tmp_path):
    p = pipeline(PREFEVAL_BROKER_URL=own_redis.url, PREFEVAL_CHUNK_SIZE=2, PREFEVAL_REQUEUE_AFTER_SECONDS=2)
    queue = p.settings.queue
    fast, slow = "redis-restart", "redis-restart-slow"
    p.invoke("study", "create", str(study_file(tmp_path, fast)))
    p.invoke("study", "create", str(study_file(tmp_path, slow, SLOW_IRL)))

    # 1. A batch submitted while no worker runs: its messages sit in Redis, then Redis restarts.
    first = thesis_sets("A", copies=2)  # 6 sets, 3 messages of 2
    p.invoke("submit", fast, str(write_sets(tmp_path / "first.jsonl", first)))
    assert own_redis.client().llen(queue) == 3
    own_redis.kill()
    own_redis.start()
    assert own_redis.client().dbsize() == 0, "the fresh Redis holds nothing"
    workers = [p.start_worker(), p.start_worker()]
    p.wait_ready()
    jobs = p.wait_all_finished(len(first), timeout=120)
    assert_once_each(p, jobs, len(first))
    assert [j.attempts for j in jobs] == [1] * len(first)

    # 2. Redis restarts again under running workers: two chunks under way, one waiting in Redis.
    second = thesis_sets("B", copies=2)
    p.invoke("submit", slow, str(write_sets(tmp_path / "second.jsonl", second)))
    p.wait_for(lambda: sum(j.state == "running" for j in p.jobs()) == 4, 120, "two chunks under way")
    assert sum(j.state == "queued" for j in p.jobs()) == 2
    assert own_redis.client().llen(queue) == 1, "the third chunk's message waits in Redis"
    own_redis.kill()
    own_redis.start()
    jobs = p.wait_all_finished(len(first) + len(second), timeout=150)
    assert_once_each(p, jobs, len(first) + len(second))

    # 3. The reconnected workers take a batch published after the restart.
    third = thesis_sets("C")
    out = p.invoke("submit", fast, str(write_sets(tmp_path / "third.jsonl", third)), "--wait").stdout
    assert "3 job(s), 3 new" in out
    total = len(first) + len(second) + len(third)
    jobs = p.wait_all_finished(total, timeout=60)
    assert_once_each(p, jobs, total)
    assert [j.attempts for j in jobs] == [1] * total, p.job_states()
    connected = f"Connected to redis://:***@127.0.0.1:{own_redis.port}/0"  # as Celery logs it, masked again
    for worker in workers:
        assert worker.poll() is None, p.log_of(worker)
        log = p.log_of(worker)
        assert "Connection to broker lost" in log and log.count(connected) >= 2, "connected again after the restart"
    p.wait_in_mlflow(total)
    assert_one_run_each(mlflow_server, fast, p.stored_results(fast))
    assert_one_run_each(mlflow_server, slow, p.stored_results(slow))
