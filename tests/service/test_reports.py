"""CSV exports: cells a spreadsheet would run as formulas are neutralised; numbers stay numbers."""

from __future__ import annotations

import csv
import io

import pytest

from service.reports import csv_cell, results_csv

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
    assert not rows[0]["metadata"].startswith(("=", "+", "-", "@"))


def test_text_and_values_that_are_safe_stay_as_they_are():
    rows = parse(results_csv([{"participant": "P1", "alpha": -1, "beta": 0.75, "converged": True, "evd": None}]))
    assert rows[0] == {"participant": "P1", "alpha": "-1", "beta": "0.75", "converged": "True", "evd": ""}
    assert csv_cell(-0.5) == -0.5 and csv_cell("-0.5") == "'-0.5"  # only text is quoted
    assert csv_cell(["=x"]) == '["=x"]'  # nested values are JSON, which starts with [ or {
