"""Study-level views of the results: filtered pages, CSV, the summary and the report of a study.

CSV exports are opened in spreadsheets, which run a cell that begins with ``=``, ``+``,
``-``, ``@``, a tab or a carriage return as a formula: such text cells are prefixed with a
single quote (OWASP's advice on CSV injection). Numbers are written as numbers.
"""

from __future__ import annotations

import csv
import io
import json
import statistics
from collections.abc import Sequence
from typing import Any

from prefeval.verdict import VERDICTS
from service.analysis import analyse
from service.db import Database
from service.queries import results_page as results_page  # re-exported: paged in SQL there
from service.queries import study_results, study_status
from service.studies import describe_study
from service.tracking import flatten

CSV_SKIP = ("learned_actions",)


def results_csv(rows: Sequence[dict[str, Any]], *, columns: Sequence[str] | None = None) -> str:
    """One line per row, metadata flattened to ``metadata.KEY`` columns (nested keys joined by
    dots, every key any row has, sorted). ``columns``: the other columns when there may be no
    row (the header is written all the same); else the first row's."""
    buffer = io.StringIO()
    columns = list(rows[0]) if rows else list(columns or [])
    flat = [flatten(row.get("metadata") or {}, prefix="metadata.") for row in rows]
    metadata_columns = sorted({key for f in flat for key in f})
    fieldnames = [c for c in columns if c not in CSV_SKIP and c != "metadata"] + metadata_columns
    if not fieldnames:
        return ""
    # RFC 4180's CRLF: the writer then quotes a cell holding a lone CR too, which "\n" would not.
    writer = csv.DictWriter(buffer, fieldnames=fieldnames, extrasaction="ignore", lineterminator="\r\n")
    writer.writeheader()
    for row, metadata in zip(rows, flat):  # nested values (ranges, lists) as JSON in one cell
        writer.writerow({k: csv_cell(v) for k, v in {**row, **metadata}.items()})
    return buffer.getvalue()


FORMULA_STARTS = ("=", "+", "-", "@", "\t", "\r")


def csv_cell(value: Any) -> Any:
    """A value as a CSV cell: nested values as JSON, text that a spreadsheet would run as a
    formula behind a quote; numbers, booleans and empty cells as they are."""
    if isinstance(value, dict | list):
        value = json.dumps(value, sort_keys=True)
    if isinstance(value, str) and value.startswith(FORMULA_STARTS):
        return "'" + value
    return value


def study_summary(db: Database, *, study: str) -> dict[str, Any]:
    """Counts by verdict and preference case, α statistics and β, one participant once (its
    current evaluation: the latest set's), as the report counts them."""
    info = describe_study(db, study)
    rows = study_results(db, study=study, current=True)
    (whole,) = [g for g in analyse(rows=rows)["groups"] if g["by"] == "study"]
    alphas = [r["alpha"] for r in rows]
    alpha = None
    if alphas:
        alpha = {
            "mean": statistics.fmean(alphas),
            "median": statistics.median(alphas),
            "std": statistics.pstdev(alphas),
            "min": min(alphas),
            "max": max(alphas),
        }
    return {
        "study": info["name"],
        "participants": len(rows),
        "evaluations": len(study_results(db, study=study)),
        "verdicts": {v: whole[v] for v in VERDICTS if whole[v]},
        "preference_cases": whole["preference_cases"],
        "alpha": alpha,
        "beta": info["beta"],
        "beta_fixed": info["beta_fixed"],
        "optimal_return": info["optimal_return"],
        "least_ideal_return": info["least_ideal_return"],
        "jobs": study_status(db, study=study)["jobs"],
    }


def study_report(db: Database, *, study: str, by: Sequence[str] = (), seed: int = 0) -> dict[str, Any]:
    """The study as a whole: its definition, one row per participant (its current evaluation),
    and the groups and comparisons of ``service.analysis`` by study, batch and each ``by`` key."""
    info = describe_study(db, study)
    rows = study_results(db, study=study, current=True)
    analysis = analyse(rows=rows, by=by, seed=seed)
    return {
        "study": info["name"],
        "description": info.get("description"),
        "environment": info["environment"],
        "reward_observability": info["reward_observability"],
        "beta": info["beta"],
        "beta_fixed": info["beta_fixed"],
        "by": list(by),
        "seed": seed,
        "prefeval_version": _version(),
        "participants": rows,
        **analysis,
    }


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("prefeval")
    except PackageNotFoundError:
        return "unknown"
