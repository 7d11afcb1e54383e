"""Study-level views of the results: filtered pages, CSV, the summary and the report of a study.

CSV exports are opened in spreadsheets, which run a cell that begins with ``=``, ``+``,
``-``, ``@``, a tab or a carriage return as a formula: such text cells are prefixed with a
single quote (OWASP's advice on CSV injection). Numbers are written as numbers.
"""

from __future__ import annotations

import csv
import io
import json
import re
import statistics
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path
from typing import Any, BinaryIO

from sqlalchemy import func, select

from prefeval.verdict import VERDICTS
from service.read.analysis import analyse_groupings, label
from service.read.queries import (
    ROW_KEYS,
    TIE_ANALYSIS,
    excluded_participants,
    report_groupings,
    results_page,
    study_alphas,
)
from service.render.figures import RewardFigure
from service.render.report_html import RunLink, render_report
from service.render.study_figures import figure_bytes, study_figures, write_study_figures
from service.store.db import Database
from service.store.models import DemonstrationSetRow, EvaluationRow, Participant
from service.store.records import evaluation_from_row
from service.store.resolved import StoredSet, sets_of
from service.studies import config_of, describe_study, get_study, included, mdp_of, set_key_of
from service.vocabulary import flatten, run_url

CSV_SKIP = ("learned_actions",)
CSV_COUNTED = TIE_ANALYSIS
"""Lists a CSV gives as ``<name>_count`` (their length: what a spreadsheet sums) before the
list itself as JSON in one cell."""


def _csv_fieldnames(columns: Sequence[str]) -> list[str]:
    out = []
    for column in columns:
        if column in CSV_SKIP or column == "metadata":
            continue
        if column in CSV_COUNTED:
            out.append(f"{column}_count")
        out.append(column)
    return out


def _csv_counts(row: dict[str, Any]) -> dict[str, int]:
    return {f"{name}_count": len(row[name]) for name in CSV_COUNTED if isinstance(row.get(name), list)}


def results_csv(rows: Sequence[dict[str, Any]], *, columns: Sequence[str] | None = None) -> str:
    """One line per row, metadata flattened to ``metadata.KEY`` columns (nested keys joined by
    dots, every key any row has, sorted). ``columns``: the other columns when there may be no
    row (the header is written all the same); else the first row's."""
    return "".join(csv_chunks([rows], columns=list(rows[0]) if rows else list(columns or []),
                              metadata_columns=metadata_columns([rows])))


def metadata_columns(pages: Iterable[Sequence[dict[str, Any]]]) -> list[str]:
    """Every ``metadata.KEY`` column any row of the pages has, sorted."""
    return sorted(
        {key for page in pages for row in page for key in flatten(row.get("metadata") or {}, prefix="metadata.")}
    )


def csv_chunks(
    pages: Iterable[Sequence[dict[str, Any]]], *, columns: Sequence[str], metadata_columns: Sequence[str]
) -> Iterator[str]:
    """The CSV of ``results_csv``, one piece per page: the header (``columns`` and the
    ``metadata_columns`` every row of every page is written with), then each page's lines."""
    fieldnames = _csv_fieldnames(columns) + list(metadata_columns)
    if not fieldnames:
        return
    buffer = io.StringIO()
    # RFC 4180's CRLF: the writer then quotes a cell holding a lone CR too, which "\n" would not.
    writer = csv.DictWriter(buffer, fieldnames=fieldnames, extrasaction="ignore", lineterminator="\r\n")
    writer.writeheader()
    for page in pages:
        for row in page:  # nested values (ranges, lists) as JSON in one cell
            metadata = flatten(row.get("metadata") or {}, prefix="metadata.")
            writer.writerow({k: csv_cell(v) for k, v in {**row, **_csv_counts(row), **metadata}.items()})
        yield buffer.getvalue()
        buffer.seek(0)
        buffer.truncate()
    if buffer.tell():  # the header of no row
        yield buffer.getvalue()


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
    current evaluation: the latest set's), as the report counts them: counted in SQL, α read
    as one column."""
    info = describe_study(db, study)  # its verdicts are the current evaluations' (counted in SQL)
    alphas, cases = study_alphas(db, study=study)
    values = alphas.tolist()
    alpha = None
    if values:
        alpha = {
            "mean": statistics.fmean(values),
            "median": statistics.median(values),
            "std": statistics.pstdev(values),
            "min": min(values),
            "max": max(values),
        }
    return {
        "study": info["name"],
        "participants": len(values),
        "excluded": excluded_participants(db, study=study),
        "evaluations": results_page(db, study=study, limit=0, analysed=True)[0],  # counted in SQL, no row read
        "verdicts": {v: info["verdicts"][v] for v in VERDICTS if info["verdicts"].get(v)},
        "preference_cases": dict(sorted(cases.items())),
        "alpha": alpha,
        "beta": info["beta"],
        "beta_fixed": info["beta_fixed"],
        "optimal_return": info["optimal_return"],
        "least_ideal_return": info["least_ideal_return"],
        "jobs": info["jobs"],
    }


def study_report(
    db: Database, *, study: str, by: Sequence[str] = (), seed: int = 0, participants: bool = True
) -> dict[str, Any]:
    """The study as a whole: its definition, one row per participant (its current evaluation;
    ``participants=False``: none, for a caller that prints only the groups), and the groups and
    comparisons of ``service.read.analysis`` by study, batch and each ``by`` key, aggregated in SQL."""
    info = describe_study(db, study)
    groupings, rows = report_groupings(db, study=study, by=by, rows=participants)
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
        "excluded": excluded_participants(db, study=study),
        **analyse_groupings(groupings, seed=seed),
    }


def _version() -> str:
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


def participant_columns(rows: Sequence[dict[str, Any]], keys: Sequence[str] | None = None) -> list[dict[str, Any]]:
    """Each participant row with its metadata flattened to ``metadata.KEY`` columns (``keys``,
    else every key any row has; missing ones None), in the CSV's column order, for Parquet."""
    flat = [flatten(row.get("metadata") or {}, prefix="metadata.") for row in rows]
    keys = sorted({key for f in flat for key in f}) if keys is None else keys
    out = []
    for row, metadata in zip(rows, flat):
        record = {k: v for k, v in row.items() if k not in CSV_SKIP and k != "metadata"}
        record.update({key: metadata.get(key) for key in keys})
        out.append(record)
    return out


class _ColumnKind:
    """What one Parquet column holds, over every row of the export: its values' scalar types
    (ints among floats count as floats) and, for lists, their elements' types."""

    def __init__(self) -> None:
        self.kinds: set[type] = set()
        self.elements: set[type] = set()

    def add(self, values: Iterable[Any]) -> None:
        for v in values:
            if v is None:
                continue
            kind = bool if isinstance(v, bool) else float if isinstance(v, int | float) else type(v)
            self.kinds.add(kind)
            if kind is list:
                self.elements.update(
                    type(x) if isinstance(x, int | float) and not isinstance(x, bool) else object for x in v
                )

    def arrow(self) -> tuple[Any, str]:
        """(the column's Arrow type, how a value is written: "keep", "float" or "json"): a
        column never mixes types; one that would is JSON text."""
        import pyarrow as pa  # lazy: a large library that only the Parquet export needs

        if self.kinds <= {bool}:
            return (pa.bool_() if self.kinds else pa.null()), "keep"
        if self.kinds <= {str}:
            return pa.string(), "keep"
        if self.kinds == {float}:
            return pa.float64(), "float"
        if self.kinds <= {list} and object not in self.elements:
            element = pa.float64() if float in self.elements else pa.int64() if int in self.elements else pa.null()
            return pa.list_(element), "keep"
        return pa.string(), "json"


def tie_analysis_types() -> dict[str, Any]:
    """The Arrow types of the tie analysis's columns, whatever rows there are: a list of records
    each (docs/results.md), ``learned_values`` a map of action → R̂'s Q-value."""
    import pyarrow as pa  # lazy: a large library that only the Parquet export needs

    where = [("step", pa.int64()), ("state", pa.int64()), ("cell", pa.list_(pa.int64()))]
    actions = pa.list_(pa.string())
    return {
        "tie_preferences": pa.list_(pa.struct([
            *where, ("tied", actions), ("taken", actions),
            ("learned_values", pa.map_(pa.string(), pa.float64())), ("learned_first", pa.string()),
        ])),
        "new_ties": pa.list_(pa.struct([
            *where, ("taken", pa.string()), ("optimal", actions), ("return_lost", pa.float64()),
        ])),
    }


def _written(values: list[Any], how: str) -> list[Any]:
    if how == "float":
        return [None if v is None else float(v) for v in values]
    if how == "json":
        return [None if v is None else json.dumps(v, sort_keys=True) for v in values]
    return values


def participants_parquet(rows: Sequence[dict[str, Any]], path: Path | BinaryIO, *, columns: Sequence[str] = ()) -> None:
    """The per-participant results as Parquet, metadata as ``metadata.KEY`` columns. ``columns``:
    the columns when there is no row, so that an empty export still has its schema."""
    parquet_pages(lambda: [rows], path, columns=columns)


def parquet_pages(
    pages: Callable[[], Iterable[Sequence[dict[str, Any]]]], path: Path | BinaryIO, *, columns: Sequence[str] = ()
) -> int:
    """``participants_parquet`` of the rows of ``pages()``, a row group per page: read twice,
    once for the columns and their types, once to write, so that no more than a page is in
    memory. Returns the rows written."""
    import pyarrow as pa  # lazy: a large library that only the Parquet export needs
    import pyarrow.parquet as pq

    names: list[str] | None = None
    keys: set[str] = set()
    kinds: dict[str, _ColumnKind] = {}
    for page in pages():
        flat = [flatten(row.get("metadata") or {}, prefix="metadata.") for row in page]
        keys.update(key for f in flat for key in f)
        if names is None and page:
            names = [k for k in page[0] if k not in CSV_SKIP and k != "metadata"]
        for name in names or []:
            kinds.setdefault(name, _ColumnKind()).add(row.get(name) for row in page)
        for key in {key for f in flat for key in f}:
            kinds.setdefault(key, _ColumnKind()).add(f.get(key) for f in flat)
    if names is None:  # no row: the columns as text, an empty table
        base = [c for c in columns if c not in CSV_SKIP and c != "metadata"]
        pq.write_table(pa.table({name: pa.array([], type=pa.string()) for name in base}),
                       str(path) if isinstance(path, Path) else path)
        return 0
    metadata_keys = sorted(keys)
    nested = tie_analysis_types()
    types = {name: (nested[name], "keep") if name in nested else kinds[name].arrow()
             for name in [*names, *metadata_keys]}
    schema = pa.schema([(name, arrow) for name, (arrow, _) in types.items()])
    written = 0
    with pq.ParquetWriter(str(path) if isinstance(path, Path) else path, schema) as writer:
        for page in pages():
            records = participant_columns(page, metadata_keys)
            if not records:
                continue
            writer.write_table(pa.table(
                {name: pa.array(_written([r.get(name) for r in records], how), type=arrow)
                 for name, (arrow, how) in types.items()},
                schema=schema,
            ))
            written += len(records)
    return written


def study_definition(db: Database, *, study: str) -> dict[str, Any]:
    """What the report says of the study's set-up: the environment's specification and the
    evaluation configuration, as stored."""
    with db.reading() as session:
        row = get_study(session, study)
        return {"environment_spec": dict(row.environment.spec), "config": dict(row.config), "created_at":
                row.created_at.isoformat()}


def training_curves(db: Database, *, study: str) -> dict[str, dict[str, list[float]]]:
    """participant → its current evaluation's training curve ({"loss": [...], ...})."""
    with db.reading() as session:
        row = get_study(session, study)
        latest = (
            select(func.max(EvaluationRow.job_id)).where(EvaluationRow.study_id == row.id)
            .group_by(EvaluationRow.participant_id)
        )
        found = session.execute(
            select(Participant.external_id, EvaluationRow.training_curve)
            .join(Participant, Participant.id == EvaluationRow.participant_id)
            .where(EvaluationRow.study_id == row.id, EvaluationRow.job_id.in_(latest), included(row.id))
        ).all()
    return {participant: dict(curve or {}) for participant, curve in found}


def chosen_for_figures(
    candidates: Sequence[tuple[int, str, dict[str, Any]]], *, by: Sequence[str] = (), limit: int | None
) -> list[int]:
    """Which evaluations get a figure, as (job id, verdict, metadata) in submission order come:
    the first of each verdict, then the first of each value of every ``by`` key, then the rest
    in order, ``limit`` in all (None: every one). The first 12 submitted were often one teacher
    kind, with no unadaptable example."""
    order = {job: position for position, (job, _, _) in enumerate(candidates)}
    first: dict[int, None] = {}  # the shown first, in the order the rules find them
    seen: set[tuple[str, str]] = set()
    rules = [("verdict", lambda verdict, _metadata: verdict)] + [
        (key, lambda _verdict, metadata, key=key: label(metadata.get(key))) for key in by
    ]
    for rule, value_of in rules:
        for job, verdict, metadata in candidates:
            value = (rule, value_of(verdict, metadata or {}))
            if value not in seen:
                seen.add(value)
                first.setdefault(job)
    chosen = [*first, *(job for job in order if job not in first)][:limit]
    return sorted(chosen, key=order.__getitem__)


def participant_figures(
    db: Database, *, study: str, limit: int | None = PARTICIPANT_FIGURES, by: Sequence[str] = ()
) -> list[tuple[str, bytes]]:
    """(participant, reward.png) of ``limit`` participants' current evaluations (None: all),
    chosen to show each verdict and each group (``chosen_for_figures``), each with its
    demonstrations and π*; none for worlds without a grid."""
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
        current = (EvaluationRow.study_id == row.id, EvaluationRow.job_id.in_(latest), included(row.id))
        candidates = session.execute(
            select(EvaluationRow.job_id, EvaluationRow.verdict, Participant.metadata_)
            .join(Participant, Participant.id == EvaluationRow.participant_id)
            .where(*current)
            .order_by(EvaluationRow.job_id)
        ).all()
        choices = [(job, verdict, metadata) for job, verdict, metadata in candidates]
        jobs = chosen_for_figures(choices, by=by, limit=limit)
        found = session.execute(
            select(EvaluationRow, Participant, DemonstrationSetRow)
            .join(Participant, Participant.id == EvaluationRow.participant_id)
            .join(DemonstrationSetRow, DemonstrationSetRow.id == EvaluationRow.demonstration_set_id)
            .where(*current, EvaluationRow.job_id.in_(jobs))
            .order_by(EvaluationRow.job_id)
        ).all()
        evaluations = [evaluation_from_row(e, p) for e, p, _ in found]
        stored = [StoredSet.of_row(d) for _, _, d in found]
        key = set_key_of(row)
    # The indices the submit stored (a set stored before 0007 and not run since: resolved here).
    sets, _ = sets_of(stored, mdp=mdp, key=key, pad_with_stay=pad)
    figure = RewardFigure.for_mdp(mdp, optimal_policy=optimal_policy)
    return [
        (evaluation.participant, figure.render(evaluation, demonstrations=resolved.trajectories))
        for evaluation, resolved in zip(evaluations, sets, strict=True)
    ]


@dataclass(frozen=True)
class ReportFiles:
    folder: Path
    html: Path
    files: list[Path]
    """Every file written, report.html included."""


def write_report(
    db: Database, *, study: str, out: Path, by: Sequence[str] = (), seed: int = 0,
    figures_of: int | None = PARTICIPANT_FIGURES,
) -> ReportFiles:
    """Write the study's report into ``out``: report.html (self-contained: figures embedded),
    each figure as PNG and SVG, participants.csv and participants.parquet, reward figures of the
    first participants. Files of an earlier report in ``out`` are replaced."""
    out.mkdir(parents=True, exist_ok=True)
    document = study_report(db, study=study, by=by, seed=seed)
    definition = study_definition(db, study=study)
    curves = training_curves(db, study=study)
    figures = study_figures(document, curves=curves)
    written = write_study_figures(out, figures)
    files = [path for formats in written.values() for path in formats.values()]
    pngs = {name: figure_bytes(figure, "png") for name, figure in figures.items()}
    participant_pngs = participant_figures(db, study=study, limit=figures_of, by=by)
    folder = out / "participants"
    for stale in folder.glob("*.png"):  # an earlier report's, which may have shown others
        stale.unlink()
    if participant_pngs:
        folder.mkdir(exist_ok=True)
    for i, (participant, png) in enumerate(participant_pngs, start=1):
        path = folder / f"{i:03d}-{_file_name(participant)}.png"  # numbered: two ids may clean to one name
        path.write_bytes(png)
        files.append(path)
    rows = document["participants"]
    columns = list(ROW_KEYS)
    (out / PARTICIPANTS_CSV).write_text(results_csv(rows, columns=columns), newline="")
    participants_parquet(rows, out / PARTICIPANTS_PARQUET, columns=columns)
    files += [out / PARTICIPANTS_CSV, out / PARTICIPANTS_PARQUET]
    html = out / REPORT_HTML
    html.write_text(
        render_report(document, definition=definition, figures=pngs, participant_figures=participant_pngs,
                      run_link=run_links(db, study=study)),
        encoding="utf-8",
    )
    return ReportFiles(folder=out, html=html, files=[html, *files])


def run_links(db: Database, *, study: str) -> RunLink | None:
    """A run id → its page in the MLflow UI (``Settings.mlflow_ui``), or None where no UI address
    is known or the study has no experiment yet."""
    base = db.settings.mlflow_ui
    with db.reading() as session:
        experiment = get_study(session, study).mlflow_experiment_id
    if base is None or experiment is None:
        return None
    return lambda run_id: run_url(experiment_id=experiment, run_id=run_id, base=base)


def _file_name(text: str) -> str:
    """A participant id as a file name: letters, digits, dot, dash and underscore kept."""
    cleaned = re.sub(r"[^\w.\-]", "_", text)[:100].lstrip(".")
    return cleaned or "participant"
