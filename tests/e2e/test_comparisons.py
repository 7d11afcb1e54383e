"""A study that learns from comparisons, through the whole queue: simulated comparers submitted to
real Celery workers on PostgreSQL and Redis, the figures in SQL and MLflow, then the next
pairs to ask through the HTTP API and the command line."""

from __future__ import annotations

import json

import mlflow
import numpy as np
import pytest
from fastapi.testclient import TestClient
from sqlalchemy import select

from prefeval.demonstrations import read_demonstration_file, resolve_batch
from prefeval.environments import load_spec
from prefeval.evaluation import EvaluationConfig, evaluate
from service.api import create_app
from service.store.models import DemonstrationSetRow, EvaluationRow
from service.studies import build_mdp
from service.tracking import shown
from tests.samples import THESIS

pytestmark = pytest.mark.slow

COMPARISONS = {"ensemble": 3, "iterations": 300, "query_ties_first": True}
TEACHERS = """\
- kind: optimal
  participants: 3
  demonstrations: 0
  comparisons: 20
- kind: thesis
  name: thesis-15
  participants: 1
  demonstrations: 0
  comparisons: 20
  threshold: 15
  prefer: [dime, quarter, nickel]
"""


def test_a_comparisons_study_through_the_queue_sql_mlflow_and_suggestions(pipeline, tmp_path):
    study = tmp_path / "pairs.yaml"
    study.write_text(
        f"name: pairs\nenvironment: {THESIS / 'environment.yaml'}\nreward_observability: full\n"
        f"learner: comparisons\ncomparisons: {json.dumps(COMPARISONS)}\n"
    )
    (tmp_path / "teachers.yaml").write_text(TEACHERS)
    p = pipeline(PREFEVAL_CHUNK_SIZE=2)  # two chunks: the learner runs batched in each
    p.start_worker()  # it starts up while the study is made and the comparers simulated
    p.invoke("study", "create", str(study))
    p.invoke(
        "simulate", "--env", str(THESIS / "environment.yaml"), "--teachers", str(tmp_path / "teachers.yaml"),
        "--out", str(tmp_path / "sets.jsonl"), "--config", str(study),
    )
    p.wait_ready()
    out = p.invoke("submit", "pairs", str(tmp_path / "sets.jsonl"), "--wait").stdout
    assert "4 job(s), 4 new" in out
    jobs = p.jobs()
    assert {j.state for j in jobs} == {"succeeded"} and all(j.attempts == 1 for j in jobs)
    p.wait_in_mlflow(4)

    # SQL: what was learned, by which learner, as the same evaluation run in this process gives.
    raw_sets = read_demonstration_file(tmp_path / "sets.jsonl")
    mdp = build_mdp(load_spec(THESIS / "environment.yaml"))
    config = EvaluationConfig.from_dict({"learner": "comparisons", "comparisons": COMPARISONS})
    # In the chunks the worker learned them in (2 by 2, in job order): the comparison learner's
    # members come out of a batch of 2 a little apart from a batch of 4 (s0-thesis-15-01's
    # ensemble disagreement 0.0015886 against 0.0015670, its α the same).
    resolved = resolve_batch(mdp=mdp, raw_sets=raw_sets)
    in_process = [
        e for chunk in (resolved[:2], resolved[2:]) for e in evaluate(mdp=mdp, demonstrations=chunk, config=config)
    ]
    expected = {e.participant: e for e in in_process}
    with p.db.reading() as session:
        stored = session.scalars(select(EvaluationRow).order_by(EvaluationRow.job_id)).all()
        sets = session.scalars(select(DemonstrationSetRow).order_by(DemonstrationSetRow.id)).all()
    assert [(s.n_trajectories, s.n_comparisons) for s in sets] == [(0, 20)] * 4
    rows = p.results("pairs")
    assert {r["participant"] for r in rows} == set(expected) and len(rows) == 4
    for row, evaluation in zip(rows, stored, strict=True):
        mine = expected[row["participant"]]
        assert row["learner"] == evaluation.learner == "comparisons"
        assert row["alpha"] == pytest.approx(mine.alpha) and row["verdict"] == mine.verdict
        assert row["comparison_accuracy"] == pytest.approx(mine.comparison_accuracy, abs=1e-9)
        assert row["ensemble_disagreement"] == pytest.approx(mine.ensemble_disagreement, rel=1e-3, abs=1e-6)
        assert evaluation.member_rewards.shape == (3, mdp.n_states)
        # float32 sums in another batch shape (chunks of 2 here, 4 in-process) differ in the last digits.
        assert np.allclose(evaluation.member_rewards, mine.member_rewards, atol=5e-3)
        assert len(evaluation.training_curve["comparison_loss"]) == COMPARISONS["iterations"]
    header = p.invoke("results", "pairs", "--format", "csv").stdout.splitlines()[0].split(",")
    assert {"learner", "comparison_accuracy", "ensemble_disagreement"} <= set(header)

    # MLflow: the learner, the comparison figures and the comparison learning curve.
    client = mlflow.MlflowClient(tracking_uri=p.settings.tracking_uri)
    runs = client.search_runs([client.get_experiment_by_name("pairs").experiment_id])
    runs = {r.info.run_name: r for r in runs}
    assert set(runs) == set(expected)
    for participant, run in runs.items():
        assert run.data.tags["learner"] == "comparisons" and run.data.params["learner"] == "comparisons"
        assert run.data.params["comparisons.ensemble"] == "3"
        metrics = run.data.metrics
        assert metrics["comparison_accuracy"] == shown(expected[participant].comparison_accuracy)  # to 6 digits
        assert "ensemble_disagreement" in metrics and metrics["alpha"] == shown(expected[participant].alpha)
        curve = client.get_metric_history(run.info.run_id, "comparison_loss")
        assert [m.step for m in curve] == list(range(1, COMPARISONS["iterations"] + 1))
        assert curve[-1].value < curve[0].value  # it learned

    # The same file again is the same four jobs.
    assert "4 job(s), 0 new, 4 already submitted" in p.invoke("submit", "pairs", str(tmp_path / "sets.jsonl")).stdout

    # Suggestions through the API (a read token) and the command line: the same document.
    token = p.invoke("token", "create", "pairs", "--scope", "read").stdout.strip()
    participant = rows[0]["participant"]
    with TestClient(create_app(p.settings)) as api:
        answer = api.get(
            f"/studies/pairs/participants/{participant}/suggestions", params={"n": 6},
            headers={"Authorization": f"Bearer {token}"},
        )
        assert answer.status_code == 200, answer.text
        document = answer.json()
        newcomer = api.get(
            "/studies/pairs/participants/not-yet-seen/suggestions", headers={"Authorization": f"Bearer {token}"}
        ).json()
    assert (document["answered"], document["ensemble"], document["learner"]) == (20, 3, "comparisons")
    assert document["evaluation_job"] == rows[0]["job"] and len(document["suggestions"]) == 6
    answered = {
        frozenset((json.dumps(c["a"]), json.dumps(c["b"])))
        for c in next(s for s in raw_sets if s.participant == participant).comparisons
    }
    assert not any(frozenset((json.dumps(s["a"]), json.dumps(s["b"]))) in answered for s in document["suggestions"])
    assert max(s["disagreement"] for s in document["suggestions"]) > 0
    assert (newcomer["ensemble"], newcomer["answered"], newcomer["evaluation_job"]) == (0, 0, None)
    assert json.loads(p.invoke("suggest", "pairs", participant, "--n", "6", "--json").stdout) == document
    table = p.invoke("suggest", "pairs", participant, "--n", "2").stdout
    assert f"participant {participant}: 20 comparison(s) answered" in table and "disagreement" in table
