"""The per-job time limit in the embedded mode, through the CLI: the job over it fails with the
reason, once; its chunk-mates, split off and run alone, succeed."""

from __future__ import annotations

import time

from tests.samples import THESIS, invoke

SLOW = "P02-unadaptable"


def test_a_job_over_the_time_limit_fails_with_the_reason_and_the_others_succeed(thesis_study, monkeypatch):
    import service.running

    environ = thesis_study(PREFEVAL_BROKER_URL="", PREFEVAL_JOB_TIME_LIMIT_SECONDS="2")
    real = service.running.evaluate
    calls, slow_stopped_after = [], []

    def evaluate(*, demonstrations, progress, **kwargs):
        names = [d.participant for d in demonstrations]
        calls.append(names)
        if SLOW not in names:
            return real(demonstrations=demonstrations, progress=progress, **kwargs)
        started = time.monotonic()

        def slow_progress(iteration, active):  # 100 iterations of 0.1 s: 10 s, over the 2 s limit
            time.sleep(0.1)
            progress(iteration, active)

        try:
            return real(demonstrations=demonstrations, progress=slow_progress, **kwargs)
        finally:
            slow_stopped_after.append(time.monotonic() - started)

    monkeypatch.setattr(service.running, "evaluate", evaluate)
    result = invoke(environ, "submit", "thesis-sample", str(THESIS / "participants.jsonl"))
    assert result.exit_code == 0, result.output
    # The chunk ran past the limit and was split; the slow job alone ran past it again and
    # failed at once (no retry: it would take as long again); the others ran alone and passed.
    assert calls[0] == ["P01-adaptable", SLOW, "P03-optimal"]
    assert sorted(map(tuple, calls[1:])) == [("P01-adaptable",), (SLOW,), ("P03-optimal",)]
    assert all(elapsed < 5 for elapsed in slow_stopped_after), slow_stopped_after  # stopped at the deadline
    status = invoke(environ, "status", "thesis-sample")
    assert "succeeded 2, failed 1" in status.output, status.output
    assert (
        f"{SLOW}: failed after 1 attempt(s): over the time limit of 2 s (PREFEVAL_JOB_TIME_LIMIT_SECONDS)"
        in status.output
    )
    results = invoke(environ, "results", "thesis-sample", "--format", "json")
    assert SLOW not in results.output and "P01-adaptable" in results.output and "P03-optimal" in results.output
