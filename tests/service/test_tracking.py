"""service.tracking against a real MLflow store (a temporary SQLite file), on the thesis sample.

One store for the module: MLflow migrates a new SQLite database on first use (seconds).
Expected values come from ``evaluate()``, never typed in.
"""

from __future__ import annotations

import dataclasses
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
from service.figures import RewardFigure
from service.tracking import (
    CURVE_METRICS,
    EVALUATION_TAG,
    PARENT_TAG,
    SCALAR_METRICS,
    RunInput,
    Tracker,
    TrackingUnavailable,
)

ROOT = Path(__file__).resolve().parents[2]
THESIS = ROOT / "examples" / "thesis"
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
BATCH_ID = "0123456789abcdef"
HTTP_VARIABLES = (
    "MLFLOW_HTTP_REQUEST_TIMEOUT",
    "MLFLOW_HTTP_REQUEST_MAX_RETRIES",
    "MLFLOW_DISABLE_TELEMETRY",
    "MLFLOW_SUPPRESS_PRINTING_URL_TO_STDOUT",
)


@pytest.fixture(scope="module")
def thesis():
    mdp = load_environment(THESIS / "environment.yaml")
    sets = resolve_batch(mdp=mdp, raw_sets=read_demonstration_file(THESIS / "participants.jsonl"), pad_with_stay=False)
    config = EvaluationConfig()
    evaluations = evaluate(mdp=mdp, demonstrations=sets, config=config)
    items = [
        RunInput(
            evaluation=e,
            evaluation_id=100 + i,
            environment_hash=spec_hash(load_spec(THESIS / "environment.yaml")),
            config=config.to_dict(),
            batch_id=BATCH_ID,
        )
        for i, e in enumerate(evaluations)
    ]
    return mdp, items


@pytest.fixture(scope="module")
def tracker(tmp_path_factory):
    """A Tracker on a fresh SQLite store; the working directory is the store's folder, so that
    MLflow's default artifact root (./mlruns) lands there too. The environment variables the
    Tracker sets are put back afterwards."""
    folder = tmp_path_factory.mktemp("mlflow")
    with pytest.MonkeyPatch.context() as mp:
        for name in HTTP_VARIABLES:  # recorded, so that leaving the block restores them
            if name in os.environ:
                mp.setenv(name, os.environ[name])
            else:
                mp.delenv(name, raising=False)
        mp.chdir(folder)
        yield Tracker(tracking_uri=f"sqlite:///{folder}/mlflow.db")


@pytest.fixture(scope="module")
def logged(tracker, thesis):
    """The thesis batch logged the way the worker does it: experiment, batch run, runs, log."""
    mdp, items = thesis
    experiment_id = tracker.experiment_id(study="thesis-sample")
    parent = tracker.batch_run(experiment_id=experiment_id, batch_id=BATCH_ID, study="thesis-sample", n_sets=len(items))
    run_ids = tracker.create_evaluation_runs(experiment_id=experiment_id, parent_run_id=parent, items=items)
    tracker.log_evaluation_runs(runs=list(zip(run_ids, items)), mdp=mdp)
    return experiment_id, parent, run_ids


def client(tracker):
    return tracker._client


def history(tracker, run_id, key):
    return client(tracker).get_metric_history(run_id, key)


# -- structure -----------------------------------------------------------------------------------
def test_one_experiment_per_study(tracker, logged):
    experiment_id, _, _ = logged
    assert tracker.experiment_id(study="thesis-sample") == experiment_id
    other = tracker.experiment_id(study="another study")
    assert other != experiment_id
    experiment = client(tracker).get_experiment(experiment_id)
    assert experiment.name == "thesis-sample"
    assert experiment.tags["prefeval.study"] == "thesis-sample"
    names = [e.name for e in client(tracker).search_experiments()]
    assert names.count("thesis-sample") == 1


def test_batch_parent_run(tracker, logged):
    experiment_id, parent, _ = logged
    run = client(tracker).get_run(parent)
    assert run.info.experiment_id == experiment_id
    assert run.info.run_name == f"batch {BATCH_ID[:8]}"
    assert run.data.tags["prefeval.batch_id"] == BATCH_ID
    assert run.data.tags["prefeval.study"] == "thesis-sample"
    assert PARENT_TAG not in run.data.tags
    # Given its id, batch_run makes nothing new.
    again = tracker.batch_run(
        experiment_id=experiment_id, batch_id=BATCH_ID, study="thesis-sample", n_sets=3, run_id=parent
    )
    assert again == parent
    batch_runs = client(tracker).search_runs([experiment_id], filter_string=f"tags.`prefeval.batch_id` = '{BATCH_ID}'")
    assert len([r for r in batch_runs if PARENT_TAG not in r.data.tags]) == 1


def test_one_nested_run_per_participant(tracker, thesis, logged):
    _, items = thesis
    experiment_id, parent, run_ids = logged
    assert len(run_ids) == len(set(run_ids)) == len(items)
    children = client(tracker).search_runs([experiment_id], filter_string=f"tags.`{PARENT_TAG}` = '{parent}'")
    assert sorted(r.info.run_id for r in children) == sorted(run_ids)
    for run_id, item in zip(run_ids, items):
        run = client(tracker).get_run(run_id)
        assert run.info.run_name == item.evaluation.participant
        assert run.info.status == "FINISHED"
        assert run.data.tags[PARENT_TAG] == parent
        assert run.data.tags[EVALUATION_TAG] == str(item.evaluation_id)
        assert run.data.tags["participant"] == item.evaluation.participant


# -- content -------------------------------------------------------------------------------------
def test_metrics_are_the_evaluation_figures(tracker, thesis, logged):
    _, items = thesis
    _, _, run_ids = logged
    by_participant = {item.evaluation.participant: item.evaluation for item in items}
    assert by_participant["P01-adaptable"].alpha == pytest.approx(0.9)  # the sample is what we think
    for run_id, item in zip(run_ids, items):
        e = item.evaluation
        metrics = client(tracker).get_run(run_id).data.metrics
        for key in SCALAR_METRICS:
            assert metrics[key] == pytest.approx(float(getattr(e, key)), rel=1e-12), key
        assert metrics["alpha"] == pytest.approx(e.alpha)
        assert metrics["iterations"] == e.iterations


def test_training_curve_is_one_step_per_iteration(tracker, thesis, logged):
    _, items = thesis
    _, _, run_ids = logged
    for run_id, item in zip(run_ids, items):
        e = item.evaluation
        curve = {"loss": e.training_curve.loss, "visitation_gap": e.training_curve.visitation_gap}
        for key in CURVE_METRICS:
            points = sorted(history(tracker, run_id, key), key=lambda m: m.step)
            assert len(points) == e.iterations
            assert [m.step for m in points] == list(range(1, e.iterations + 1))
            np.testing.assert_allclose([m.value for m in points], curve[key], rtol=1e-12)
        for key in SCALAR_METRICS:
            assert len(history(tracker, run_id, key)) == 1


def test_params_and_tags(tracker, thesis, logged):
    _, items = thesis
    _, _, run_ids = logged
    config = items[0].config
    for run_id, item in zip(run_ids, items):
        data = client(tracker).get_run(run_id).data
        p = data.params
        assert p["irl.learning_rate"] == str(config["irl"]["learning_rate"])
        assert json.loads(p["irl.hidden_sizes"]) == config["irl"]["hidden_sizes"]
        assert p["irl.iterations"] == str(config["irl"]["iterations"])
        assert p["solver"] == config["solver"]
        assert p["reward_observability"] == config["reward_observability"]
        assert p["beta"] == "null"  # unset: eq. 3.1
        assert p["environment_hash"] == item.environment_hash
        assert p["participant"] == item.evaluation.participant
        for key, value in item.evaluation.metadata.items():
            assert p[f"metadata.{key}"] == value
        assert data.tags["verdict"] == item.evaluation.verdict
        assert data.tags["preference_case"] == item.evaluation.preference_case
        assert data.tags["participant"] == item.evaluation.participant


def test_artifacts_with_the_reward_figure(tracker, thesis, logged, tmp_path):
    _, items = thesis
    _, _, run_ids = logged
    for run_id in run_ids:
        names = {f.path for f in client(tracker).list_artifacts(run_id)}
        assert {"learned_reward.npy", "learned_policy.npy", "evaluation.json", "reward.png"} <= names
    run_id, item = run_ids[0], items[0]
    folder = Path(client(tracker).download_artifacts(run_id, "", str(tmp_path)))
    png = (folder / "reward.png").read_bytes()
    assert png.startswith(PNG_SIGNATURE) and len(png) > 10_000
    np.testing.assert_array_equal(np.load(folder / "learned_reward.npy"), item.evaluation.learned_reward)
    policy = np.load(folder / "learned_policy.npy")
    assert policy.dtype == np.int8
    np.testing.assert_array_equal(policy, item.evaluation.learned_policy)
    assert json.loads((folder / "evaluation.json").read_text())["alpha"] == pytest.approx(item.evaluation.alpha)


def test_no_figure_without_a_grid(tracker, thesis):
    mdp, items = thesis
    flat = dataclasses.replace(mdp, cells=None, grid_shape=None)
    experiment_id = tracker.experiment_id(study="no grid")
    parent = tracker.batch_run(experiment_id=experiment_id, batch_id="flat", study="no grid", n_sets=1)
    (run_id,) = tracker.create_evaluation_runs(experiment_id=experiment_id, parent_run_id=parent, items=items[:1])
    tracker.log_evaluation_runs(runs=[(run_id, items[0])], mdp=flat)
    names = {f.path for f in client(tracker).list_artifacts(run_id)}
    assert "reward.png" not in names and "learned_reward.npy" in names


# -- retries -------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def retry_batch(tracker):
    experiment_id = tracker.experiment_id(study="retries")
    parent = tracker.batch_run(experiment_id=experiment_id, batch_id="retry-batch", study="retries", n_sets=3)
    return experiment_id, parent


def test_relogging_a_finished_run_changes_nothing(tracker, thesis, retry_batch):
    mdp, items = thesis
    experiment_id, parent = retry_batch
    (run_id,) = tracker.create_evaluation_runs(experiment_id=experiment_id, parent_run_id=parent, items=items[:1])
    for _ in range(2):
        tracker.log_evaluation_runs(runs=[(run_id, items[0])], mdp=mdp)
    assert len(history(tracker, run_id, "alpha")) == 1
    assert len(history(tracker, run_id, "loss")) == items[0].evaluation.iterations


def test_retry_after_a_partial_failure_logs_each_metric_once(tracker, thesis, retry_batch):
    """Two runs left unfinished by a failed attempt: one with every metric in (the artifacts
    failed), one with only the first steps of its curve. The retry completes both."""
    from mlflow.entities import Metric

    mdp, items = thesis
    experiment_id, parent = retry_batch
    done, partial = tracker.create_evaluation_runs(experiment_id=experiment_id, parent_run_id=parent, items=items[1:3])
    now = int(time.time() * 1000)
    e = items[1].evaluation
    client(tracker).log_batch(done, metrics=[Metric(k, float(getattr(e, k)), now, 0) for k in SCALAR_METRICS])
    first = items[2].evaluation.training_curve.loss[:5]
    client(tracker).log_batch(partial, metrics=[Metric("loss", v, now, step) for step, v in enumerate(first, start=1)])

    tracker.log_evaluation_runs(runs=[(done, items[1]), (partial, items[2])], mdp=mdp)
    for run_id, item in ((done, items[1]), (partial, items[2])):
        run = client(tracker).get_run(run_id)
        assert run.info.status == "FINISHED"
        assert "reward.png" in {f.path for f in client(tracker).list_artifacts(run_id)}
        assert len(history(tracker, run_id, "alpha")) == 1
        assert run.data.metrics["alpha"] == pytest.approx(item.evaluation.alpha)
    # The run that had every metric got none again, not even its curve.
    assert history(tracker, done, "loss") == []
    steps = sorted(m.step for m in history(tracker, partial, "loss"))
    assert steps == list(range(1, items[2].evaluation.iterations + 1))


def test_creating_runs_again_reuses_them(tracker, thesis):
    """A worker that crashed after creating runs, before storing their ids, gets them back."""
    _, items = thesis
    experiment_id = tracker.experiment_id(study="reuse")
    parent = tracker.batch_run(experiment_id=experiment_id, batch_id="reuse-batch", study="reuse", n_sets=3)
    first = tracker.create_evaluation_runs(experiment_id=experiment_id, parent_run_id=parent, items=items)
    again = tracker.create_evaluation_runs(experiment_id=experiment_id, parent_run_id=parent, items=items[::-1])
    assert again == first[::-1]
    children = client(tracker).search_runs([experiment_id], filter_string=f"tags.`{PARENT_TAG}` = '{parent}'")
    assert len(children) == len(items)


def test_a_refused_request_is_tracking_unavailable(tracker, thesis):
    mdp, items = thesis
    with pytest.raises(TrackingUnavailable) as caught:
        tracker.log_evaluation_runs(runs=[("0" * 32, items[0])], mdp=mdp)
    message = str(caught.value)
    assert "\n" not in message and "sqlite:///" in message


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
        message = str(caught.value)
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

    def broken(self, evaluation):
        raise ValueError("no figure today")

    monkeypatch.setattr(RewardFigure, "render", broken)
    experiment_id = tracker.experiment_id(study="broken figure")
    parent = tracker.batch_run(experiment_id=experiment_id, batch_id="broken", study="broken figure", n_sets=1)
    (run_id,) = tracker.create_evaluation_runs(experiment_id=experiment_id, parent_run_id=parent, items=items[:1])
    tracker.log_evaluation_runs(runs=[(run_id, items[0])], mdp=mdp)
    run = client(tracker).get_run(run_id)
    assert run.info.status == "FINISHED" and run.data.metrics["alpha"] == pytest.approx(items[0].evaluation.alpha)
    assert "no figure today" in run.data.tags["prefeval.figure_error"]
    assert "reward.png" not in {f.path for f in client(tracker).list_artifacts(run_id)}
