"""Reading studies' jobs, batches and results: queries only, nothing here writes.

The writes (submit, claim, leases, release, the sweep) are in ``service.jobs``. Results are
filtered and paged in SQL: a page of a large study reads that page, not the study. A result's
figures are those prefeval.record declares ``api`` (``EVALUATION_FIGURES``), each read from
its EvaluationRow column; the API's documents take their fields from here.
"""

from __future__ import annotations

import json
import math
from collections import Counter
from collections.abc import Iterator, Sequence
from datetime import UTC, datetime, timedelta
from typing import Any

import numpy as np
from sqlalchemy import (
    Boolean,
    ColumnElement,
    Select,
    Text,
    and_,
    case,
    cast,
    exists,
    func,
    literal,
    or_,
    select,
    true,
    type_coerce,
)
from sqlalchemy.orm import Session

from prefeval.errors import did_you_mean
from prefeval.record import figures
from service.errors import NotFound, UnknownMetadataKey
from service.read.analysis import GroupCounts, Grouping, label
from service.store.db import Database
from service.store.models import (
    Batch,
    DemonstrationSetRow,
    EvaluationRow,
    Job,
    Participant,
    ParticipationSession,
    Study,
    utcnow,
)
from service.studies import excluded_reason, get_study, included, job_counts
from service.vocabulary import JOB_STATES

API_ORDER = (
    "alpha", "beta", "horizon", "optimal_return", "least_ideal_return", "learned_return", "evd", "verdict",
    "verdict_reason", "preference_case", "optimality_gap", "alpha_range", "beta_range", "robust_verdict",
    "learned_actions", "iterations", "converged", "learner", "comparison_accuracy", "ensemble_disagreement",
    "alpha_min", "alpha_max", "seed_alphas", "relative_alpha", "learned_completion", "required_completion",
    "reward_inputs",
)
"""The API figures' order from before they were declared on Evaluation, kept so that documents and
CSV columns do not move; a new API figure follows them, in the fields' order."""


def _served_figures() -> tuple[str, ...]:
    """The Evaluation fields declared ``api`` (prefeval.record), in API_ORDER; each is read from
    the EvaluationRow column of its name."""
    rank = {name: i for i, name in enumerate(API_ORDER)}
    names = sorted((f.name for f, figure in figures() if figure.api), key=lambda n: rank.get(n, len(rank)))
    for name in names:
        if name not in EvaluationRow.__table__.columns:
            raise LookupError(f"the API figure {name!r} has no EvaluationRow column (service/store/models.py)")
    return tuple(names)


SERVED_FIGURES = _served_figures()
EVALUATION_FIGURES = (*SERVED_FIGURES, "mlflow_run_id", "in_mlflow")
"""The figures of one evaluation, then the row's own MLflow state: what results, jobs, the CLI
and the CSV export carry, in this order (the API's EvaluationFigures has these fields)."""
TIE_ANALYSIS = ("tie_preferences", "new_ties")
"""The preference itself, which a job's evaluation (the API's JobEvaluation) and a result row
carry besides."""


RATE_WINDOW_SECONDS = 600
"""How far back ``study_status`` looks for the finishing rate that its time left comes from."""
LOGGING_GRACE_SECONDS = 120
"""How long an evaluation not yet in MLflow is taken as its worker's logger's to log (it logs
right after the commit and retries while MLflow is away); older ones are ``prefeval sync``'s."""


def study_status(
    db: Database, *, study: str, now: datetime | None = None, workers_log: bool = True
) -> dict[str, Any]:
    """Jobs by state; done (succeeded or failed) of total, how many failed, run and wait; the time
    left at the recent rate (``eta_seconds``); the running and failed jobs; and the evaluations
    not yet in MLflow: being logged (recent) or left for ``sync``. ``prefeval status --json`` and
    ``GET /studies/{name}/status`` give this document as it is.
    ``workers_log`` false (the embedded mode: no worker, no logger): every one is ``sync``'s."""
    now = now or utcnow()
    since = now - timedelta(seconds=RATE_WINDOW_SECONDS)
    grace = now - timedelta(seconds=LOGGING_GRACE_SECONDS)
    with db.reading() as session:
        row = get_study(session, study)
        counts = job_counts(session, Job.study_id == row.id)
        running = _jobs_of(session, row.id, "running", Job.progress, Job.attempts, Job.worker, Job.lease_expires_at)
        failed = _jobs_of(session, row.id, "failed", Job.attempts, Job.error)
        recent, first = session.execute(
            select(func.count(), func.min(Job.finished_at))
            .where(Job.study_id == row.id, Job.state.in_(("succeeded", "failed")), Job.finished_at >= since)
        ).one()
        pending_mlflow, being_logged = session.execute(
            select(func.count(), func.count(case((EvaluationRow.created_at >= grace, 1))))
            .where(EvaluationRow.study_id == row.id, EvaluationRow.in_mlflow.is_(False))
        ).one()
        # The study app's sessions (service.participation), for a study that has one.
        sessions = session_counts(session, row.id) if row.participation is not None else None
    done = counts["succeeded"] + counts["failed"]
    left = counts["queued"] + counts["running"]
    # Jobs per second over the window, from its first finish until now (one finish: no rate yet).
    # SQLite gives back naive times (in UTC, as stored); PostgreSQL aware ones.
    elapsed = (now - first.replace(tzinfo=now.tzinfo)).total_seconds() if first is not None else 0.0
    rate = (recent - 1) / elapsed if recent >= 2 and elapsed > 0 else None
    return {
        "study": row.name,
        "jobs": counts,
        "done": done,
        "failed": counts["failed"],
        "running": counts["running"],
        "queued": counts["queued"],
        "total": done + left,
        "jobs_per_minute": round(60 * rate, 2) if rate else None,
        "eta_seconds": round(left / rate) if rate and left else (0 if not left else None),
        "running_jobs": [
            {"job": j, "participant": p, "progress": progress, "attempts": a, "worker": w,
             "lease_expires_at": lease.isoformat() if lease else None}
            for j, p, progress, a, w, lease in running
        ],
        "failed_jobs": [{"job": j, "participant": p, "attempts": a, "error": e} for j, p, a, e in failed],
        "not_in_mlflow": pending_mlflow,
        "being_logged": being_logged if workers_log else 0,
        "sessions": sessions,
    }


def _jobs_of(session: Session, study_id: int, state: str, *columns: Any) -> Sequence[Any]:
    """(job id, participant id, *columns) of a study's jobs in ``state``."""
    return session.execute(
        select(Job.id, Participant.external_id, *columns)
        .join(DemonstrationSetRow, DemonstrationSetRow.id == Job.demonstration_set_id)
        .join(Participant, Participant.id == DemonstrationSetRow.participant_id)
        .where(Job.study_id == study_id, Job.state == state)
        .order_by(Job.id)
    ).all()


def batch_progress(db: Database, *, job_ids: Sequence[int]) -> dict[str, Any]:
    """States and mean progress of a set of jobs (``submit --wait``)."""
    with db.reading() as session:
        rows = session.execute(select(Job.state, Job.progress).where(Job.id.in_(list(job_ids)))).all()
    counts = dict.fromkeys(JOB_STATES, 0)
    done = 0.0
    for state, progress in rows:
        counts[state] += 1
        done += 1.0 if state in ("succeeded", "failed") else float(progress or 0.0)
    finished = counts["succeeded"] + counts["failed"] == len(rows)
    return {"jobs": counts, "done": done, "total": len(rows), "finished": finished}


def resubmitted_sets(db: Database, *, study: str, job_ids: Sequence[int]) -> list[dict[str, Any]]:
    """For the sets of ``job_ids`` (sets the study had before this submit), one each, in that
    order: its participant, when it came, and which set's evaluation is the participant's
    current one (``_current``: its latest evaluated set), with a ``note`` that says so."""
    wanted = list(dict.fromkeys(job_ids))
    if not wanted:
        return []
    with db.reading() as session:
        row = get_study(session, study)
        participants = select(DemonstrationSetRow.participant_id).join(
            Job, Job.demonstration_set_id == DemonstrationSetRow.id
        ).where(Job.id.in_(wanted))
        # Every job of those participants in the study: the current one is among them.
        found = session.execute(
            select(Participant.external_id, Job.id, Job.state, DemonstrationSetRow.created_at,
                   EvaluationRow.id.is_not(None))
            .join(DemonstrationSetRow, DemonstrationSetRow.id == Job.demonstration_set_id)
            .join(Participant, Participant.id == DemonstrationSetRow.participant_id)
            .outerjoin(EvaluationRow, EvaluationRow.job_id == Job.id)
            .where(Job.study_id == row.id, DemonstrationSetRow.participant_id.in_(participants))
        ).all()
    jobs = {job: (participant, state, at, bool(evaluated)) for participant, job, state, at, evaluated in found}
    return [_resubmitted(job, jobs) for job in wanted if job in jobs]


def _resubmitted(job: int, jobs: dict[int, tuple[str, str, datetime, bool]]) -> dict[str, Any]:
    """The entry of ``resubmitted_sets`` for ``job``; ``jobs``: job → (participant, state, when its
    set came, evaluated) for every job of the participant."""
    participant, state, at, _ = jobs[job]
    own = {j: (s, a, e) for j, (p, s, a, e) in jobs.items() if p == participant}
    current = max((j for j, (_, _, evaluated) in own.items() if evaluated), default=None)

    def of(other: int) -> str:
        return f"submitted {_when(own[other][1])} (job {other}"

    note = f"{participant}: this set was submitted before ({_when(at)}); "
    if current == job:
        note += f"its evaluation (job {job}) is the current one"
        pending = [j for j, (s, _, e) in own.items() if j > job and not e and s in ("queued", "running")]
        if pending:  # current only until that later set is evaluated
            note += f", until a later set {of(max(pending))}, {own[max(pending)][0]}) is evaluated"
    elif current is not None and current > job:
        note += f"the current evaluation is of a later set, {of(current)})"
    else:
        note += f"it has no evaluation (job {job} is {state}); "
        note += (f"the current evaluation is of an earlier set, {of(current)})" if current is not None
                 else f"{participant} has no current evaluation yet")
    return {
        "participant": participant, "job": job, "submitted_at": at.isoformat(), "current": current == job,
        "current_job": current, "current_submitted_at": None if current is None else own[current][1].isoformat(),
        "note": note,
    }


def _when(at: datetime) -> str:
    return at.astimezone(UTC).strftime("%Y-%m-%d %H:%M:%S UTC")


# --- results ------------------------------------------------------------------------------


def _results_query(
    db: Database,
    study_id: int,
    *,
    verdict: str | None = None,
    batch: str | None = None,
    metadata: dict[str, str] | None = None,
    job_ids: Sequence[int] | None = None,
    current: bool = False,
    analysed: bool = False,
) -> Select[EvaluationRow, Participant]:
    query = (
        select(EvaluationRow, Participant)
        .join(Participant, Participant.id == EvaluationRow.participant_id)
        .where(EvaluationRow.study_id == study_id)
    )
    if verdict:
        query = query.where(EvaluationRow.verdict == verdict)
    if batch:
        # A batch id prefix; % and _ in it are literal characters, not LIKE wildcards.
        query = query.where(EvaluationRow.batch_id.startswith(batch, autoescape=True))
    if job_ids is not None:
        query = query.where(EvaluationRow.job_id.in_(list(job_ids)))
    if current:
        query = query.where(_current(study_id))
    if analysed:  # neither the participant nor the batch excluded
        query = query.where(included(study_id))
    for key, value in (metadata or {}).items():
        query = query.where(_metadata_matches(db, key, value))
    return query


def _current(study_id: int) -> ColumnElement[bool]:
    """Each participant's latest set: the evaluation of its last job (the rule of "current"
    everywhere: results, the summary, the report, MLflow's ``prefeval.current``)."""
    latest = (
        select(func.max(EvaluationRow.job_id))
        .where(EvaluationRow.study_id == study_id)
        .group_by(EvaluationRow.participant_id)
    )
    return EvaluationRow.job_id.in_(latest)


def _is_current(study_id: int, *, only_current: bool) -> ColumnElement[bool]:
    """A row's ``current`` column: ``_current`` as a boolean (SQLite's 0 and 1 read as one);
    true itself where the rows are the current ones already."""
    return literal(True, Boolean) if only_current else type_coerce(_current(study_id), Boolean)


def _metadata_matches(db: Database, key: str, value: str) -> Any:
    """The participant's metadata ``key``, as text, equals ``value``.

    A string value compares as itself; a number or boolean as its JSON text (``3``, ``2.5``,
    ``true``), as the query string writes it: PostgreSQL's ``->>`` gives that text for every
    scalar (and SQL null for null, which matches nothing). SQLite reads the key through
    ``_sqlite_element`` and compares the same way.
    """
    if db.dialect != "sqlite":
        return Participant.metadata_[key].as_string() == value
    element = _sqlite_element()
    conditions = [and_(element.c.type == "text", element.c.value == value)]
    try:
        parsed = json.loads(value)
    except ValueError:
        parsed = value
    if isinstance(parsed, bool):
        conditions.append(element.c.type == value)  # the types true and false are their JSON text
    elif isinstance(parsed, int):
        conditions.append(and_(element.c.type == "integer", cast(element.c.value, Text) == value))
    elif isinstance(parsed, float) and json.dumps(parsed) == value:
        # Stored reals are Python's shortest text, so only that text of the number names it.
        conditions.append(and_(element.c.type == "real", element.c.value == parsed))
    return exists(select(literal(1)).select_from(element).where(element.c.key == key, or_(*conditions)))


def check_metadata_keys(db: Database, session: Session, study: Study, keys: Sequence[str], *, what: str) -> None:
    """Refuse ``keys`` that no participant of the study has, naming those there are (and the
    closest one): a misspelled key would otherwise group everyone as "(none)", or match no one.
    A study without participants yet has no keys to check against, and refuses none."""
    if not keys:
        return
    if db.dialect == "sqlite":
        element = _sqlite_element()
        found = (
            select(element.c.key).select_from(Participant).join(element, true())  # json_each of each row
            .where(Participant.study_id == study.id).distinct()
        )
    else:
        found = (
            select(func.json_object_keys(Participant.metadata_))
            .where(Participant.study_id == study.id, func.json_typeof(Participant.metadata_) == "object")
            .distinct()
        )
    existing = sorted(str(key) for key in session.scalars(found))
    unknown = [key for key in keys if key not in existing]
    if not unknown or not (existing or _has_participants(session, study)):
        return
    named = ", ".join(repr(key) + did_you_mean(key, existing) for key in unknown)
    there = f"the keys there are: {', '.join(existing)}" if existing else "no participant has any metadata"
    raise UnknownMetadataKey(
        f"{what}: no participant of study {study.name!r} has the metadata key{'s' if len(unknown) > 1 else ''} "
        f"{named}; {there}"
    )


def _has_participants(session: Session, study: Study) -> bool:
    return session.scalar(select(exists().where(Participant.study_id == study.id))) or False


def _sqlite_element() -> Any:
    """The participant's metadata members as SQLite's ``json_each`` rows (key, value, type),
    for comparing ``key`` as decoded text: a JSON path (``$."key"``) compares the stored
    label's raw text, so a non-ASCII key (stored escaped) or one with a quote never matched."""
    return func.json_each(Participant.metadata_).table_valued("key", "value", "type")  # an alias of its own


RESULT_FIELDS = (*EVALUATION_FIGURES, "batch_id", "job_id")
RESULT_COLUMNS = tuple(getattr(EvaluationRow, name) for name in RESULT_FIELDS)
SET_KEYS = ("submitted_at", "current")
"""Which set a row is the evaluation of: when the set came, and whether it is the participant's
current one (``_current``: its latest evaluated set)."""
ROW_KEYS = ("participant", "metadata", *EVALUATION_FIGURES, "batch", "job", *SET_KEYS, *TIE_ANALYSIS, "excluded")
"""A result row's keys, in its order: new keys go last, so that a CSV's columns do not move."""
PAGE_SIZE = 1000
"""Rows per page when a whole study is read page by page (``iter_results``)."""


def _row_query(db: Database, study_id: int, **filters: Any) -> Select[Any]:
    """The result rows as plain columns (no ORM objects: a tenth of the time at 10,000 rows),
    only those a row shows, not the learned reward, policy and curve (kilobytes each)."""
    columns = (
        Participant.external_id, Participant.metadata_, *RESULT_COLUMNS,
        DemonstrationSetRow.created_at, _is_current(study_id, only_current=bool(filters.get("current"))),
        *(getattr(EvaluationRow, name) for name in TIE_ANALYSIS), excluded_reason(),
    )
    return (
        _results_query(db, study_id, **filters)
        .join(DemonstrationSetRow, DemonstrationSetRow.id == EvaluationRow.demonstration_set_id)
        .with_only_columns(*columns)
    )


def _result_row(values: Sequence[Any]) -> dict[str, Any]:
    row = _with_tie_analysis(dict(zip(ROW_KEYS, values)))
    row["submitted_at"] = row["submitted_at"].isoformat()
    return row


def _with_tie_analysis(values: dict[str, Any]) -> dict[str, Any]:
    """``values`` with empty lists for the tie analysis a row from before migration 0003 lacks."""
    for name in TIE_ANALYSIS:
        values[name] = values[name] or []
    return values


def study_results(
    db: Database, *, study: str, verdict: str | None = None, batch: str | None = None,
    job_ids: Sequence[int] | None = None, metadata: dict[str, str] | None = None, current: bool = False,
) -> list[dict[str, Any]]:
    """One row per evaluation of the study, in the order the jobs were submitted; ``current``:
    one per participant, the evaluation of its latest set."""
    return results_page(
        db, study=study, verdict=verdict, batch=batch, job_ids=job_ids, metadata=metadata, current=current
    )[1]


def results_page(
    db: Database,
    *,
    study: str,
    verdict: str | None = None,
    batch: str | None = None,
    metadata: dict[str, str] | None = None,
    job_ids: Sequence[int] | None = None,
    limit: int | None = None,
    offset: int = 0,
    after: int | None = None,
    current: bool = False,
    count: bool = True,
    metadata_only: bool = False,
    analysed: bool = False,
) -> tuple[int, list[dict[str, Any]]]:
    """(matching rows in all, the page of them), counted and paged in SQL, in submission order.

    ``after``: the page starts after the row of this job (the last row of the page before: a
    keyset cursor, which reads only its page where ``offset`` reads every row it skips).
    ``metadata`` matches participant metadata as text (see ``_metadata_matches``).
    ``count=False``: the total is not counted (-1).
    """
    if offset < 0 or (limit is not None and limit < 0):
        raise ValueError(f"limit and offset must be >= 0, got limit={limit}, offset={offset}")
    with db.reading() as session:
        row = get_study(session, study)
        if after is None:  # the first page: a later one's keys were checked with it
            check_metadata_keys(db, session, row, list(metadata or {}), what="metadata filter")
        filters: dict[str, Any] = {
            "verdict": verdict, "batch": batch, "metadata": metadata, "job_ids": job_ids, "current": current,
            "analysed": analysed,
        }
        total = -1
        if count:
            matching = _results_query(db, row.id, **filters).with_only_columns(EvaluationRow.id)
            total = session.scalar(select(func.count()).select_from(matching.subquery())) or 0
        return total, _page(
            session, db, row.id, filters, limit=limit, offset=offset, after=after, metadata_only=metadata_only
        )


def _page(
    session: Session, db: Database, study_id: int, filters: dict[str, Any], *,
    limit: int | None = None, offset: int = 0, after: int | None = None, metadata_only: bool = False,
) -> list[dict[str, Any]]:
    if metadata_only:
        page = _results_query(db, study_id, **filters).with_only_columns(Participant.metadata_, EvaluationRow.job_id)
    else:
        page = _row_query(db, study_id, **filters)
    page = page.order_by(EvaluationRow.job_id)
    if after is not None:
        page = page.where(EvaluationRow.job_id > after)
    if offset:
        page = page.offset(offset)
    if limit is not None:
        page = page.limit(limit)
    if metadata_only:
        return [{"metadata": metadata, "job": job} for metadata, job in session.execute(page)]
    return [_result_row(r) for r in session.execute(page)]


def iter_results(
    db: Database, *, study: str, page_size: int | None = None, metadata_only: bool = False, **filters: Any
) -> Iterator[list[dict[str, Any]]]:
    """The rows of ``study_results`` page by page (keyset: each page the rows after the last
    one's job, each in its own read), so that a whole study is never in memory at once.
    ``metadata_only``: rows of "metadata" and "job" only (a CSV's header needs every key)."""
    page_size = page_size or PAGE_SIZE
    after = None
    while True:
        _, page = results_page(
            db, study=study, limit=page_size, after=after, count=False, metadata_only=metadata_only, **filters
        )
        if page:
            yield page
        if len(page) < page_size:
            return
        after = page[-1]["job"]


# --- the report's groups, aggregated in SQL ---------------------------------------------------

MEANS = ("optimal_return", "least_ideal_return", "learned_return", "evd")
"""The columns whose mean each group of the report gives."""


def _metadata_text(db: Database, key: str) -> ColumnElement[Any]:
    """The JSON text of the participant's metadata ``key`` (null where it has none): a value
    SQL can group by on both databases (PostgreSQL's json has no equality). On SQLite it is
    made from the ``json_each`` row of the key; a real with 17 digits, which reads back as the
    same number (a group is named by the value the text decodes to)."""
    if db.dialect != "sqlite":
        return cast(Participant.metadata_.op("->")(key), Text)
    element = _sqlite_element()
    text = case(
        (element.c.type == "text", func.json_quote(element.c.value)),
        (element.c.type == "real", func.printf("%!.17g", element.c.value)),
        (element.c.type.in_(("true", "false", "null")), element.c.type),
        else_=cast(element.c.value, Text),  # integers, and objects and arrays (JSON text already)
    )
    return select(text).select_from(element).where(element.c.key == key).limit(1).scalar_subquery()


def _group_label(text: str | None) -> str:
    return label(None if text is None else json.loads(text))


def report_groupings(
    db: Database, *, study: str, by: Sequence[str] = (), rows: bool = False
) -> tuple[list[Grouping], list[dict[str, Any]]]:
    """The report's groupings of the study's current evaluations (one per participant): the
    study, its batches (in submission order) and each ``by`` metadata key (its values sorted);
    with ``rows``, the participants' result rows too, from the same snapshot.

    Counts by verdict and preference case, the distinct β and the sums of the means are
    aggregated in SQL, per group; only α is read per participant, as one array (its bootstrap,
    median and Mann–Whitney test need the values), in submission order.
    """
    with db.reading() as session:
        _snapshot(db, session)
        row = get_study(session, study)
        check_metadata_keys(db, session, row, by, what="group by")
        base = (
            select().select_from(EvaluationRow)
            .join(Participant, Participant.id == EvaluationRow.participant_id)
            .where(EvaluationRow.study_id == row.id, _current(row.id), included(row.id))
        )
        keys = {"batch": EvaluationRow.batch_id, **{key: _metadata_text(db, key) for key in by}}
        per_row = session.execute(
            base.add_columns(EvaluationRow.alpha, *keys.values()).order_by(EvaluationRow.job_id)
        ).all()
        alphas = np.array([r[0] for r in per_row], dtype=np.float64)
        groupings = [Grouping(by="study", counts=_group_counts(session, base, None, str), alphas={"all": alphas})]
        for i, (name, key) in enumerate(keys.items(), start=1):
            to_label = str if name == "batch" else _group_label
            members = _members([to_label(r[i]) for r in per_row], alphas)
            if name != "batch":
                members = dict(sorted(members.items()))
            counts = _group_counts(session, base, key, to_label)
            groupings.append(Grouping(by=name, counts={v: counts[v] for v in members}, alphas=members))
        found = _page(session, db, row.id, {"current": True, "analysed": True}) if rows else []
    if not per_row:  # no participant: the study's group still is there, empty
        groupings[0] = Grouping(by="study", counts={"all": GroupCounts({}, {}, [], None, None, None, None)},
                                alphas={"all": alphas})
    return groupings, found


def _snapshot(db: Database, session: Session) -> None:
    """The statements of this read see one snapshot of PostgreSQL (an evaluation committed
    between two of them would make the counts disagree with α); SQLite reads are serialised."""
    if db.dialect == "postgresql":
        session.connection(execution_options={"isolation_level": "REPEATABLE READ"})


def _group_counts(session: Session, base: Select[Any], key: Any, to_label: Any) -> dict[str, GroupCounts]:
    """label → its counts, from one GROUP BY of (key, verdict, preference case) and one of the
    distinct (key, β); ``key`` None: the whole study, labelled "all". Groups of keys that one
    label names (the metadata texts ``"1"`` and ``1``) are counted as one."""
    group = [] if key is None else [key]
    sums = [x for column in MEANS for x in (func.sum(getattr(EvaluationRow, column)),
                                            func.count(getattr(EvaluationRow, column)))]
    cells = session.execute(
        base.add_columns(*group, EvaluationRow.verdict, EvaluationRow.preference_case, func.count(), *sums)
        .group_by(*group, EvaluationRow.verdict, EvaluationRow.preference_case)
    ).all()
    betas = session.execute(base.add_columns(*group, EvaluationRow.beta).distinct()).all()

    def name(r: Any) -> str:
        return "all" if key is None else to_label(r[0])

    found: dict[str, dict[str, Any]] = {}
    for r in cells:
        verdict, case, n, *partial = r[len(group):]
        into = found.setdefault(name(r), {"verdicts": Counter(), "cases": Counter(), "sums": [[] for _ in MEANS],
                                          "counts": [0] * len(MEANS), "betas": set()})
        into["verdicts"][verdict] += n
        into["cases"][case] += n
        for j in range(len(MEANS)):
            if partial[2 * j + 1]:
                into["sums"][j].append(partial[2 * j])
                into["counts"][j] += partial[2 * j + 1]
    for r in betas:
        found[name(r)]["betas"].add(float(r[-1]))
    return {
        value: GroupCounts(
            verdicts=f["verdicts"], preference_cases=f["cases"], betas=sorted(f["betas"]),
            **{f"{column}_mean": math.fsum(f["sums"][j]) / f["counts"][j] if f["counts"][j] else None
               for j, column in enumerate(MEANS)},
        )
        for value, f in found.items()
    }


def _members(labels: list[str], alphas: np.ndarray) -> dict[str, np.ndarray]:
    """label → the α of its rows, in row order; labels in the order they first appear."""
    if not labels:
        return {}
    names, first, inverse = np.unique(np.array(labels, dtype=object), return_index=True, return_inverse=True)
    order = np.argsort(inverse, kind="stable")
    pieces = np.split(alphas[order], np.cumsum(np.bincount(inverse))[:-1])
    return {str(names[k]): pieces[k] for k in np.argsort(first, kind="stable")}


def study_alphas(db: Database, *, study: str) -> tuple[np.ndarray, dict[str, int]]:
    """(α of each participant's current evaluation in submission order, preference case → count),
    for the summary."""
    with db.reading() as session:
        row = get_study(session, study)
        where = (EvaluationRow.study_id == row.id, _current(row.id), included(row.id))
        alphas = session.scalars(select(EvaluationRow.alpha).where(*where).order_by(EvaluationRow.job_id)).all()
        cases = session.execute(
            select(EvaluationRow.preference_case, func.count()).where(*where).group_by(EvaluationRow.preference_case)
        ).all()
    return np.array(alphas, dtype=np.float64), dict(cases)


def excluded_participants(db: Database, *, study: str) -> int:
    """Participants left out of the analysis: their current evaluation is excluded (its
    participant's or its batch's reason)."""
    with db.reading() as session:
        row = get_study(session, study)
        return session.scalar(
            select(func.count()).select_from(EvaluationRow)
            .where(EvaluationRow.study_id == row.id, _current(row.id), ~included(row.id))
        ) or 0


def evaluation_figures(e: EvaluationRow, *, analysis: bool = False) -> dict[str, Any]:
    """An evaluation's figures as a study reads them, EVALUATION_FIGURES in order (with
    ``analysis``: the tie analysis too)."""
    names = (*EVALUATION_FIGURES, *TIE_ANALYSIS) if analysis else EVALUATION_FIGURES
    out = {name: getattr(e, name) for name in names}
    return _with_tie_analysis(out) if analysis else out


# --- jobs and batches ---------------------------------------------------------------------


def job_detail(db: Database, *, job_id: int, study_id: int | None = None) -> dict[str, Any]:
    """A job's state, progress and error, with its evaluation's figures once it succeeded.

    ``study_id``: only a job of that study is found (None: any study). The scope is in the
    first query, so another study's job costs what a missing one does (one lookup, NotFound).
    """
    with db.reading() as session:
        job = session.scalar(select(Job).where(Job.id == job_id, *_of_study(Job, study_id)))
        if job is None:
            raise NotFound(f"no job with id {job_id}")
        participant = session.get(Participant, job.demonstration_set.participant_id)
        evaluation = session.scalar(select(EvaluationRow).where(EvaluationRow.job_id == job.id))
        study = session.get(Study, job.study_id)
        out: dict[str, Any] = {
            "job": job.id, "study": study.name if study else None, "study_id": job.study_id, "batch": job.batch_id,
            "participant": participant.external_id if participant else None, "state": job.state,
            "progress": job.progress, "attempts": job.attempts, "error": job.error,
            "created_at": job.created_at.isoformat(), "started_at": _iso(job.started_at),
            "finished_at": _iso(job.finished_at), "evaluation": None,
        }
        if evaluation is not None:
            out["evaluation"] = evaluation_figures(evaluation, analysis=True)
    return out


def batch_detail(db: Database, *, batch_id: str, study_id: int | None = None) -> dict[str, Any]:
    """A batch's jobs and their counts; ``study_id`` scopes the lookup as in ``job_detail``."""
    with db.reading() as session:
        batch = session.scalar(select(Batch).where(Batch.id == batch_id, *_of_study(Batch, study_id)))
        if batch is None:
            raise NotFound(f"no batch with id {batch_id!r}")
        study = session.get(Study, batch.study_id)
        job_ids = session.scalars(select(Job.id).where(Job.batch_id == batch.id).order_by(Job.id)).all()
        counts = job_counts(session, Job.batch_id == batch.id)
    return {
        "batch": batch.id, "study": study.name if study else None, "study_id": batch.study_id,
        "n_sets": batch.n_sets, "created_at": batch.created_at.isoformat(), "job_ids": list(job_ids),
        "jobs": counts, "done": counts["succeeded"] + counts["failed"] == len(job_ids),
    }


def _of_study(model: Any, study_id: int | None) -> tuple[ColumnElement[bool], ...]:
    return () if study_id is None else (model.study_id == study_id,)


def _iso(value: datetime | None) -> str | None:
    return value.isoformat() if value else None


def session_counts(session: Session, study_id: int) -> dict[str, int]:
    """Sessions started, in progress, finished (the set is in, whether or not the last page
    answered) and abandoned (expired before that, flagged by ``mark_abandoned`` or not yet)."""
    now = utcnow()
    rows = session.execute(
        select(
            ParticipationSession.finished_at.is_not(None) | (ParticipationSession.stage == "completion"),
            ParticipationSession.abandoned, ParticipationSession.expires_at,
        ).where(ParticipationSession.study_id == study_id)
    ).all()
    finished = sum(1 for done, _, _ in rows if done)
    abandoned = sum(1 for done, a, e in rows if not done and (a or e <= now))
    return {
        "started": len(rows), "in_progress": len(rows) - finished - abandoned, "finished": finished,
        "abandoned": abandoned,
    }
