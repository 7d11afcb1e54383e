"""Study-level views of the results: filtered pages, CSV, and the summary of a study."""

from __future__ import annotations

import csv
import io
import json
import statistics
from typing import Any, Sequence

from service.db import Database
from service.jobs import study_results, study_status
from service.studies import describe_study

CSV_SKIP = ("learned_actions",)


def results_page(
    db: Database,
    *,
    study: str,
    verdict: str | None = None,
    batch: str | None = None,
    metadata: dict[str, str] | None = None,
    limit: int | None = None,
    offset: int = 0,
) -> tuple[int, list[dict[str, Any]]]:
    """(matching rows in all, the page of them); ``metadata`` matches participant metadata as text."""
    rows = study_results(db, study=study, verdict=verdict, batch=batch)
    if metadata:
        rows = [r for r in rows if all(_text(r["metadata"].get(k)) == v for k, v in metadata.items())]
    end = None if limit is None else offset + limit
    return len(rows), rows[offset:end]


def _text(value: Any) -> str | None:
    if value is None:
        return None
    return value if isinstance(value, str) else json.dumps(value)


def results_csv(rows: Sequence[dict[str, Any]]) -> str:
    """One line per row; metadata as a JSON object in one column."""
    buffer = io.StringIO()
    if not rows:
        return ""
    columns = [c for c in rows[0] if c not in CSV_SKIP]
    writer = csv.DictWriter(buffer, fieldnames=columns, extrasaction="ignore", lineterminator="\n")
    writer.writeheader()
    for row in rows:  # nested values (metadata, ranges) as JSON in one cell
        writer.writerow({k: json.dumps(v, sort_keys=True) if isinstance(v, (dict, list)) else v for k, v in row.items()})
    return buffer.getvalue()


def study_summary(db: Database, *, study: str) -> dict[str, Any]:
    """Counts by verdict and preference case, α statistics and β, for a whole study."""
    info = describe_study(db, study)
    rows = study_results(db, study=study)
    alphas = [r["alpha"] for r in rows]
    cases: dict[str, int] = {}
    for r in rows:
        cases[r["preference_case"]] = cases.get(r["preference_case"], 0) + 1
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
        "participants": len({r["participant"] for r in rows}),
        "evaluations": len(rows),
        "verdicts": info["verdicts"],
        "preference_cases": cases,
        "alpha": alpha,
        "beta": info["beta"],
        "beta_fixed": info["beta_fixed"],
        "optimal_return": info["optimal_return"],
        "least_ideal_return": info["least_ideal_return"],
        "jobs": study_status(db, study=study)["jobs"],
    }
