"""CSV exports: cells a spreadsheet would run as formulas are neutralised; numbers stay numbers."""

from __future__ import annotations

import csv
import io
import json

import pytest

from service.read.reports import csv_cell, results_csv

ATTACKS = [
    '=HYPERLINK("http://evil.example/?"&A1,"click")',
    "+cmd|' /C calc'!A0",
    "-2+3+cmd|' /C calc'!A0",
    "@SUM(1+9)*cmd|' /C calc'!A0",
    "\t=1+1",
    "\r=1+1",
]


def parse(text: str) -> list[dict[str, str]]:
    return list(csv.DictReader(io.StringIO(text)))


@pytest.mark.parametrize("name", ATTACKS)
def test_a_formula_in_a_participant_name_is_neutralised(name):
    rows = parse(results_csv([{"participant": name, "alpha": -0.5, "metadata": {"note": name}}]))
    assert rows[0]["participant"] == "'" + name
    assert rows[0]["alpha"] == "-0.5"  # a number is not text: a negative alpha stays a number
    assert rows[0]["metadata.note"] == "'" + name  # metadata values are columns, neutralised alike


def test_text_and_values_that_are_safe_stay_as_they_are():
    rows = parse(results_csv([{"participant": "P1", "alpha": -1, "beta": 0.75, "converged": True, "evd": None}]))
    assert rows[0] == {"participant": "P1", "alpha": "-1", "beta": "0.75", "converged": "True", "evd": ""}
    assert csv_cell(-0.5) == -0.5 and csv_cell("-0.5") == "'-0.5"  # only text is quoted
    assert csv_cell(["=x"]) == '["=x"]'  # nested values are JSON, which starts with [ or {


def test_metadata_becomes_columns_and_an_empty_export_keeps_its_header():
    rows = parse(results_csv([
        {"participant": "P1", "metadata": {"condition": "A", "survey": {"age": 30}}},
        {"participant": "P2", "metadata": {"condition": "B", "notes": ["x"]}},
    ]))
    assert list(rows[0]) == ["participant", "metadata.condition", "metadata.notes", "metadata.survey.age"]
    assert rows[0]["metadata.survey.age"] == "30" and rows[0]["metadata.notes"] == ""
    assert rows[1]["metadata.notes"] == '["x"]'
    assert results_csv([], columns=["participant", "metadata", "alpha"]).splitlines() == ["participant,alpha"]


@pytest.mark.parametrize("action", ATTACKS)
def test_the_tie_analysis_is_counts_and_a_json_cell_that_no_action_name_makes_a_formula(action):
    tie = {"step": 0, "state": 0, "tied": [action, "Up"], "taken": [action], "learned_values": {action: 1.5, "Up": -2},
           "learned_first": action}
    new = {"step": 1, "state": 3, "taken": action, "optimal": ["Up"], "return_lost": 15.0}
    row = {"participant": "P1", "tie_preferences": [tie, tie], "new_ties": [new], "submitted_at": action}
    (cells,) = parse(results_csv([row]))
    assert list(cells) == ["participant", "tie_preferences_count", "tie_preferences", "new_ties_count", "new_ties",
                           "submitted_at"]
    assert (cells["tie_preferences_count"], cells["new_ties_count"]) == ("2", "1")
    assert cells["tie_preferences"].startswith("[{") and cells["new_ties"].startswith("[{")  # never a formula
    assert json.loads(cells["tie_preferences"]) == [tie, tie] and json.loads(cells["new_ties"]) == [new]
    assert cells["submitted_at"] == "'" + action  # the set's other text cells are neutralised as any
    empty = parse(results_csv([{"participant": "P2", "tie_preferences": [], "new_ties": []}]))[0]
    assert (empty["tie_preferences_count"], empty["tie_preferences"], empty["new_ties_count"]) == ("0", "[]", "0")
