"""prefeval report --out and results --format json/parquet on the thesis study with two conditions."""

from __future__ import annotations

import io
import json
import re

import pyarrow.parquet as pq
import pytest

from tests.samples import invoke, submit_conditions


@pytest.fixture
def conditions_study(thesis_study, tmp_path):
    environ = thesis_study()
    submit_conditions(environ, tmp_path)
    return environ


def test_report_out_writes_the_html_figures_and_exports_and_logs_them(conditions_study, tmp_path):
    out = tmp_path / "report"
    result = invoke(conditions_study, "report", "thesis-sample", "--by", "condition", "--out", str(out))
    assert result.exit_code == 0, result.output
    assert f"{out / 'report.html'}" in result.output and "logged to MLflow as run" in result.output
    names = {p.relative_to(out).as_posix() for p in out.rglob("*") if p.is_file()}
    for figure in ("alpha_by_group", "verdict_counts", "training_curves"):
        assert {f"{figure}.png", f"{figure}.svg"} <= names
    assert {"report.html", "participants.csv", "participants.parquet"} <= names
    assert len([n for n in names if n.startswith("participants/")]) == 10  # a reward figure each
    html = (out / "report.html").read_text()
    assert "http://" not in html and "https://" not in html
    assert not re.search(r"""(src|href)\s*=\s*["'](?!data:|#)""", html)  # every image embedded
    assert "thesis figure 3.6 coin world" in html  # the study's description
    table = pq.read_table(out / "participants.parquet").to_pylist()
    assert sorted(r["metadata.condition"] for r in table) == ["A"] * 5 + ["B"] * 5
    assert sum(r["verdict"] == "adaptable" for r in table if r["metadata.condition"] == "B") == 2
    csv_header = (out / "participants.csv").read_text().splitlines()[0]
    assert csv_header.endswith("metadata.condition")

    from mlflow import MlflowClient

    client = MlflowClient(tracking_uri=conditions_study["MLFLOW_TRACKING_URI"])
    (experiment,) = [e for e in client.search_experiments() if e.name == "thesis-sample · report"]
    runs = client.search_runs([experiment.experiment_id], filter_string="tags.`prefeval.kind` = 'study-report'")
    assert len(runs) == 1 and "of experiment thesis-sample · report" in result.output
    again = invoke(
        conditions_study, "report", "thesis-sample", "--by", "condition", "--out", str(out), "--json", "--figures", "2"
    )
    assert again.exit_code == 0
    assert json.loads(again.stdout)["study"] == "thesis-sample"  # stdout stays one JSON object
    # Two figures: one per verdict (the first adaptable and the first unadaptable), A and B among them.
    assert len(list((out / "participants").glob("*.png"))) == 2
    refused = invoke(conditions_study, "report", "thesis-sample", "--out", str(out), "--figures", "some")
    assert refused.exit_code == 2 and "neither a count nor 'all'" in refused.output
    assert len(client.search_runs([experiment.experiment_id],
                                  filter_string="tags.`prefeval.kind` = 'study-report'")) == 1


def test_report_out_without_mlflow_warns_and_writes_the_files(thesis_study, tmp_path):
    environ = thesis_study(MLFLOW_TRACKING_URI="http://127.0.0.1:9", PREFEVAL_TRACKING_TIMEOUT_SECONDS="1")
    submit_conditions(environ, tmp_path)
    out = tmp_path / "offline"
    result = invoke(environ, "report", "thesis-sample", "--out", str(out))
    assert result.exit_code == 0, result.output
    assert "warning: the report is not in MLflow" in result.stderr
    assert (out / "report.html").is_file() and (out / "participants.parquet").is_file()


def test_results_as_parquet_and_json(conditions_study, tmp_path, monkeypatch):
    import service.read.queries
    from service.read.reports import participants_parquet, results_csv
    from service.settings import Settings
    from service.store.db import Database

    db = Database(Settings.from_env(conditions_study, cwd=tmp_path))
    every = service.read.queries.study_results(db, study="thesis-sample", current=True)  # one read
    db.dispose()
    monkeypatch.setattr(service.read.queries, "PAGE_SIZE", 3)  # the export reads 4 pages of 3, 3, 3, 1
    path = tmp_path / "r.parquet"
    result = invoke(conditions_study, "results", "thesis-sample", "--format", "parquet", "--output", str(path))
    assert result.exit_code == 0, result.output
    rows = pq.read_table(path).to_pylist()
    assert len(rows) == 10 and {r["metadata.condition"] for r in rows} == {"A", "B"}
    participants_parquet(every, tmp_path / "whole.parquet")
    assert pq.read_table(path).equals(pq.read_table(tmp_path / "whole.parquet"))  # pages make no difference
    piped = invoke(conditions_study, "results", "thesis-sample", "--format", "parquet", "--metadata", "condition=A")
    assert piped.exit_code == 0  # stdout is not a terminal here: the bytes go there
    assert len(pq.read_table(io.BytesIO(piped.stdout_bytes)).to_pylist()) == 5
    array = invoke(conditions_study, "results", "thesis-sample", "--format", "json").stdout
    assert array == json.dumps(every) + "\n" and len(json.loads(array)) == 10
    lines = invoke(conditions_study, "results", "thesis-sample", "--format", "jsonl").stdout.splitlines()
    assert len(lines) == 10 and [json.loads(line) for line in lines] == every
    csv_text = invoke(conditions_study, "results", "thesis-sample", "--format", "csv").stdout_bytes.decode()
    assert csv_text == results_csv(every)


def test_empty_results_stay_valid_and_say_why_on_stderr(thesis_study, tmp_path):
    environ = thesis_study()
    empty = invoke(environ, "results", "thesis-sample", "--format", "json")
    assert empty.exit_code == 0 and json.loads(empty.stdout) == []
    assert "no evaluations in study thesis-sample yet" in empty.stderr
    csv_out = invoke(environ, "results", "thesis-sample", "--format", "csv")
    assert csv_out.stdout.splitlines()[0].startswith("participant,") and len(csv_out.stdout.splitlines()) == 1
    path = tmp_path / "empty.parquet"
    assert invoke(environ, "results", "thesis-sample", "--format", "parquet", "-o", str(path)).exit_code == 0
    table = pq.read_table(path)
    assert table.num_rows == 0 and "alpha" in table.column_names
    submit_conditions(environ, tmp_path)
    filtered = invoke(environ, "results", "thesis-sample", "--format", "json", "--metadata", "condition=C")
    assert json.loads(filtered.stdout) == [] and "matches the filter" in filtered.stderr
