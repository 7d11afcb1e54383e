"""service.tracking against a real MLflow store (a temporary SQLite file), on the thesis sample.

One store for the module: MLflow migrates a new SQLite database on first use (seconds).
Expected values come from ``evaluate()``, never typed in.
"""

from __future__ import annotations

import dataclasses
import importlib.metadata
import json
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from prefeval.demonstrations import read_demonstration_file, resolve_batch
from prefeval.environments import load_environment, load_spec, spec_hash
from prefeval.evaluation import EvaluationConfig, evaluate
from service import tracking
from service.render.figures import RewardFigure
from service.sync import with_figures
from service.tracking import (
    CURRENT_TAG,
    CURVE_METRICS,
    EVALUATION_TAG,
    SCALAR_METRICS,
    VIEW_NAME,
    VIEW_TAG,
    RunInput,
    Tracker,
    TrackingUnavailable,
    run_params,
    runs_table_url,
    software_tags,
)

ROOT = Path(__file__).resolve().parents[2]
THESIS = ROOT / "examples" / "thesis"
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
BATCH_ID = "0123456789abcdef"
DESCRIPTION = "The thesis sample: who went Down, Up, Right, Left, and who stayed."
HTTP_VARIABLES = (
    "MLFLOW_HTTP_REQUEST_TIMEOUT",
    "MLFLOW_HTTP_REQUEST_MAX_RETRIES",
    "MLFLOW_DISABLE_TELEMETRY",
    "MLFLOW_SUPPRESS_PRINTING_URL_TO_STDOUT",
)


@pytest.fixture(scope="module")
def thesis():
    mdp = load_environment(THESIS / "environment.yaml")
    raw = read_demonstration_file(THESIS / "participants.jsonl")
    sets = resolve_batch(mdp=mdp, raw_sets=raw, pad_with_stay=False)
    config = EvaluationConfig()
    evaluations = evaluate(mdp=mdp, demonstrations=sets, config=config)
    spec = load_spec(THESIS / "environment.yaml")
    items = [
        RunInput(
            evaluation=e,
            evaluation_id=100 + i,
            environment_hash=spec_hash(spec),
            config=config.to_dict(),
            batch_id=BATCH_ID,
            set_hash=r.content_hash(),
            demonstrations=r.to_json(),
            environment=spec,
        )
        for i, (e, r) in enumerate(zip(evaluations, raw, strict=True))
    ]
    # reward.png drawn as service.sync gives it to the tracker, with the resolved trajectories
    return mdp, with_figures(items, mdp, [s.trajectories for s in sets])


@pytest.fixture(scope="module")
def tracker(tmp_path_factory):
    """A Tracker on a fresh SQLite store in its own folder (artifacts in its mlruns/); the
    working directory is elsewhere, so nothing depends on it. The environment variables the
    Tracker sets are put back afterwards."""
    folder = tmp_path_factory.mktemp("mlflow")
    with pytest.MonkeyPatch.context() as mp:
        for name in HTTP_VARIABLES:  # recorded, so that leaving the block restores them
            if name in os.environ:
                mp.setenv(name, os.environ[name])
            else:
                mp.delenv(name, raising=False)
        mp.chdir(tmp_path_factory.mktemp("elsewhere"))
        yield Tracker(tracking_uri=f"sqlite:///{folder}/mlflow.db")


@pytest.fixture(scope="module")
def logged(tracker, thesis):
    """The thesis batch logged the way the worker does it: experiment, runs, log."""
    _, items = thesis
    experiment_id = tracker.experiment_id(study="thesis-sample", description=DESCRIPTION)
    run_ids = tracker.create_evaluation_runs(experiment_id=experiment_id, items=items)
    tracker.log_evaluation_runs(runs=list(zip(run_ids, items)))
    return experiment_id, run_ids


def client(tracker):
    return tracker._client


def history(tracker, run_id, key):
    return client(tracker).get_metric_history(run_id, key)


def artifacts(tracker, run_id) -> Path:
    """A run's artifact folder on the local store (under mlruns/ beside mlflow.db)."""
    uri = client(tracker).get_run(run_id).info.artifact_uri
    assert uri.startswith("mlflow-artifacts:/"), uri
    folder = tracker.artifact_root / uri[len("mlflow-artifacts:/"):]
    assert folder.is_dir(), folder
    return folder


def names(tracker, run_id) -> set[str]:
    return {p.name for p in artifacts(tracker, run_id).iterdir()}


# -- structure -----------------------------------------------------------------------------------
def test_one_experiment_per_study(tracker, logged):
    experiment_id, _ = logged
    assert tracker.experiment_id(study="thesis-sample") == experiment_id
    other = tracker.experiment_id(study="another study")
    assert other != experiment_id
    experiment = client(tracker).get_experiment(experiment_id)
    assert experiment.name == "thesis-sample"
    assert experiment.tags["prefeval.study"] == "thesis-sample"
    names_ = [e.name for e in client(tracker).search_experiments()]
    assert names_.count("thesis-sample") == 1


def test_the_experiment_is_classic_with_the_study_description_and_a_view(tracker, logged, thesis):
    experiment_id, _ = logged
    tags = client(tracker).get_experiment(experiment_id).tags
    path = f"#/experiments/{experiment_id}/runs?workflowType=machine_learning&viewStateShareKey=prefeval"
    # The description, then the link to the saved view (MLflow opens it on no page by itself).
    assert tags["mlflow.note.content"].startswith(DESCRIPTION + "\n\n[")
    assert f"]({path})" in tags["mlflow.note.content"]
    assert tags["mlflow.experimentKind"] == "custom_model_development"
    envelope = json.loads(tags[VIEW_TAG])  # MLflow's saved view: named, so its Views menu lists it
    assert envelope["name"] == VIEW_NAME and isinstance(envelope["createdAt"], int)
    view = json.loads(envelope["state"])
    assert {"metrics.`alpha`", "metrics.`beta`", "tags.`verdict`"} <= set(view["selectedColumns"])
    (chart,) = view["compareRunCharts"]  # α against β, in the UI's own chart configuration
    assert chart["type"] == "SCATTER" and (chart["xaxis"]["key"], chart["yaxis"]["key"]) == ("beta", "alpha")
    assert chart["metricSectionId"] in {section["uuid"] for section in view["compareRunSections"]}
    assert view["searchFilter"] == "tags.`prefeval.current` = 'true'"
    # The view lists exactly the current evaluations: MLflow's own search with its filter.
    shown = client(tracker).search_runs([experiment_id], filter_string=view["searchFilter"])
    assert sorted(r.info.run_id for r in shown) == sorted(logged[1])
    # Every metadata key of the sample became a column.
    _, items = thesis
    for key in {k for item in items for k in item.evaluation.metadata}:
        assert f"tags.`metadata.{key}`" in view["selectedColumns"]
    url = runs_table_url(experiment_id=experiment_id, base="http://127.0.0.1:5000/")
    assert url == f"http://127.0.0.1:5000/{path}"


def test_a_view_an_older_prefeval_saved_is_rewritten_with_its_columns(tracker):
    experiment_id = tracker.experiment_id(study="older view")
    older = {"selectedColumns": ["metrics.`alpha`", "tags.`metadata.condition`"], "searchFilter": ""}
    client(tracker).set_experiment_tag(experiment_id, VIEW_TAG, json.dumps(older))
    tracker.experiment_id(study="older view")
    state = json.loads(json.loads(client(tracker).get_experiment(experiment_id).tags[VIEW_TAG])["state"])
    assert state["selectedColumns"][-1] == "tags.`metadata.condition`" and state["compareRunCharts"]


def test_a_study_named_like_another_studys_report_is_refused(tracker, tmp_path):
    (tmp_path / "report.html").write_text("<html></html>")
    tracker.log_study_report(study="clash", folder=tmp_path)
    with pytest.raises(TrackingUnavailable, match="'clash · report' is study 'clash''s report"):
        tracker.experiment_id(study="clash · report")


def test_one_top_level_run_per_participant(tracker, thesis, logged):
    _, items = thesis
    experiment_id, run_ids = logged
    assert len(run_ids) == len(set(run_ids)) == len(items)
    runs = client(tracker).search_runs([experiment_id], filter_string=f"tags.`prefeval.batch_id` = '{BATCH_ID}'")
    assert sorted(r.info.run_id for r in runs) == sorted(run_ids)
    for run_id, item in zip(run_ids, items):
        run = client(tracker).get_run(run_id)
        assert run.info.run_name == item.evaluation.participant
        assert run.info.status == "FINISHED"
        tags = run.data.tags
        assert "mlflow.parentRunId" not in tags
        assert tags[EVALUATION_TAG] == str(item.evaluation_id)
        assert tags["prefeval.batch_id"] == BATCH_ID
        assert tags[CURRENT_TAG] == "true"
        # The run page lists tags as set: the verdict first; nothing the run already says
        # (its name is the participant, MLflow's source tags the software).
        shown = [k for k in tags if not k.startswith("mlflow.")]
        assert shown[0] == "verdict" and tags["verdict"] == item.evaluation.verdict
        assert {"participant", "prefeval.kind", "prefeval.version", "prefeval.commit"}.isdisjoint(tags)
        assert tags["mlflow.runColor"] == tracking.VERDICT_COLOURS[item.evaluation.verdict]
        e = item.evaluation  # the run page's description: one line
        assert tags["mlflow.note.content"] == (
            f"{e.participant}: {e.verdict}, α {e.alpha:.4g}, β {e.beta:.4g}, learner {e.learner}"
        )
        for key, value in item.evaluation.metadata.items():
            assert tags[f"metadata.{key}"] == value


def test_version_and_commit_on_each_run(tracker, logged):
    """The commit is this checkout's (HEAD when the process first asked, so HEAD or an ancestor
    of it: others may commit while the suite runs)."""
    _, run_ids = logged
    for run_id in run_ids:
        tags = client(tracker).get_run(run_id).data.tags
        assert tags["mlflow.source.name"] == f"prefeval {importlib.metadata.version('prefeval')}"
        if (ROOT / ".git").exists():
            commit = tags["mlflow.source.git.commit"]
            ancestor = subprocess.run(["git", "merge-base", "--is-ancestor", commit, "HEAD"], cwd=ROOT)
            assert ancestor.returncode == 0, commit


def test_the_commit_without_git_comes_from_the_environment(monkeypatch):
    monkeypatch.setattr(tracking, "_git_commit", lambda: None)
    software_tags.cache_clear()
    try:
        monkeypatch.setenv("PREFEVAL_COMMIT", "abc123")
        assert software_tags()["mlflow.source.git.commit"] == "abc123"
        software_tags.cache_clear()
        monkeypatch.delenv("PREFEVAL_COMMIT")
        tags = software_tags()
        assert "mlflow.source.git.commit" not in tags and tags["mlflow.source.name"].startswith("prefeval ")
    finally:
        software_tags.cache_clear()


# -- content -------------------------------------------------------------------------------------
def test_metrics_are_the_evaluation_figures(tracker, thesis, logged):
    _, items = thesis
    _, run_ids = logged
    by_participant = {item.evaluation.participant: item.evaluation for item in items}
    assert by_participant["P01-adaptable"].alpha == pytest.approx(0.9)  # the sample is what we think
    for run_id, item in zip(run_ids, items):
        e = item.evaluation
        metrics = client(tracker).get_run(run_id).data.metrics
        # α and β first (the run page lists them as logged), each to 6 significant digits
        assert list(metrics)[:2] == ["alpha", "beta"]
        for key in SCALAR_METRICS:
            assert metrics[key] == float(f"{getattr(e, key):.6g}"), key
            assert metrics[key] == pytest.approx(float(getattr(e, key)), rel=1e-5), key
        assert metrics["beta"] == 0.766667  # 115 / 150, as prefeval results prints it
        assert metrics["iterations"] == e.iterations


def test_training_curve_is_one_step_per_iteration(tracker, thesis, logged):
    _, items = thesis
    _, run_ids = logged
    for run_id, item in zip(run_ids, items):
        e = item.evaluation
        assert len(e.training_curve.loss) == len(e.training_curve.visitation_gap) == e.iterations
        for key in CURVE_METRICS:  # comparison_loss: empty, the sample learns from demonstrations
            values = getattr(e.training_curve, key)
            points = sorted(history(tracker, run_id, key), key=lambda m: m.step)
            assert [m.step for m in points] == list(range(1, len(values) + 1))
            np.testing.assert_allclose([m.value for m in points], values, rtol=1e-12)
        for key in SCALAR_METRICS:
            assert len(history(tracker, run_id, key)) == 1


def test_params_are_the_settings_that_applied(tracker, thesis, logged):
    _, items = thesis
    _, run_ids = logged
    config = items[0].config
    for run_id, item in zip(run_ids, items):
        data = client(tracker).get_run(run_id).data
        p = data.params
        assert p["irl.learning_rate"] == str(config["irl"]["learning_rate"])
        assert json.loads(p["irl.hidden_sizes"]) == config["irl"]["hidden_sizes"]
        assert p["irl.iterations"] == str(config["irl"]["iterations"])
        assert p["solver"] == config["solver"] == "value_iteration"
        assert p["reward_observability"] == config["reward_observability"]
        assert p["environment_hash"] == item.environment_hash
        # Nothing the run did not use, nothing unset, nothing that is not a setting.
        assert not [k for k in p if k.startswith(("q_learning.", "metadata.", "comparisons."))]
        assert {"beta", "known", "participant", "max_optimality_gap"}.isdisjoint(p)
        assert "null" not in p.values()
        assert data.tags["verdict"] == item.evaluation.verdict
        assert data.tags["preference_case"] == item.evaluation.preference_case


def test_q_learning_and_a_fixed_beta_are_params_when_they_apply(thesis):
    _, items = thesis
    config = {**items[0].config, "solver": "q_learning", "beta": 0.5}
    params = run_params(dataclasses.replace(items[0], config=config))
    assert params["solver"] == "q_learning"
    assert params["q_learning.episodes"] == str(config["q_learning"]["episodes"])
    assert params["max_optimality_gap"] == str(config["max_optimality_gap"])
    assert params["fixed_beta"] == "0.5" and "beta" not in params
    assert "q_learning.discount" not in params  # unset (null): the MDP's own


def test_the_demonstrations_are_the_dataset_input(tracker, thesis, logged):
    _, items = thesis
    _, run_ids = logged
    for run_id, item in zip(run_ids, items):
        (dataset_input,) = client(tracker).get_run(run_id).inputs.dataset_inputs
        dataset = dataset_input.dataset
        assert dataset.name == "demonstrations"
        assert dataset.digest == item.set_hash[:36]
        assert json.loads(dataset.source) == {"environment_hash": item.environment_hash, "set_hash": item.set_hash}
        assert json.loads(dataset.profile)["trajectories"] == len(item.demonstrations["trajectories"])


def test_artifacts_with_the_reward_figure(tracker, thesis, logged):
    _, items = thesis
    _, run_ids = logged
    for run_id in run_ids:
        assert {
            "learned_reward.npy", "learned_policy.npy", "evaluation.json", "reward.png", "environment.json",
            "demonstrations.json",
        } <= names(tracker, run_id)
    run_id, item = run_ids[0], items[0]
    folder = artifacts(tracker, run_id)
    assert folder.is_relative_to(tracker.artifact_root)  # beside the store, not in the working directory
    png = (folder / "reward.png").read_bytes()
    assert png.startswith(PNG_SIGNATURE) and len(png) > 10_000
    np.testing.assert_array_equal(np.load(folder / "learned_reward.npy"), item.evaluation.learned_reward)
    policy = np.load(folder / "learned_policy.npy")
    assert policy.dtype == np.int8
    np.testing.assert_array_equal(policy, item.evaluation.learned_policy)
    assert json.loads((folder / "evaluation.json").read_text())["alpha"] == pytest.approx(item.evaluation.alpha)
    assert json.loads((folder / "environment.json").read_text()) == item.environment
    assert json.loads((folder / "demonstrations.json").read_text()) == item.demonstrations


def test_no_figure_without_a_grid(tracker, thesis):
    mdp, items = thesis
    flat = dataclasses.replace(mdp, cells=None, grid_shape=None)
    (item,) = with_figures([dataclasses.replace(items[0], files={})], flat)
    assert not item.files and item.figure_error is None
    experiment_id = tracker.experiment_id(study="no grid")
    (run_id,) = tracker.create_evaluation_runs(experiment_id=experiment_id, items=[item])
    tracker.log_evaluation_runs(runs=[(run_id, item)])
    assert "reward.png" not in names(tracker, run_id) and "learned_reward.npy" in names(tracker, run_id)


def test_a_resubmitted_participant_has_one_current_run(tracker, thesis):
    _, items = thesis
    experiment_id = tracker.experiment_id(study="resubmitted")
    first = dataclasses.replace(items[0], evaluation_id=1, batch_id="first")
    (old,) = tracker.create_evaluation_runs(experiment_id=experiment_id, items=[first])
    tracker.log_evaluation_runs(runs=[(old, first)])
    second = dataclasses.replace(items[0], evaluation_id=2, batch_id="second", superseded=(old,))
    (new,) = tracker.create_evaluation_runs(experiment_id=experiment_id, items=[second])
    tracker.log_evaluation_runs(runs=[(new, second)])
    assert client(tracker).get_run(old).data.tags[CURRENT_TAG] == "false"
    assert client(tracker).get_run(new).data.tags[CURRENT_TAG] == "true"
    current = client(tracker).search_runs([experiment_id], filter_string=f"tags.`{CURRENT_TAG}` = 'true'")
    assert [r.info.run_id for r in current] == [new]
    # Deleted in MLflow's sense: the table it opens lists the current run only, and the old
    # one is still there (State: Deleted), complete.
    assert [r.info.run_id for r in client(tracker).search_runs([experiment_id])] == [new]
    retired = client(tracker).get_run(old)
    assert retired.info.lifecycle_stage == "deleted" and "alpha" in retired.data.metrics


def test_a_run_retired_before_it_was_logged_is_logged_then_retired(tracker, thesis):
    """Two batches of one participant logged newest first: the older run, made but not yet
    logged, is retired by the newer one, then logged all the same."""
    _, items = thesis
    experiment_id = tracker.experiment_id(study="out of order")
    first = dataclasses.replace(items[0], evaluation_id=1, batch_id="first", current=False)
    (old,) = tracker.create_evaluation_runs(experiment_id=experiment_id, items=[first])
    second = dataclasses.replace(items[0], evaluation_id=2, batch_id="second", superseded=(old,))
    (new,) = tracker.create_evaluation_runs(experiment_id=experiment_id, items=[second])
    tracker.log_evaluation_runs(runs=[(new, second)])
    tracker.log_evaluation_runs(runs=[(old, first)])
    retired = client(tracker).get_run(old)
    assert retired.info.lifecycle_stage == "deleted" and retired.info.status == "FINISHED"
    assert "alpha" in retired.data.metrics and retired.data.tags[CURRENT_TAG] == "false"
    assert [r.info.run_id for r in client(tracker).search_runs([experiment_id])] == [new]


def test_the_study_report_is_one_run_whatever_the_number_of_calls(tracker, tmp_path):
    report = tmp_path / "report"
    (report / "figures").mkdir(parents=True)
    (report / "report.html").write_text("<html><body>α</body></html>")
    (report / "figures" / "alpha.png").write_bytes(PNG_SIGNATURE + b"0" * 100)
    (report / "participants.csv").write_text("participant,alpha\nP01,0.9\n")
    first = tracker.log_study_report(study="reported", folder=report, description="a study with a report")
    (report / "report.html").write_text("<html><body>β</body></html>")
    again = tracker.log_study_report(study="reported", folder=report)
    assert again == first
    experiment_id = tracker.experiment_id(study="reported")
    assert client(tracker).search_runs([experiment_id]) == []  # not a row among the participants
    report_experiment = client(tracker).get_experiment_by_name("reported · report")
    assert tracker.report_experiment(experiment_id) == report_experiment.experiment_id
    runs = client(tracker).search_runs([report_experiment.experiment_id])
    assert [r.info.run_id for r in runs] == [first]
    run = runs[0]
    assert run.info.run_name == "study report" and run.info.status == "FINISHED"
    assert run.data.tags["prefeval.kind"] == "study-report"
    note = report_experiment.tags["mlflow.note.content"]
    assert "prefeval report reported" in note and f"#/experiments/{experiment_id}/runs?" in note
    folder = artifacts(tracker, first)
    assert (folder / "report.html").read_text() == "<html><body>β</body></html>"
    assert (folder / "figures" / "alpha.png").read_bytes().startswith(PNG_SIGNATURE)
    assert (folder / "participants.csv").exists()
    note = client(tracker).get_experiment(experiment_id).tags["mlflow.note.content"]
    assert note.startswith("a study with a report\n\n")
    with pytest.raises(ValueError, match="does not exist"):
        tracker.log_study_report(study="reported", folder=tmp_path / "nothing")


# -- retries -------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def retry_study(tracker):
    return tracker.experiment_id(study="retries")


def test_relogging_a_finished_run_changes_nothing(tracker, thesis, retry_study):
    _, items = thesis
    (run_id,) = tracker.create_evaluation_runs(experiment_id=retry_study, items=items[:1])
    for _ in range(2):
        tracker.log_evaluation_runs(runs=[(run_id, items[0])])
    assert len(history(tracker, run_id, "alpha")) == 1
    assert len(history(tracker, run_id, "loss")) == items[0].evaluation.iterations
    assert len(client(tracker).get_run(run_id).inputs.dataset_inputs) == 1


def test_retry_after_a_partial_failure_logs_each_metric_once(tracker, thesis, retry_study):
    """Two runs left unfinished by a failed attempt: one with its one-value metrics and no
    curve (MLflow split the batch, the second part failed), one with only the first steps of
    its curve. The retry, from another Tracker (a new process), completes both."""
    from mlflow.entities import Metric

    _, items = thesis
    batch = [dataclasses.replace(item, batch_id="partial") for item in items[1:3]]
    done, partial = tracker.create_evaluation_runs(experiment_id=retry_study, items=batch)
    now = int(time.time() * 1000)
    e = batch[0].evaluation
    client(tracker).log_batch(done, metrics=[Metric(k, float(getattr(e, k)), now, 0) for k in SCALAR_METRICS])
    first = batch[1].evaluation.training_curve.loss[:5]
    client(tracker).log_batch(partial, metrics=[Metric("loss", v, now, step) for step, v in enumerate(first, start=1)])

    retry = Tracker(tracking_uri=tracker.tracking_uri)
    retry.log_evaluation_runs(runs=[(done, batch[0]), (partial, batch[1])])
    for run_id, item in ((done, batch[0]), (partial, batch[1])):
        run = client(tracker).get_run(run_id)
        assert run.info.status == "FINISHED"
        assert "reward.png" in names(tracker, run_id)
        assert len(history(tracker, run_id, "alpha")) == 1
        assert run.data.metrics["alpha"] == pytest.approx(item.evaluation.alpha)
    # Each curve whole, each step once.
    for run_id, item in ((done, batch[0]), (partial, batch[1])):
        steps = sorted(m.step for m in history(tracker, run_id, "loss"))
        assert steps == list(range(1, item.evaluation.iterations + 1))


def test_creating_runs_again_reuses_them(tracker, thesis):
    """A worker that crashed after creating runs, before storing their ids, gets them back."""
    _, items = thesis
    experiment_id = tracker.experiment_id(study="reuse")
    first = tracker.create_evaluation_runs(experiment_id=experiment_id, items=items)
    again = tracker.create_evaluation_runs(experiment_id=experiment_id, items=items[::-1])
    assert again == first[::-1]
    assert len(client(tracker).search_runs([experiment_id])) == len(items)


def test_a_refused_request_is_tracking_unavailable(tracker, thesis):
    _, items = thesis
    with pytest.raises(TrackingUnavailable) as caught:
        tracker.log_evaluation_runs(runs=[("0" * 32, items[0])])
    message = caught.value.detail
    assert "\n" not in message and "sqlite:///" in message and "sqlite" not in str(caught.value)


# -- an unreachable server -----------------------------------------------------------------------
@pytest.fixture
def http_environment(monkeypatch):
    """Put back the process-wide variables a Tracker sets."""
    for name in HTTP_VARIABLES:
        if name in os.environ:
            monkeypatch.setenv(name, os.environ[name])
        else:
            monkeypatch.delenv(name, raising=False)


def test_a_closed_port_fails_fast(http_environment):
    timeout = 2.0
    tracker = Tracker(tracking_uri="http://user:secret@127.0.0.1:9", timeout_seconds=timeout)
    for call in (tracker.check, lambda: tracker.experiment_id(study="s")):
        begin = time.monotonic()
        with pytest.raises(TrackingUnavailable) as caught:
            call()
        assert time.monotonic() - begin < timeout + 3
        message = caught.value.detail
        assert "127.0.0.1:9" in message and "\n" not in message
        assert "secret" not in message


def test_a_server_that_never_answers_fails_within_the_timeout(http_environment):
    """The port accepts connections (the kernel's backlog) but nothing ever replies."""
    with socket.socket() as server:
        server.bind(("127.0.0.1", 0))
        server.listen(16)
        port = server.getsockname()[1]
        tracker = Tracker(tracking_uri=f"http://127.0.0.1:{port}", timeout_seconds=1.0)
        begin = time.monotonic()
        with pytest.raises(TrackingUnavailable):
            tracker.check()
        elapsed = time.monotonic() - begin
    assert 0.9 < elapsed < 1.0 + 3


def test_importing_tracking_does_not_import_mlflow():
    code = "import sys, service.tracking; assert 'mlflow' not in sys.modules and 'matplotlib' not in sys.modules"
    subprocess.run([sys.executable, "-c", code], cwd=ROOT, check=True, timeout=60)


def test_a_figure_that_fails_does_not_stop_the_run(tracker, thesis, monkeypatch):
    mdp, items = thesis

    def broken(self, evaluation, **_):
        raise ValueError("no figure today")

    monkeypatch.setattr(RewardFigure, "render", broken)
    (item,) = with_figures([dataclasses.replace(items[0], files={})], mdp)
    experiment_id = tracker.experiment_id(study="broken figure")
    (run_id,) = tracker.create_evaluation_runs(experiment_id=experiment_id, items=[item])
    tracker.log_evaluation_runs(runs=[(run_id, item)])
    run = client(tracker).get_run(run_id)
    assert run.info.status == "FINISHED" and run.data.metrics["alpha"] == pytest.approx(items[0].evaluation.alpha)
    assert "no figure today" in run.data.tags["prefeval.figure_error"]
    assert "reward.png" not in names(tracker, run_id) and "environment.json" in names(tracker, run_id)
