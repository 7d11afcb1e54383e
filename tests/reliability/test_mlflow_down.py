"""Fault 3: the MLflow tracking server down while evaluations are made.

SQL is the source of truth and MLflow a copy written after the commit: with the server hung
(SIGSTOP: requests time out) or gone (connections refused) every job still succeeds, its
evaluation is in SQL marked not yet in MLflow, and ``prefeval sync`` logs it once the server
is back, exactly once: a second sync logs nothing.
"""

from __future__ import annotations

import signal
import time
from collections import Counter

import pytest

from tests.pipeline import write_sets
from tests.reliability.helpers import assert_one_run_each, study_file
from tests.reliability.servers import MlflowServer, TcpProxy
from tests.samples import thesis_sets

pytestmark = pytest.mark.slow


def test_evaluations_made_while_mlflow_is_down_are_logged_once_by_sync(pipeline, tmp_path):
    folder = tmp_path / "mlflow"
    folder.mkdir()
    server = MlflowServer(folder).start(wait=False)  # it comes up while the study is made
    try:
        _run(pipeline, tmp_path, server)
    finally:
        server.kill()


def _run(pipeline, tmp_path, server: MlflowServer) -> None:
    p = pipeline(MLFLOW_TRACKING_URI=server.url, PREFEVAL_TRACKING_TIMEOUT_SECONDS=2, PREFEVAL_CHUNK_SIZE=3)
    study = "mlflow-down"
    worker = p.start_worker()  # it starts up while the study is made
    p.invoke("study", "create", str(study_file(tmp_path, study)))
    server.wait_healthy()
    p.wait_ready()

    def submit(prefix: str) -> list[str]:
        sets = thesis_sets(prefix)
        p.invoke("submit", study, str(write_sets(tmp_path / f"{prefix}.jsonl", sets)), "--wait")
        return [s.participant for s in sets]

    # Up: the worker logs each evaluation right after its commit.
    logged_live = submit("up")
    p.wait_in_mlflow(3)

    # Hung: every request times out after PREFEVAL_TRACKING_TIMEOUT_SECONDS.
    server.signal(signal.SIGSTOP)
    started = time.monotonic()
    pending = submit("hung")
    p.wait_for(lambda: "'in_mlflow': 0" in p.log_of(worker), 30, "the worker to give up on MLflow")
    assert time.monotonic() - started < 40, "a hung tracking server must not hold the jobs up"
    assert "Read timed out. (read timeout=2)" in p.log_of(worker)
    # Gone: connections refused.
    server.kill()
    pending += submit("gone")
    # The worker tries what MLflow refused again (backing off), so there may be more than two.
    p.wait_for(lambda: p.log_of(worker).count("'in_mlflow': 0") >= 2, 30, "the worker to give up on MLflow")
    assert "Connection refused" in p.log_of(worker)

    jobs = p.jobs()
    assert [j.state for j in jobs] == ["succeeded"] * 9, p.job_states()
    rows = {r["participant"]: r for r in p.results(study)}
    assert len(rows) == 9
    for participant in logged_live:
        assert rows[participant]["in_mlflow"] is True and rows[participant]["mlflow_run_id"]
    for participant in pending:
        assert rows[participant]["in_mlflow"] is False and rows[participant]["mlflow_run_id"] is None
    status = p.invoke("status", study).stdout
    assert "succeeded 9, failed 0" in status
    assert "9 of 9 done" in status
    # Just made: their worker's logger is still at them (it retries while MLflow is away).
    assert "6 evaluation(s) of the last 2 minutes not yet in MLflow: their workers log them" in status

    # A sync while it is still down logs nothing and says why, in one line.
    refused = p.cli("sync", check=False)
    assert refused.returncode == 1
    assert "0 evaluation(s) logged to MLflow, 6 still pending" in refused.stdout
    error = refused.stderr.strip()
    assert error == "error: MLflow: the tracking server is unavailable", error  # one line, no host

    # Back (the same store): one sync logs what the worker's own retries have not yet, a
    # second logs nothing; either way one run each.
    server.start()
    assert "evaluation(s) logged to MLflow" in p.invoke("sync").stdout  # what the worker does not hold
    p.wait_in_mlflow(9)  # the worker's retry logs the rest (it holds its rows while it logs them)
    assert "0 evaluation(s) logged to MLflow, 0 still pending" in p.invoke("sync").stdout

    results = p.stored_results(study)
    assert_one_run_each(server, study, results)
    # One run per participant, directly in the experiment, three per batch.
    runs = server.evaluation_runs(study)
    assert not any("mlflow.parentRunId" in r.data.tags for r in runs)
    assert sorted(Counter(r.data.tags["prefeval.batch_id"] for r in runs).values()) == [3, 3, 3]
    assert {r.data.tags["prefeval.batch_id"] for r in runs} == {r["batch"] for r in results}


def test_mlflow_going_down_in_the_middle_of_logging_makes_no_second_run(pipeline, mlflow_server, tmp_path):
    # The tracking server through a proxy that cuts the third run creation: the first two
    # participants' runs exist, then the server is gone.
    proxy = TcpProxy(("127.0.0.1", mlflow_server.port)).start(cut_before=(b"/api/2.0/mlflow/runs/create", 3))
    try:
        p = pipeline(MLFLOW_TRACKING_URI=f"http://127.0.0.1:{proxy.port}", PREFEVAL_TRACKING_TIMEOUT_SECONDS=2)
        study = "mlflow-cut-mid-logging"
        worker = p.start_worker()  # it starts up while the study is made
        p.invoke("study", "create", str(study_file(tmp_path, study)))
        p.wait_ready()
        p.invoke("submit", study, str(write_sets(tmp_path / "batch.jsonl", thesis_sets())), "--wait")
        p.wait_for(lambda: "'in_mlflow': 0" in p.log_of(worker), 30, "the worker to give up on MLflow")
        assert proxy.tripped.is_set()
        proxy.start()
        # sync and the worker's own retry share the work (each skips rows the other holds).
        assert "still pending" in p.invoke("sync").stdout
        p.wait_in_mlflow(3)
        runs = mlflow_server.evaluation_runs(study)
        assert Counter(r.data.tags["mlflow.runName"] for r in runs) == Counter(s.participant for s in thesis_sets())
    finally:
        proxy.stop()
