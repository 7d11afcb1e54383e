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
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, BinaryIO

from sqlalchemy import func, select

from prefeval.verdict import VERDICTS
from service.analysis import analyse
from service.db import Database
from service.queries import results_page as results_page  # re-exported: paged in SQL there
from service.queries import study_results, study_status
from service.studies import describe_study, get_study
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
    # Counts only: the report's groups (one per batch, each with a bootstrap) took seconds at 10,000 participants.
    verdicts, cases = Counter(r["verdict"] for r in rows), Counter(r["preference_case"] for r in rows)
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
        "evaluations": results_page(db, study=study, limit=0)[0],  # counted in SQL, no row read
        "verdicts": {v: verdicts[v] for v in VERDICTS if verdicts[v]},
        "preference_cases": dict(sorted(cases.items())),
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


# --- the report written to a folder ------------------------------------------------------------

REPORT_HTML = "report.html"
PARTICIPANTS_CSV = "participants.csv"
PARTICIPANTS_PARQUET = "participants.parquet"
PARTICIPANT_FIGURES = 12
"""Participant figures in the report: the first this many participants (the rest are in MLflow)."""
TABLE_SKIP = (*CSV_SKIP, "in_mlflow")


def participant_columns(rows: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """Each participant row with its metadata flattened to ``metadata.KEY`` columns (every key
    any row has; missing ones None), in the CSV's column order, for the Parquet export."""
    flat = [flatten(row.get("metadata") or {}, prefix="metadata.") for row in rows]
    keys = sorted({key for f in flat for key in f})
    out = []
    for row, metadata in zip(rows, flat):
        record = {k: v for k, v in row.items() if k not in CSV_SKIP and k != "metadata"}
        record.update({key: metadata.get(key) for key in keys})
        out.append(record)
    return out


def _column_values(values: list[Any]) -> list[Any]:
    """One Parquet column's values: kept when they share one scalar type (ints among floats
    become floats), else JSON text, so that a column never mixes types."""
    present = [v for v in values if v is not None]
    kinds = {bool if isinstance(v, bool) else float if isinstance(v, int | float) else type(v) for v in present}
    if kinds <= {bool} or kinds <= {str} or kinds == {float}:
        return [float(v) if kinds == {float} and v is not None else v for v in values]
    if kinds <= {list} and all(isinstance(x, int | float) and not isinstance(x, bool) for v in present for x in v):
        return values
    return [None if v is None else json.dumps(v, sort_keys=True) for v in values]


def participants_parquet(rows: Sequence[dict[str, Any]], path: Path | BinaryIO, *, columns: Sequence[str] = ()) -> None:
    """The per-participant results as Parquet, metadata as ``metadata.KEY`` columns. ``columns``:
    the columns when there is no row, so that an empty export still has its schema."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    records = participant_columns(rows)
    names = list(records[0]) if records else [c for c in columns if c not in CSV_SKIP and c != "metadata"]
    data = {name: _column_values([r.get(name) for r in records]) for name in names}
    table = pa.table({name: pa.array(values, type=None if values else pa.string()) for name, values in data.items()})
    pq.write_table(table, str(path) if isinstance(path, Path) else path)


def study_definition(db: Database, *, study: str) -> dict[str, Any]:
    """What the report says of the study's set-up: the environment's specification and the
    evaluation configuration, as stored."""
    with db.reading() as session:
        row = get_study(session, study)
        return {"environment_spec": dict(row.environment.spec), "config": dict(row.config), "created_at":
                row.created_at.isoformat()}


def training_curves(db: Database, *, study: str) -> dict[str, dict[str, list[float]]]:
    """participant → its current evaluation's training curve ({"loss": [...], ...})."""
    from service.models import EvaluationRow, Participant

    with db.reading() as session:
        row = get_study(session, study)
        latest = (
            select(func.max(EvaluationRow.job_id)).where(EvaluationRow.study_id == row.id)
            .group_by(EvaluationRow.participant_id)
        )
        found = session.execute(
            select(Participant.external_id, EvaluationRow.training_curve)
            .join(Participant, Participant.id == EvaluationRow.participant_id)
            .where(EvaluationRow.study_id == row.id, EvaluationRow.job_id.in_(latest))
        ).all()
    return {participant: dict(curve or {}) for participant, curve in found}


def participant_figures(db: Database, *, study: str, limit: int = PARTICIPANT_FIGURES) -> list[tuple[str, bytes]]:
    """(participant, reward.png) of the first ``limit`` participants' current evaluations, each
    with its demonstrations and π*; none for worlds without a grid."""
    from prefeval.demonstrations import RawDemonstrationSet, resolve_batch
    from service.figures import RewardFigure
    from service.models import DemonstrationSetRow, EvaluationRow, Participant
    from service.studies import config_of, mdp_of
    from service.sync import stored_evaluation

    with db.reading() as session:
        row = get_study(session, study)
        mdp = mdp_of(row.environment)
        if not RewardFigure.applies_to(mdp) or row.solution is None:
            return []
        optimal_policy = None if mdp.deterministic else row.solution.optimal_policy
        pad = config_of(row).study.pad_with_stay
        latest = (
            select(func.max(EvaluationRow.job_id)).where(EvaluationRow.study_id == row.id)
            .group_by(EvaluationRow.participant_id)
        )
        found = session.execute(
            select(EvaluationRow, Participant, DemonstrationSetRow)
            .join(Participant, Participant.id == EvaluationRow.participant_id)
            .join(DemonstrationSetRow, DemonstrationSetRow.id == EvaluationRow.demonstration_set_id)
            .where(EvaluationRow.study_id == row.id, EvaluationRow.job_id.in_(latest))
            .order_by(EvaluationRow.job_id)
            .limit(limit)
        ).all()
        items = [(stored_evaluation(e, p), RawDemonstrationSet.from_json(d.content)) for e, p, d in found]
    figure = RewardFigure.for_mdp(mdp, optimal_policy=optimal_policy)
    out = []
    for evaluation, raw in items:
        (resolved,) = resolve_batch(mdp=mdp, raw_sets=[raw], pad_with_stay=pad)
        out.append((evaluation.participant, figure.render(evaluation, demonstrations=resolved.trajectories)))
    return out


@dataclass(frozen=True)
class ReportFiles:
    folder: Path
    html: Path
    files: list[Path]
    """Every file written, report.html included."""


def write_report(db: Database, *, study: str, out: Path, by: Sequence[str] = (), seed: int = 0) -> ReportFiles:
    """Write the study's report into ``out``: report.html (self-contained: figures embedded),
    each figure as PNG and SVG, participants.csv and participants.parquet, reward figures of the
    first participants. Files of an earlier report in ``out`` are replaced."""
    from service.report_html import render_report
    from service.schema import EvaluationFigures
    from service.study_figures import figure_bytes, study_figures, write_study_figures

    out.mkdir(parents=True, exist_ok=True)
    document = study_report(db, study=study, by=by, seed=seed)
    definition = study_definition(db, study=study)
    curves = training_curves(db, study=study)
    figures = study_figures(document, curves=curves)
    written = write_study_figures(out, figures)
    files = [path for formats in written.values() for path in formats.values()]
    pngs = {name: figure_bytes(figure, "png") for name, figure in figures.items()}
    participant_pngs = participant_figures(db, study=study)
    folder = out / "participants"
    if participant_pngs:
        folder.mkdir(exist_ok=True)
    for i, (participant, png) in enumerate(participant_pngs, start=1):
        path = folder / f"{i:03d}-{_file_name(participant)}.png"  # numbered: two ids may clean to one name
        path.write_bytes(png)
        files.append(path)
    rows = document["participants"]
    columns = ["participant", "metadata", *EvaluationFigures.model_fields, "batch", "job"]
    (out / PARTICIPANTS_CSV).write_text(results_csv(rows, columns=columns), newline="")
    participants_parquet(rows, out / PARTICIPANTS_PARQUET, columns=columns)
    files += [out / PARTICIPANTS_CSV, out / PARTICIPANTS_PARQUET]
    html = out / REPORT_HTML
    html.write_text(
        render_report(document, definition=definition, figures=pngs, participant_figures=participant_pngs),
        encoding="utf-8",
    )
    return ReportFiles(folder=out, html=html, files=[html, *files])


def _file_name(text: str) -> str:
    """A participant id as a file name: letters, digits, dot, dash and underscore kept."""
    import re

    cleaned = re.sub(r"[^\w.\-]", "_", text)[:100].lstrip(".")
    return cleaned or "participant"
