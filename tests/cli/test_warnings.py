"""Mistakes a researcher makes in the first week answered with an error that says what to do:
a misspelled key (grouping, filter, YAML), a file with problems of several kinds, an empty
database, a byte-order mark, a study file given to ``evaluate --config``."""

from __future__ import annotations

import codecs
import json
from pathlib import Path

import pytest
import yaml

from service.jobs import claim_jobs, finish_jobs, submit_batch
from tests.cli.test_cli import run_main
from tests.samples import STUDY_FILE, THESIS, evaluations_for, make_settings, row_counts, thesis_sets

THESIS_ENV = str(THESIS / "environment.yaml")


class Ran:
    def __init__(self, exit_code: int, output: str):
        self.exit_code, self.output = exit_code, output


@pytest.fixture
def invoke(monkeypatch, capsys):
    """``invoke(environ, *args)``: the ``prefeval`` entry point in-process, as a user runs it
    (its one-line errors and exit codes); ``output`` is stdout then stderr."""

    def run(environ: dict[str, str] | None, *args: str) -> Ran:
        for key, value in (environ or {}).items():
            monkeypatch.setenv(key, value)
        code, out, err = run_main(monkeypatch, capsys, *args)
        return Ran(code, out + err)

    return run


@pytest.fixture
def evaluated(study, tmp_path):
    """(the command's environment, study name): the thesis study with its participants evaluated."""
    settings, db, name = study
    submitted = submit_batch(db, study=name, raw_sets=thesis_sets())
    claim = claim_jobs(db, job_ids=submitted.job_ids, settings=settings)
    finish_jobs(db, claim=claim, evaluations=evaluations_for(db, name, claim))
    return make_settings(tmp_path, PREFEVAL_DATABASE_URL=settings.database_url)[1], name


def test_a_misspelled_grouping_or_filter_key_is_an_error_naming_the_keys(evaluated, invoke):
    environ, name = evaluated
    for args in (("report", name, "--by", "conditon"), ("results", name, "--metadata", "conditon=thesis 3.3.1")):
        result = invoke(environ, *args)
        assert result.exit_code == 1, result.output
        assert "metadata key 'conditon' (did you mean 'condition'?); the keys there are: condition" in result.output
    found = invoke(environ, "results", name, "--metadata", "condition=thesis 3.3.1", "--format", "json")
    assert found.exit_code == 0 and "P01-adaptable" in found.output


def write_study(folder: Path, **keys) -> Path:
    path = folder / "study.yaml"
    path.write_text(yaml.safe_dump({"name": "typo", "environment": THESIS_ENV, **keys}))
    return path


def test_a_misspelled_required_key_says_both_unknown_and_missing(tmp_path, invoke):
    environ = make_settings(tmp_path)[1]
    assert invoke(environ, "db", "upgrade").exit_code == 0
    result = invoke(environ, "study", "create", str(write_study(tmp_path, reward_observabilty="full")))
    assert result.exit_code == 1
    assert (
        "unknown key 'reward_observabilty' (did you mean 'reward_observability'?); missing 'reward_observability'; "
        "a study file takes "
    ) in result.output
    listed = result.output.split("a study file takes ")[1]
    assert all(key in listed for key in ("name", "environment", "description", "irl", "pad_with_stay"))


def test_an_environment_key_gets_a_did_you_mean(tmp_path, invoke):
    spec = yaml.safe_load(Path(THESIS_ENV).read_text())
    path = tmp_path / "environment.yaml"
    path.write_text(yaml.safe_dump({**spec, "horizn": spec.get("horizon", 4)}))
    result = invoke(None, "solve", "--env", str(path))
    assert result.exit_code == 1 and "unknown key 'horizn' (did you mean 'horizon'?)" in result.output


def test_a_demonstration_file_reports_problems_of_every_kind_in_one_run(tmp_path, invoke):
    path = tmp_path / "demos.jsonl"
    rows = [
        {"participant": "P1", "metdata": {}, "trajectories": [{"actions": ["Up", "Jump", "Down", "Left"]}]},
        {"participant": "P2", "trajectories": [{"action": ["Up"]}, {"actions": ["Fly", "Up", "Down", "Left"]}]},
        {"participant": "P3", "trajectories": [{"actions": ["Up", "Down", "Right", "Left"]}]},
    ]
    path.write_text("".join(json.dumps(r) + "\n" for r in rows))
    result = invoke(None, "evaluate", "--env", THESIS_ENV, "--demos", str(path))
    assert result.exit_code == 1
    problems = [line.strip() for line in result.output.splitlines()[1:]]
    assert problems == [
        f"{path} line 1, participant P1: unknown key 'metdata' (did you mean 'metadata'?)",
        f"{path} line 2, participant P2, trajectory 1: a trajectory needs 'actions', 'cells' or 'states'",
        f"{path} line 1, participant P1, trajectory 1, step 2: "
        "unknown action 'Jump' (actions are Up, Down, Left, Right, Stay)",
        f"{path} line 2, participant P2, trajectory 2, step 1: "
        "unknown action 'Fly' (actions are Up, Down, Left, Right, Stay)",
    ]
    assert result.output.startswith("error: 4 problem(s) in the demonstrations:")


def test_submit_reports_problems_of_every_kind_in_one_run(study, tmp_path, invoke):
    settings, db, name = study
    environ = make_settings(tmp_path, PREFEVAL_DATABASE_URL=settings.database_url)[1]
    before = row_counts(db)
    path = tmp_path / "demos.json"
    path.write_text(json.dumps([
        {"participant": "P1", "trajectorie": []},
        {"participant": "P2", "trajectories": [{"actions": ["Up", "Jump", "Down", "Left"]}]},
    ]))
    result = invoke(environ, "submit", name, str(path))
    assert result.exit_code == 1
    assert "item 1, participant P1: unknown key 'trajectorie' (did you mean 'trajectories'?)" in result.output
    assert "item 2, participant P2, trajectory 1, step 2: unknown action 'Jump'" in result.output
    assert row_counts(db) == before  # nothing stored


@pytest.mark.parametrize("database", ["sqlite", "postgresql"])
def test_an_empty_database_exits_1_and_a_missing_sqlite_file_is_not_made(database, request, tmp_path, invoke):
    url = request.getfixturevalue("postgres_url") if database == "postgresql" else f"sqlite:///{tmp_path}/new.db"
    environ = make_settings(tmp_path, PREFEVAL_DATABASE_URL=url)[1]
    result = invoke(environ, "study", "create", str(STUDY_FILE))
    assert result.exit_code == 1, result.output
    assert "the database is not ready" in result.output and "prefeval db upgrade" in result.output
    assert not (tmp_path / "new.db").exists()


def test_a_byte_order_mark_is_taken_in_every_file_read(tmp_path, invoke):
    def with_bom(source: Path, name: str) -> str:
        path = tmp_path / name
        path.write_bytes(codecs.BOM_UTF8 + source.read_bytes())
        return str(path)

    env = with_bom(THESIS / "environment.yaml", "environment.yaml")
    demos = with_bom(THESIS / "participants.jsonl", "participants.jsonl")
    listed = tmp_path / "sets.json"
    first = json.loads((THESIS / "participants.jsonl").read_text().splitlines()[0])
    listed.write_bytes(codecs.BOM_UTF8 + json.dumps([first]).encode())
    config = tmp_path / "config.yaml"
    config.write_bytes(codecs.BOM_UTF8 + b"pad_with_stay: true\n")
    for demo in (demos, str(listed)):
        result = invoke(None, "evaluate", "--env", env, "--demos", demo, "--config", str(config), "--json")
        assert result.exit_code == 0, result.output
        assert json.loads(result.output.splitlines()[0])["participant"] == "P01-adaptable"


def test_evaluate_config_takes_the_study_file_simulate_takes(tmp_path, invoke):
    study = write_study(tmp_path, reward_observability="full", pad_with_stay=True, description="pilot")
    demos = str(THESIS / "participants.jsonl")
    result = invoke(None, "evaluate", "--env", THESIS_ENV, "--demos", demos, "--config", str(study), "--json")
    assert result.exit_code == 0, result.output
    typo = write_study(tmp_path, reward_observability="full", pad_wth_stay=True)
    refused = invoke(None, "evaluate", "--env", THESIS_ENV, "--demos", demos, "--config", str(typo))
    assert refused.exit_code == 1 and "unknown key 'pad_wth_stay' (did you mean 'pad_with_stay'?)" in refused.output


def test_prefeval_ui_on_a_tracking_server_prints_its_page_without_the_password(tmp_path, monkeypatch, capsys):
    """The page printed (and opened) is the UI's address as the report links it: the tracking
    URI's user and password are not printed."""
    monkeypatch.setenv("PREFEVAL_DATABASE_URL", f"sqlite:///{tmp_path / 'prefeval.db'}")
    monkeypatch.setenv("MLFLOW_TRACKING_URI", "http://ann:s3cret@mlflow.lab.example:5000")
    code, out, err = run_main(monkeypatch, capsys, "ui", "--no-browser")
    assert code == 0, err
    assert "s3cret" not in out + err and "ann@" not in out + err
    assert out.strip().startswith("http://mlflow.lab.example:5000/#/experiments")
