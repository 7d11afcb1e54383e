"""CSV exports: cells a spreadsheet would run as formulas are neutralised; numbers stay numbers."""

from __future__ import annotations

import csv
import io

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
