"""Fault 1: a worker killed with SIGKILL in the middle of a chunk.

Killed whole (main process and pool process), nothing can put the message back: the chunk's
lease runs out and a sweep publishes it again. Killed in its pool process only, the main
process rejects the message back onto the queue (``task_reject_on_worker_lost``) and the next
claim sees the holder's process is gone: the chunk runs again at once, without waiting for
its lease, which here is longer than the whole test.
"""

from __future__ import annotations

import os
import signal
import time

import pytest

from tests.pipeline import write_sets
from tests.reliability.helpers import SLOW_IRL, assert_once_each, assert_one_run_each, study_file
from tests.samples import thesis_sets

pytestmark = pytest.mark.slow


@pytest.mark.parametrize("what", ["worker_group", "pool_child"])
def test_a_worker_killed_mid_chunk_the_chunk_finishes_once_elsewhere(pipeline, mlflow_server, tmp_path, what):
    lease = 4 if what == "worker_group" else 300
    p = pipeline(PREFEVAL_CHUNK_SIZE=3, PREFEVAL_LEASE_SECONDS=lease)
    study = f"killed-{what.replace('_', '-')}"
    workers = [p.start_worker(), p.start_worker()]  # they start up while the study is made
    p.invoke("study", "create", str(study_file(tmp_path, study, SLOW_IRL)))
    p.wait_ready()
    sets = thesis_sets(copies=2)  # 6 participants: two chunks of 3, one for each worker
    p.invoke("submit", study, str(write_sets(tmp_path / "batch.jsonl", sets)))

    def claimed():
        return [j for j in p.jobs() if j.state == "running"] or None

    holder = p.wait_for(claimed, 120, "a chunk to be claimed")[0].worker  # "host:pid" of the pool process
    time.sleep(1.0)  # into the IRL (the heartbeat, every 2 s, is too coarse to wait on)
    held = {j.id for j in p.jobs() if j.state == "running" and j.worker == holder}
    assert len(held) == 3, f"the chunk must still be running: {p.job_states()}"
    pool_pid = int(holder.rpartition(":")[2])
    victim = next(w for w in workers if os.getpgid(pool_pid) == w.pid)  # the pool process is in its worker's group

    started = time.monotonic()
    if what == "worker_group":
        p.kill_worker(victim)  # main and pool process at once: nothing is rejected or acked
        p.start_worker()  # the victim restarted
    else:
        os.kill(pool_pid, signal.SIGKILL)  # only the pool process; its main process lives on
    jobs = p.wait_all_finished(len(sets), timeout=150)
    took = time.monotonic() - started

    assert_once_each(p, jobs, len(sets))
    for job in jobs:
        if job.id in held:
            assert job.attempts == 2 and job.worker != holder, (job.id, job.attempts, job.worker)
            assert job.error is None
        else:
            assert job.attempts == 1, (job.id, job.attempts)
    if what == "pool_child":
        assert victim.poll() is None, "the worker's main process survives its pool process"
        assert took < lease / 2, f"came back after {took:.0f} s: by redelivery, not by the {lease} s lease"
        assert "SIGKILL" in p.log_of(victim)
    p.wait_in_mlflow(len(sets))
    assert_one_run_each(mlflow_server, study, p.stored_results(study))
