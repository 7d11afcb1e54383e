"""The whole pipeline in the embedded mode: SQLite, a local MLflow store, no server at all."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys

import mlflow
import pytest
from click.testing import CliRunner
from sqlalchemy import select

from cli.main import cli
from prefeval.demonstrations import read_demonstration_file
from service.settings import Settings
from service.store.db import Database
from service.store.models import EvaluationRow, Job
from tests.e2e.same_answer import assert_identical, in_process, stored
from tests.samples import ROOT, THESIS, invoke, submit_conditions

EXPECTED = {  # thesis 3.3: (α, verdict, preference case), by running the pipeline, not stored
    "P01-adaptable": ("0.9", "adaptable", "new_ties"),
    "P02-unadaptable": ("0.0533333", "unadaptable", "new_ties"),
    "P03-optimal": ("1", "adaptable", "tie_breaking"),
}
METRICS = {"alpha", "beta", "optimal_return", "least_ideal_return", "learned_return", "evd"}


def clean_environment(tmp_path):
    environ = {k: v for k, v in os.environ.items() if not k.startswith(("PREFEVAL_", "MLFLOW_"))}
    environ["HOME"] = str(tmp_path)
    return environ


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    """`prefeval demo` run once, as a user would, in a fresh working directory."""
    workdir = tmp_path_factory.mktemp("demo")
    result = subprocess.run(
        [sys.executable, "-m", "cli.main", "demo"],
        cwd=workdir,
        env={**clean_environment(workdir), "PYTHONPATH": str(ROOT)},
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert result.returncode == 0, result.stderr
    return workdir, result.stdout


def test_demo_prints_the_thesis_verdicts(demo):
    _, out = demo
    assert "beta 0.7667" in out
    for participant, (alpha, verdict, case) in EXPECTED.items():
        row = next(line for line in out.splitlines() if line.startswith(participant))
        assert row.split()[1:2] == [alpha]
        assert f" {verdict} " in row and f" {case} " in row
        assert re.search(r"\b[0-9a-f]{32}\b", row), "each row names its MLflow run"
    assert "MLflow: 'prefeval ui thesis-sample' opens the study's runs" in out


def test_demo_ends_by_writing_the_report(demo):
    workdir, out = demo
    last = out.strip().splitlines()[-1]
    assert last.startswith("report of study thesis-sample") and last.endswith(str(workdir / "report" / "report.html"))
    html = (workdir / "report" / "report.html").read_text()
    assert html.count('src="data:image/png;base64,') == 3 + 3  # the study's figures, a figure per participant
    assert {"alpha_by_group.png", "verdict_counts.png", "participants.parquet"} <= {
        p.name for p in (workdir / "report").iterdir()
    }


def test_demo_stores_one_evaluation_per_participant(demo):
    workdir, _ = demo
    from service.settings import Settings

    db = Database(Settings.from_env({}, cwd=workdir))
    with db.reading() as session:
        rows = session.scalars(select(EvaluationRow)).all()
        jobs = session.scalars(select(Job)).all()
    db.dispose()
    assert len(rows) == 3 and len({r.demonstration_set_id for r in rows}) == 3
    assert {j.state for j in jobs} == {"succeeded"} and all(j.attempts == 1 for j in jobs)
    assert all(r.in_mlflow and r.mlflow_run_id for r in rows)
    assert all(r.learned_reward.shape == (31,) and r.learned_policy.shape == (4, 31) for r in rows)


def test_demo_logs_one_run_per_participant(demo):
    workdir, out = demo
    client = mlflow.MlflowClient(tracking_uri=f"sqlite:///{workdir / 'mlflow.db'}")
    experiment = client.get_experiment_by_name("thesis-sample")
    runs = client.search_runs([experiment.experiment_id])  # the report is in an experiment of its own
    assert len(runs) == 3 and not any("mlflow.parentRunId" in r.data.tags for r in runs)  # in the experiment itself
    assert len({r.data.tags["prefeval.batch_id"] for r in runs}) == 1
    by_participant = {r.info.run_name: r for r in runs}
    assert set(by_participant) == set(EXPECTED)
    for participant, (alpha, verdict, case) in EXPECTED.items():
        run = by_participant[participant]
        assert run.data.tags["prefeval.current"] == "true"
        assert set(run.data.metrics) >= METRICS
        assert f"{run.data.metrics['alpha']:.6g}" == alpha
        assert run.data.tags["verdict"] == verdict and run.data.tags["preference_case"] == case
        assert run.info.run_id in out
        curve = client.get_metric_history(run.info.run_id, "loss")
        assert len(curve) == int(run.data.metrics["iterations"]) and len(curve) > 1
        assert "irl.learning_rate" in run.data.params


def test_demo_again_changes_nothing(demo):
    workdir, first = demo
    result = subprocess.run(
        [sys.executable, "-m", "cli.main", "demo"],
        cwd=workdir,
        env={**clean_environment(workdir), "PYTHONPATH": str(ROOT)},
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert result.returncode == 0, result.stderr
    assert "already exists, unchanged" in result.stdout and "0 new" in result.stdout

    def table(out: str) -> list[str]:
        return [line for line in out.splitlines() if line.startswith("P0")]

    assert table(result.stdout) == table(first)


def test_a_failing_evaluation_fails_alone_with_its_reason(thesis_study, monkeypatch):
    """A job whose evaluation raises is retried up to the cap, then failed; the rest succeed."""
    import service.running

    environ = thesis_study(PREFEVAL_MAX_ATTEMPTS="2", PREFEVAL_BROKER_URL="")
    real = service.running.evaluate
    calls = []

    def evaluate(*, demonstrations, **kwargs):
        calls.append([d.participant for d in demonstrations])
        if any(d.participant == "P02-unadaptable" for d in demonstrations):
            raise FloatingPointError("the reward diverged")
        return real(demonstrations=demonstrations, **kwargs)

    monkeypatch.setattr(service.running, "evaluate", evaluate)
    result = invoke(environ, "submit", "thesis-sample", str(THESIS / "participants.jsonl"))
    assert result.exit_code == 0, result.output
    # The chunk failed whole, so each job was tried alone; P02 twice (the cap), then failed.
    assert calls[0] == list(EXPECTED) and calls.count(["P02-unadaptable"]) == 2
    status = invoke(environ, "status", "thesis-sample")
    assert "succeeded 2, failed 1" in status.output
    assert "P02-unadaptable: failed after 2 attempt(s): FloatingPointError: the reward diverged" in status.output
    results = invoke(environ, "results", "thesis-sample", "--format", "jsonl")
    assert sorted(line.split('"participant": "')[1].split('"')[0] for line in results.output.splitlines()) == [
        "P01-adaptable", "P03-optimal"
    ]


def test_tracking_down_keeps_results_in_sql_until_sync(thesis_study, tmp_path):
    environ = thesis_study(MLFLOW_TRACKING_URI="http://127.0.0.1:9", PREFEVAL_TRACKING_TIMEOUT_SECONDS="1")
    result = invoke(environ, "submit", "thesis-sample", str(THESIS / "participants.jsonl"))
    assert result.exit_code == 0, result.output
    assert "not in MLflow yet" in result.output
    assert "3 evaluation(s) not yet in MLflow" in invoke(environ, "status", "thesis-sample").output
    down = CliRunner().invoke(cli, ["sync"], env=environ)
    assert down.exit_code != 0 and "0 evaluation(s) logged" in down.output
    environ["MLFLOW_TRACKING_URI"] = f"sqlite:///{tmp_path / 'm.db'}"  # the server is back
    up = invoke(environ, "sync")
    assert up.exit_code == 0 and "3 evaluation(s) logged to MLflow, 0 still pending" in up.output
    assert "0 evaluation(s) logged" in invoke(environ, "sync").output  # each once
    client = mlflow.MlflowClient(tracking_uri=environ["MLFLOW_TRACKING_URI"])
    runs = client.search_runs([client.get_experiment_by_name("thesis-sample").experiment_id])
    assert len([r for r in runs if "prefeval.evaluation_id" in r.data.tags]) == 3


def test_submit_refuses_a_bad_batch_whole(thesis_study, tmp_path):
    environ = thesis_study()
    bad = tmp_path / "bad.jsonl"
    sets = (THESIS / "participants.jsonl").read_text().splitlines()
    bad.write_text(
        "\n".join([*sets, '{"participant": "X9", "trajectories": [{"actions": ["Down", "Up", "Fly", "Left"]}]}'])
    )
    result = CliRunner().invoke(cli, ["submit", "thesis-sample", str(bad)], env=environ)
    assert result.exit_code != 0
    assert "participant X9, trajectory 1, step 3" in str(result.exception)
    assert "no evaluations in study thesis-sample yet" in invoke(environ, "results", "thesis-sample").output
    assert "queued 0, running 0, succeeded 0, failed 0" in invoke(environ, "status", "thesis-sample").output
    assert len(read_demonstration_file(bad)) == 4


def test_simulated_participants_round_trip_through_submit(thesis_study, tmp_path):
    """prefeval simulate → submit → results: every set is accepted, stored with its metadata,
    and results count how many verdicts are the simulated ones."""
    environ = thesis_study(PREFEVAL_CHUNK_SIZE="4")  # batches of 4, where evaluate takes all at once
    simulated = tmp_path / "simulated.jsonl"
    made = invoke(
        environ, "simulate", "--env", str(THESIS / "environment.yaml"), "--teachers", str(THESIS / "teachers.yaml"),
        "--seed", "3", "--out", str(simulated),
    )
    assert made.exit_code == 0, made.output
    sets = read_demonstration_file(simulated)
    result = invoke(environ, "submit", "thesis-sample", str(simulated))
    assert result.exit_code == 0, result.output
    assert f"{len(sets)} new" in result.output
    rows = [
        json.loads(line)
        for line in invoke(environ, "results", "thesis-sample", "--format", "jsonl").output.splitlines()
    ]
    assert {r["participant"] for r in rows} == {s.participant for s in sets}
    assert all(r["metadata"]["expected_verdict"] in ("adaptable", "unadaptable") for r in rows)
    matched = sum(r["verdict"] == r["metadata"]["expected_verdict"] for r in rows)
    table = invoke(environ, "results", "thesis-sample").output
    assert f"verdicts as expected: {matched} of {len(rows)} simulated participants" in table
    # The thesis-model participants chose a dime and a quarter: α 0.9, adaptable, as simulated.
    thesis_model = [r for r in rows if r["metadata"]["teacher"] == "thesis"]
    assert thesis_model and all(r["alpha"] == pytest.approx(0.9) and r["verdict"] == "adaptable" for r in thesis_model)
    # One answer on every path: the embedded submit stored what evaluate computes, bit for bit.
    db = Database(Settings.from_env(environ))
    try:
        assert_identical(stored(db), in_process(sets))
    finally:
        db.dispose()


def test_report_of_a_study_with_two_conditions(thesis_study, tmp_path):
    """The thesis study with conditions A (5 participants like P01) and B (3 like P02, 2 optimal)."""
    from scipy import stats

    environ = thesis_study()
    submit_conditions(environ, tmp_path)
    result = invoke(environ, "report", "thesis-sample", "--by", "condition", "--json")
    assert result.exit_code == 0, result.output
    report = json.loads(result.output)
    groups = {(g["by"], g["value"]): g for g in report["groups"]}
    assert (groups[("condition", "A")]["adaptable"], groups[("condition", "B")]["adaptable"]) == (5, 2)
    assert groups[("condition", "B")]["unadaptable"] == 3 and groups[("study", "all")]["participants"] == 10
    (comparison,) = report["comparisons"]
    assert comparison["fisher_p"] == pytest.approx(stats.fisher_exact([[5, 0], [2, 3]]).pvalue)
    assert comparison["mannwhitney_p"] == pytest.approx(
        stats.mannwhitneyu([0.9] * 5, [8 / 150] * 3 + [1.0] * 2, alternative="two-sided").pvalue
    )
    table = invoke(environ, "report", "thesis-sample", "--by", "condition").output
    assert "condition  A" in table and "fisher_p" in table


def test_results_are_one_row_per_participant_with_metadata_columns(thesis_study, tmp_path):
    environ = thesis_study()
    assert "no evaluations in study thesis-sample yet" in invoke(environ, "results", "thesis-sample").output
    empty = invoke(environ, "results", "thesis-sample", "--format", "csv").output.splitlines()
    assert empty[0].startswith("participant,alpha,beta,")  # the header even with no row
    p01, p02, _ = (json.loads(line) for line in (THESIS / "participants.jsonl").read_text().splitlines())
    first, again = tmp_path / "first.jsonl", tmp_path / "again.jsonl"
    first.write_text(json.dumps({**p02, "participant": "P", "metadata": {"condition": "A"}}))
    again.write_text(json.dumps({**p01, "participant": "P", "metadata": {"condition": "A"}}))
    for path in (first, again):
        assert invoke(environ, "submit", "thesis-sample", str(path)).exit_code == 0
    current = [
        json.loads(line)
        for line in invoke(environ, "results", "thesis-sample", "--format", "jsonl").output.splitlines()
    ]
    assert [(r["participant"], r["verdict"]) for r in current] == [("P", "adaptable")]  # its latest set
    every = invoke(environ, "results", "thesis-sample", "--all-sets", "--format", "jsonl").output.splitlines()
    assert len(every) == 2
    csv_lines = invoke(environ, "results", "thesis-sample", "--format", "csv").output.splitlines()
    assert csv_lines[0].split(",")[-1] == "metadata.condition" and csv_lines[1].endswith(",A")
    assert (
        len(
            invoke(
                environ, "results", "thesis-sample", "--metadata", "condition=A", "--format", "jsonl"
            ).output.splitlines()
        )
        == 1
    )
    none = invoke(environ, "results", "thesis-sample", "--metadata", "condition=B")
    assert "no participant of study thesis-sample matches the filter" in none.output


def test_each_set_is_resolved_once_from_submit_to_report(thesis_study, tmp_path, monkeypatch):
    """submit → worker → MLflow figure → report: a set's names become indices once, at the
    submit's check; the worker, the figures and the report read the form stored on its row."""
    import prefeval.demonstrations

    real = prefeval.demonstrations.resolve_demonstrations
    resolved: list[str] = []

    def counting(*, raw, **kwargs):
        resolved.append(raw.participant)
        return real(raw=raw, **kwargs)

    # Every name bound to it (resolve_batch calls it through its module), loaded or loaded later.
    for module in list(sys.modules.values()):
        if getattr(module, "resolve_demonstrations", None) is real:
            monkeypatch.setattr(module, "resolve_demonstrations", counting)
    environ = thesis_study()
    assert invoke(environ, "submit", "thesis-sample", str(THESIS / "participants.jsonl")).exit_code == 0
    out = tmp_path / "report"
    assert invoke(environ, "report", "thesis-sample", "--out", str(out)).exit_code == 0
    assert len(list((out / "participants").iterdir())) == len(EXPECTED)  # a figure each, with its paths
    client = mlflow.MlflowClient(tracking_uri=environ["MLFLOW_TRACKING_URI"])
    runs = client.search_runs([client.get_experiment_by_name("thesis-sample").experiment_id])
    logged = [r for r in runs if "prefeval.evaluation_id" in r.data.tags]
    assert len(logged) == len(EXPECTED) and all("prefeval.figure_error" not in r.data.tags for r in logged)
    assert sorted(resolved) == sorted(EXPECTED)
