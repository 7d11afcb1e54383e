"""Fault 6: a worker (or the API) on a host of its own, partitioned from the database or the broker.

The other fault tests run every process on one loopback, where a fault is a process killed
or a server stopped. Here the worker runs in a network namespace (tests/reliability/netns.py)
reaching PostgreSQL, MLflow and Redis only through proxies on its links, and a cut stalls its
connections as a pulled cable does: nothing is reset, the worker does not know. The table of
cuts and outcomes is in docs/reliability.md (Partitions).
"""

from __future__ import annotations

import json
import os
import re
import sys
import time
import urllib.error
import urllib.request

import pytest

from tests.harness import Process, Worker, free_port
from tests.pipeline import Pipeline, write_sets
from tests.reliability import netns
from tests.reliability.helpers import SLOW_IRL, assert_once_each, assert_one_run_each, study_file
from tests.samples import row_counts, thesis_sets

pytestmark = pytest.mark.slow

LEASE = 4
ADMIN = "admin-token-of-the-partition-test"


@pytest.fixture
def hosts():
    with netns.hosts() as make:
        yield make


def start_in(p: Pipeline, host: netns.Host, **database_proxy) -> Worker:
    """A worker in ``host``'s namespace: the database and MLflow over its db link, Redis over its broker link.

    ``database_proxy``: how the proxy to the database starts (``TcpProxy.start``).
    """
    return p.start_worker(
        prefix=host.prefix(),
        PREFEVAL_DATABASE_URL=host.url_to("db", p.environ["PREFEVAL_DATABASE_URL"], **database_proxy),
        MLFLOW_TRACKING_URI=host.url_to("db", p.environ["MLFLOW_TRACKING_URI"]),
        PREFEVAL_BROKER_URL=host.url_to("broker", p.environ["PREFEVAL_BROKER_URL"]),
    )


def one_chunk_in_a_namespace(pipeline, host: netns.Host, tmp_path, study: str, **database_proxy):
    """A slow study's batch of 3 (one chunk) running on a worker in ``host``, the only worker so far.

    Returns the pipeline, the host, the worker, the sets and the chunk's holder ("host:pid").
    """
    p = pipeline(PREFEVAL_CHUNK_SIZE=3, PREFEVAL_LEASE_SECONDS=LEASE)
    worker = start_in(p, host, **database_proxy)
    p.invoke("study", "create", str(study_file(tmp_path, study, SLOW_IRL)))
    p.wait_ready()
    sets = thesis_sets()
    p.invoke("submit", study, str(write_sets(tmp_path / "batch.jsonl", sets)))

    def claimed():
        running = [j for j in p.jobs() if j.state == "running"]
        return running[0].worker if len(running) == len(sets) else None

    holder = p.wait_for(claimed, 120, "the chunk to be claimed")
    assert os.getpgid(int(holder.rpartition(":")[2])) == worker.pid, f"not the namespace's worker: {holder}"
    return p, host, worker, sets, holder


def task_results(log: str) -> list[str]:
    """What each task that returned in ``log`` returned, as Celery logs it."""
    return re.findall(r"\] succeeded in [0-9.]+s: (\{.*\})", log)


def test_a_worker_cut_off_past_its_lease_is_redone_elsewhere_and_stores_nothing_after(
    hosts, pipeline, mlflow_server, tmp_path
):
    study = "partition-lease"
    p, host, cut_off, sets, holder = one_chunk_in_a_namespace(pipeline, hosts(), tmp_path, study)
    time.sleep(1.0)  # into the IRL

    host.cut("db")
    host.cut("broker")
    cut_at = time.monotonic()
    p.start_worker()  # on this machine: its sweep publishes the chunk once the lease runs out
    jobs = p.wait_all_finished(len(sets), timeout=180)
    assert time.monotonic() - cut_at > LEASE
    assert_once_each(p, jobs, len(sets))
    for job in jobs:
        assert job.attempts == 2 and job.worker != holder, p.job_states()
    p.wait_in_mlflow(len(sets))
    assert cut_off.poll() is None, "the cut worker is still running, unaware"

    before = cut_off.text()
    host.restore("db")
    host.restore("broker")
    # It comes back: its chunk's task returns having stored nothing (its lease token is gone).
    returned = p.wait_for(lambda: task_results(cut_off.text()[len(before):]), 180, "the cut worker's task to return")
    assert returned == ["{'claimed': 3, 'succeeded': 0, 'to_mlflow': 0}"], returned
    assert_once_each(p, p.jobs(), len(sets))
    assert [j.attempts for j in p.jobs()] == [2] * len(sets), p.job_states()
    assert_one_run_each(mlflow_server, study, p.stored_results(study))


def test_a_worker_cut_from_redis_with_its_ack_pending_finishes_the_job_once(
    hosts, pipeline, mlflow_server, redis_url, tmp_path
):
    import redis

    study = "partition-broker"
    p, host, cut_off, sets, holder = one_chunk_in_a_namespace(pipeline, hosts(), tmp_path, study)
    broker = redis.Redis.from_url(redis_url)
    assert broker.hlen("unacked") == 1, "the message is received, not yet acked"

    host.cut("broker")  # the database and MLflow stay reachable
    other = p.start_worker()  # on this machine: must not take the chunk, whose lease is renewed
    jobs = p.wait_all_finished(len(sets), timeout=180)
    assert_once_each(p, jobs, len(sets))
    assert all(j.attempts == 1 and j.worker == holder for j in jobs), p.job_states()
    p.wait_in_mlflow(len(sets))
    other.wait_ready()
    time.sleep(2 * LEASE)  # sweeps of the other worker see the job done: nothing is published again

    host.restore("broker")
    p.wait_for(lambda: broker.hlen("unacked") == 0, 180, "the ack to reach Redis once the link is back")
    assert cut_off.poll() is None and other.poll() is None
    assert_once_each(p, p.jobs(), len(sets))
    assert [j.attempts for j in p.jobs()] == [1] * len(sets), p.job_states()
    assert task_results(p.log_of(other)) == [], "the other worker was given nothing to do"
    assert_one_run_each(mlflow_server, study, p.stored_results(study))
    broker.close()


STORE = b"INSERT INTO evaluations"


@pytest.mark.parametrize("when", ["store_begun", "commit_sent"])
def test_a_worker_cut_from_postgres_while_it_stores_stores_once_when_back(
    hosts, pipeline, mlflow_server, tmp_path, when
):
    """Cut as the store's first INSERT, or its COMMIT, leaves for the server (which gets it).

    The store locks each job's row (SELECT ... FOR UPDATE) before its INSERT; the server never
    learns of the partition (its peer is the proxy), so a row the store locked stays locked
    while the link is down. The sweep skips it: only the chunk's other jobs, whose leases ran
    out, are published again and redone elsewhere; the locked one is stored by the cut worker
    when it comes back, under its lease token. A COMMIT that reached the server has stored all.
    """
    host = hosts()
    arm, trigger = (b"", STORE) if when == "store_begun" else (STORE, b"COMMIT")
    study = f"partition-{when.replace('_', '-')}"
    p, host, cut_off, sets, holder = one_chunk_in_a_namespace(
        pipeline, host, tmp_path, study, call_before=(arm, trigger, lambda: host.cut("db"))
    )
    other = p.start_worker()
    p.wait_for(host.proxies[0].tripped.is_set, 120, "the store to begin")
    first = p.jobs()[0].id  # the store goes in the claim's order: its first INSERT is this job's
    redone = {j.id for j in p.jobs() if j.id != first} if when == "store_begun" else set()

    def settled():
        jobs = {j.id: j for j in p.jobs()}
        return all(jobs[i].state == "succeeded" and jobs[i].attempts == 2 for i in redone)

    p.wait_for(settled, 180, "the jobs not locked by the cut store to be redone elsewhere")
    time.sleep(LEASE + 2)  # past the lease: the sweep runs each second
    locked = p.jobs()[0]
    assert (locked.state, locked.attempts) == ("running" if redone else "succeeded", 1), p.job_states()

    before = cut_off.text()
    host.restore("db")
    returned = p.wait_for(lambda: task_results(cut_off.text()[len(before):]), 180, "the cut worker's task to return")
    stored = len(sets) - len(redone)
    assert returned == [f"{{'claimed': 3, 'succeeded': {stored}, 'to_mlflow': {stored}}}"], returned
    jobs = p.wait_all_finished(len(sets), timeout=60)
    assert_once_each(p, jobs, len(sets))
    for job in jobs:
        expected = (2, "elsewhere") if job.id in redone else (1, holder)
        assert (job.attempts, holder if job.worker == holder else "elsewhere") == expected, p.job_states()
    p.wait_in_mlflow(len(sets))
    assert_one_run_each(mlflow_server, study, p.stored_results(study))
    assert other.poll() is None


def test_the_api_cut_from_postgres_mid_submit_writes_the_batch_whole_or_not_at_all(
    hosts, pipeline, mlflow_server, tmp_path
):
    import httpx

    p = pipeline(PREFEVAL_ADMIN_TOKEN=ADMIN)
    study = "partition-api"
    p.invoke("study", "create", str(study_file(tmp_path, study)))
    host = hosts()
    env = {
        **p.env,
        "PREFEVAL_DATABASE_URL": host.url_to(
            "db", p.environ["PREFEVAL_DATABASE_URL"], call_before=(b"", b"INSERT INTO jobs", lambda: host.cut("db"))
        ),
        "PREFEVAL_BROKER_URL": host.url_to("broker", p.environ["PREFEVAL_BROKER_URL"]),
    }
    port = free_port()
    api = Process(log=tmp_path / "api.log", env=env, cwd=tmp_path)
    serve = ["serve", "--host", host.there("db"), "--port", str(port)]
    api.spawn([*host.prefix(), sys.executable, "-m", "cli.main", *serve])
    url = f"http://{host.there('db')}:{port}"  # this machine reaches the namespace's address over the veth
    try:
        p.wait_for(lambda: _answers(f"{url}/health"), 60, "the API in the namespace")
        sets = thesis_sets()
        body = json.dumps([s.to_json() for s in sets])
        headers = {"Authorization": f"Bearer {ADMIN}", "Content-Type": "application/json"}
        before = row_counts(p.db)
        with pytest.raises(httpx.ReadTimeout):  # the API's transaction stalls at its INSERT INTO jobs
            httpx.post(f"{url}/studies/{study}/batches", content=body, headers=headers, timeout=5)
        assert host.proxies[0].tripped.is_set()
        assert row_counts(p.db) == before, "nothing of the open transaction is visible"

        host.restore("db")
        time.sleep(3)  # the stalled transaction goes on (its request's client gone), or is dropped
        after = row_counts(p.db)
        grown = {table: after[table] - before[table] for table in after if after[table] != before[table]}
        assert grown in ({}, {"batches": 1, "participants": 3, "demonstration_sets": 3, "jobs": 3}), grown
        p.start_worker()
        again = httpx.post(f"{url}/studies/{study}/batches", content=body, headers=headers, timeout=30)
        assert again.status_code == 202, again.text
        assert len(again.json()["new_job_ids"]) == (3 if grown == {} else 0), (grown, again.text)
        jobs = p.wait_all_finished(len(sets), timeout=120)
        assert_once_each(p, jobs, len(sets))
        p.wait_in_mlflow(len(sets))
        assert_one_run_each(mlflow_server, study, p.stored_results(study))
    finally:
        api.kill()


def _answers(url: str) -> bool:
    try:
        urllib.request.urlopen(url, timeout=2).close()
    except urllib.error.HTTPError:
        return True  # it answers, whatever it says
    except OSError:
        return False
    return True
