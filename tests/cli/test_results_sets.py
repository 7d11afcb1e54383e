"""``prefeval results`` and ``submit`` on the command line: which set is current, when it came,
and the preference (the tie analysis) in every export, as ``evaluate --json`` gives it."""

from __future__ import annotations

import csv
import io
import json

import pyarrow as pa
import pyarrow.parquet as pq

from tests.samples import THESIS, invoke

PARTICIPANTS = str(THESIS / "participants.jsonl")


def test_the_preference_reads_back_from_every_export_as_evaluate_gives_it(thesis_study, tmp_path):
    environ = thesis_study()
    evaluated = invoke(
        environ, "evaluate", "--env", str(THESIS / "environment.yaml"), "--demos", PARTICIPANTS, "--json"
    )
    assert evaluated.exit_code == 0, evaluated.output
    expected = {
        e["participant"]: (e["tie_preferences"], e["new_ties"])
        for e in (json.loads(line) for line in evaluated.stdout.splitlines())
    }
    assert sorted(expected) == ["P01-adaptable", "P02-unadaptable", "P03-optimal"]
    assert all(ties for ties, _ in expected.values()) and expected["P02-unadaptable"][1]
    assert invoke(environ, "submit", "thesis-sample", PARTICIPANTS).exit_code == 0

    jsonl = invoke(environ, "results", "thesis-sample", "--format", "jsonl")
    rows = [json.loads(line) for line in jsonl.stdout.splitlines()]
    assert {r["participant"]: (r["tie_preferences"], r["new_ties"]) for r in rows} == expected
    whole = json.loads(invoke(environ, "results", "thesis-sample", "--format", "json").stdout)
    assert {r["participant"]: (r["tie_preferences"], r["new_ties"]) for r in whole} == expected

    text = invoke(environ, "results", "thesis-sample", "--format", "csv").stdout
    header = text.splitlines()[0].split(",")
    assert header[header.index("tie_preferences") - 1] == "tie_preferences_count"
    cells = list(csv.DictReader(io.StringIO(text)))
    assert {c["participant"]: (json.loads(c["tie_preferences"]), json.loads(c["new_ties"])) for c in cells} == expected
    for c in cells:
        ties, new = expected[c["participant"]]
        assert (int(c["tie_preferences_count"]), int(c["new_ties_count"])) == (len(ties), len(new))

    path = tmp_path / "results.parquet"
    assert invoke(environ, "results", "thesis-sample", "--format", "parquet", "--output", str(path)).exit_code == 0
    table = pq.read_table(path)
    learned_values = table.schema.field("tie_preferences").type.value_type.field("learned_values").type
    assert pa.types.is_map(learned_values) and pa.types.is_float64(learned_values.item_type)
    read = table.select(["participant", "tie_preferences", "new_ties"]).to_pylist(maps_as_pydicts="strict")
    # A record's keys are the list column's fields: "cell" is there in every world (null without a grid).
    assert {r["participant"]: (r["tie_preferences"], r["new_ties"]) for r in read} == expected


def test_a_set_sent_again_says_the_current_evaluation_is_of_a_later_set(thesis_study, tmp_path):
    environ = thesis_study()
    p01, p02, _ = (json.loads(line) for line in (THESIS / "participants.jsonl").read_text().splitlines())
    first, latest = tmp_path / "first.jsonl", tmp_path / "latest.jsonl"
    first.write_text(json.dumps({**p02, "participant": "P"}))
    latest.write_text(json.dumps({**p01, "participant": "P"}))
    for path in (first, latest):
        sent = invoke(environ, "submit", "thesis-sample", str(path))
        assert sent.exit_code == 0 and "submitted before" not in sent.output
    again = invoke(environ, "submit", "thesis-sample", str(first))
    assert again.exit_code == 0, again.output
    every = [json.loads(line) for line in
             invoke(environ, "results", "thesis-sample", "--all-sets", "--format", "jsonl").stdout.splitlines()]
    assert [r["current"] for r in every] == [False, True]
    assert every[0]["submitted_at"] < every[1]["submitted_at"]  # ISO 8601 in UTC: text order is time order
    assert "0 new, 1 already submitted" in again.output
    assert "P: this set was submitted before (" in again.output
    assert f"the current evaluation is of a later set, submitted {every[1]['submitted_at'][:10]}" in again.output
    assert f"(job {every[1]['job']})" in again.output
    # The old set's α is printed, marked as not the current one.
    lines = again.output.splitlines()
    header = next(line for line in lines if line.startswith("participant"))
    assert header.split()[-2:] == ["submitted_at", "current"]
    assert lines[lines.index(header) + 1].split()[-1] == "no"

    table = invoke(environ, "results", "thesis-sample", "--all-sets").output.splitlines()
    assert table[0].split()[-2:] == ["submitted_at", "current"]
    assert [line.split()[-1] for line in table[1:3]] == ["no", "yes"]
    assert table[1].split()[-3] == every[0]["submitted_at"][:10]  # the date, then the time, then current
    current = invoke(environ, "results", "thesis-sample").output.splitlines()
    assert "current" not in current[0].split() and len(current) == 2
    cells = list(csv.DictReader(io.StringIO(
        invoke(environ, "results", "thesis-sample", "--all-sets", "--format", "csv").stdout
    )))
    assert [(int(c["job"]), c["current"]) for c in cells] == [(every[0]["job"], "False"), (every[1]["job"], "True")]
    assert [c["submitted_at"] for c in cells] == [r["submitted_at"] for r in every]
