"""A study as plain files, and back: ``prefeval export`` and ``prefeval import``.

An export is a folder of JSON and JSON Lines, one file per kind of row, and ``manifest.json``
naming each file with its SHA-256, size and record count, the prefeval version and the
schema revision that wrote it:

    study.json          the study file (the environment inline: ``prefeval study create`` reads
                        it), its state and creation time, its configuration's hash and the
                        solution's figures (π*, π̃ and worst returns), which import compares
    participants.jsonl  every participant: id, metadata, exclusion and its reason
    batches.jsonl       every batch: id, content hash, size, source, exclusion
    sets.jsonl          every demonstration set as submitted (comparisons included), with when
    jobs.jsonl          every job (succeeded or failed), its error, attempts and times
    evaluations.jsonl   every evaluation: each figure, R̂ and π̂ (arrays as dtype, shape, data)
    audit.jsonl         the study's withdrawals, exclusions and archiving (no personal data)

Rows keep the source database's ids as keys within the export (``participant_id`` of a set
is the ``id`` of a row of participants.jsonl); import gives them new ids in the same order.
Numbers are JSON, where a figure is not finite ``NaN`` or ``Infinity`` as Python writes them.

Import treats the folder as hostile: only the files above are read (never a link), each
under a size cap and checked against the manifest's hash before it is parsed; every record is
validated strictly (its columns' types and lengths; sets, metadata, the study file and reasons
with the API's own input contract, service.inputs), and every reference checked. Then it is
one transaction: nothing is written unless all of it is. Nothing is learned again: the
evaluations are stored as exported, none of them in MLflow yet (``prefeval sync`` logs them).
Sets are resolved against the environment again, and the environment solved (or its stored
solution reused) as ``study create`` does; a solution whose figures differ from the export's
is refused. Tokens are not exported: make new ones.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import shutil
import stat
import tempfile
import uuid
from collections import Counter
from collections.abc import Iterator
from datetime import datetime
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
from pydantic import AwareDatetime, BaseModel, ConfigDict, Field, StrictBool, StrictInt, ValidationError, create_model
from sqlalchemy import Boolean, Float, Integer, LargeBinary, String, Text, select
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from prefeval.demonstrations import DemonstrationError, RawDemonstrationSet
from service.errors import Conflict, ExportError, StudyFileError
from service.inputs import (
    BodyError,
    Name,
    StudyIn,
    check_demonstration_sets,
    check_limits,
    metadata_problems,
    parse_json,
)
from service.stewardship import MAX_REASON
from service.store.db import Database, known_revision, migration_head
from service.store.models import (
    AuditEntry,
    Base,
    Batch,
    DemonstrationSetRow,
    EvaluationRow,
    Job,
    NumpyArray,
    Participant,
    Study,
    UTCDateTime,
    utcnow,
)
from service.store.resolved import encode_resolved
from service.studies import (
    SubmitContext,
    get_study,
    insert_study,
    mdp_of,
    parse_study,
    resource_limits,
    solve_definition,
    start_preparing,
    study_options_of,
)
from service.vocabulary import AUDIT_ACTIONS, HASH_LENGTH

FORMAT = "prefeval-study-export"
FORMAT_VERSION = 1
"""Raised when a file's layout changes in a way an older import cannot read."""
MANIFEST = "manifest.json"
STUDY_FILE = "study.json"
MAX_MANIFEST_BYTES = 1_000_000
MAX_FILE_BYTES = 4 * 2**30
"""Each file of an export, and the export in all: far above any study (a 10,000-participant
study of the thesis world is about 40 MB), far below what would exhaust a machine."""
MAX_LINE_BYTES = 64 * 2**20
"""One record: an evaluation of a large world holds its R̂ and π̂."""
MAX_ARRAY_ITEMS = 50_000_000
MAX_TEXT = 100_000
"""A text column of a record (a job's error, say)."""
SOLUTION_FIGURES = ("optimal_return", "least_ideal_return", "worst_return", "completion_probability", "optimality_gap")
SOLUTION_TOLERANCE = 1e-9
DTYPES = ("float32", "float64", "int8", "int16", "int32", "int64", "bool")
FINISHED = ("succeeded", "failed")


@dataclasses.dataclass(frozen=True)
class Table:
    """One JSON Lines file: the rows of ``model`` of the study, less ``skip`` (the study's id, what
    only the source machine means: MLflow ids, leases; what import makes again: resolved sets)."""

    file: str
    model: type[Base]
    skip: tuple[str, ...]
    references: dict[str, str] = dataclasses.field(default_factory=dict)
    """Column → the file whose ``id`` it names."""
    fields: dict[str, Any] = dataclasses.field(default_factory=dict)
    """Columns validated with the API's own types rather than the column's."""


Reason = Annotated[str, Field(max_length=MAX_REASON)] | None
TABLES = (
    Table("participants.jsonl", Participant, ("study_id",),
          fields={"external_id": Name, "excluded_reason": Reason}),
    Table("batches.jsonl", Batch, ("study_id", "mlflow_run_id"), fields={"excluded_reason": Reason}),
    Table("sets.jsonl", DemonstrationSetRow,
          ("study_id", "n_trajectories", "n_comparisons", "resolved", "resolved_for"),
          references={"participant_id": "participants.jsonl"}),
    Table("jobs.jsonl", Job, ("study_id", "lease_token", "lease_expires_at", "worker"),
          references={"batch_id": "batches.jsonl", "demonstration_set_id": "sets.jsonl"}),
    Table("evaluations.jsonl", EvaluationRow, ("study_id", "mlflow_run_id", "in_mlflow", "logged_at"),
          references={"job_id": "jobs.jsonl", "batch_id": "batches.jsonl", "participant_id": "participants.jsonl",
                      "demonstration_set_id": "sets.jsonl"}),
    Table("audit.jsonl", AuditEntry, ("study", "mlflow_state", "mlflow_pending"),
          fields={"action": Literal[tuple(a for a in AUDIT_ACTIONS if a != "delete")], "reason": Reason}),
)
FILES = (STUDY_FILE, *(t.file for t in TABLES))


def _version() -> str:
    try:
        return version("prefeval")
    except PackageNotFoundError:
        return "unknown"


# --- the records' contract ---------------------------------------------------------------------


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True)


class ArrayIn(_Strict):
    """An array as JSON: its dtype, its shape and its items in C order."""

    dtype: Literal[DTYPES]  # type: ignore[valid-type]
    shape: Annotated[list[Annotated[StrictInt, Field(ge=0)]], Field(max_length=4)]
    data: list[float | StrictInt | StrictBool]

    def array(self) -> np.ndarray:
        if math.prod(self.shape) != len(self.data) or len(self.data) > MAX_ARRAY_ITEMS:
            raise ValueError(f"shape {self.shape} does not hold {len(self.data)} items (at most {MAX_ARRAY_ITEMS:,})")
        kinds = {type(x) for x in self.data}
        wanted = np.dtype(self.dtype)
        if (wanted.kind == "b" and kinds - {bool}) or (wanted.kind in "iu" and kinds - {int}):
            raise ValueError(f"a {self.dtype} array holds items of another type")
        if wanted.kind in "iu" and self.data and not (
            np.iinfo(wanted).min <= min(self.data) and max(self.data) <= np.iinfo(wanted).max
        ):
            raise ValueError(f"an item is outside the range of {self.dtype}")
        return np.asarray(self.data, dtype=wanted).reshape(self.shape)


def _column_type(column: Any) -> Any:
    kind = column.type
    if isinstance(kind, NumpyArray):
        return ArrayIn
    if isinstance(kind, UTCDateTime):
        return AwareDatetime
    if isinstance(kind, Boolean):
        return StrictBool
    if isinstance(kind, Integer):
        return StrictInt
    if isinstance(kind, Float):
        return float
    if isinstance(kind, String) and kind.length:  # Text is a String without a length
        return Annotated[str, Field(max_length=kind.length)]
    if isinstance(kind, (String, Text)):
        return Annotated[str, Field(max_length=MAX_TEXT)]
    if isinstance(kind, LargeBinary):
        raise TypeError(f"{column}: bytes have no JSON form; skip the column or give it one")
    return Any  # JSON


def _columns(model: type[Base]) -> dict[str, Any]:
    """Attribute name → column, in the table's order (``metadata_`` is the column ``metadata``)."""
    return {attr.key: attr.columns[0] for attr in model.__mapper__.column_attrs}


def _file_key(attribute: str) -> str:
    return attribute.rstrip("_")


def _record_model(table: Table) -> type[BaseModel]:
    """The strict model of one record: each column's type; nullable ones, or those with a default
    (a record from an older schema may lack them), optional."""
    fields: dict[str, Any] = {}
    for attribute, column in _columns(table.model).items():
        if attribute in table.skip:
            continue
        kind = table.fields.get(attribute, _column_type(column))
        optional = column.nullable or column.default is not None or column.server_default is not None
        if column.primary_key:
            kind, optional = (StrictInt if isinstance(column.type, Integer) else kind), False
        fields[_file_key(attribute)] = (kind | None, None) if optional else (kind, ...)
    return create_model(f"{table.model.__name__}Record", __base__=_Strict, **fields)


RECORDS = {table.file: _record_model(table) for table in TABLES}


class SolutionIn(_Strict):
    optimal_return: float
    least_ideal_return: float
    worst_return: float
    completion_probability: float
    optimality_gap: float | None = None


class StudyRecordIn(_Strict):
    definition: dict[str, Any]
    """A study file, the environment inline (checked as ``POST /studies`` checks one)."""
    state: Literal["ready", "archived"]
    config_hash: Annotated[str, Field(max_length=HASH_LENGTH)]
    environment_hash: Annotated[str, Field(max_length=HASH_LENGTH)]
    created_at: AwareDatetime
    solution: SolutionIn


class FileIn(_Strict):
    sha256: Annotated[str, Field(pattern=r"^[0-9a-f]{64}$")]
    bytes: Annotated[StrictInt, Field(ge=0, le=MAX_FILE_BYTES)]
    records: Annotated[StrictInt, Field(ge=0)]


class ManifestIn(_Strict):
    format: Literal[FORMAT]  # type: ignore[valid-type]
    format_version: Literal[FORMAT_VERSION]  # type: ignore[valid-type]
    prefeval_version: Annotated[str, Field(max_length=100)]
    schema_revision: Annotated[str, Field(max_length=100)]
    study: Name
    exported_at: AwareDatetime
    counts: dict[str, Annotated[StrictInt, Field(ge=0)]]
    files: dict[str, FileIn]


# --- export ------------------------------------------------------------------------------------


def _plain(value: Any) -> Any:
    if isinstance(value, datetime):
        return value.isoformat()
    if isinstance(value, np.ndarray):
        return {"dtype": str(value.dtype), "shape": list(value.shape), "data": value.ravel().tolist()}
    return value


def _line(record: dict[str, Any]) -> bytes:
    return (json.dumps(record, ensure_ascii=False, separators=(",", ":")) + "\n").encode()


class _Written:
    """A file being written: its bytes counted and hashed as they go."""

    def __init__(self, path: Path):
        self.handle, self.digest, self.bytes, self.records = path.open("wb"), hashlib.sha256(), 0, 0

    def write(self, data: bytes) -> None:
        self.handle.write(data)
        self.digest.update(data)
        self.bytes += len(data)
        self.records += 1

    def entry(self) -> dict[str, Any]:
        self.handle.close()
        return {"sha256": self.digest.hexdigest(), "bytes": self.bytes, "records": self.records}


def export_study(db: Database, *, study: str, out: Path) -> dict[str, Any]:
    """Write study ``study`` to the folder ``out`` (new, or empty); returns the manifest.

    Written into a hidden folder beside ``out`` and renamed at the end, so that ``out`` is whole
    or absent. A study still preparing, or with jobs queued or running, is refused: its rows are
    still changing. On PostgreSQL every file is read from one snapshot."""
    out = Path(out)
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise ExportError(f"{out} exists and is not an empty folder: export into a new one")
    out.parent.mkdir(parents=True, exist_ok=True)
    partial = Path(tempfile.mkdtemp(dir=out.parent, prefix=f".{out.name}.partial-"))
    try:
        manifest = _write_export(db, study, partial)
        if out.exists():
            out.rmdir()
        partial.rename(out)
    except BaseException:
        shutil.rmtree(partial, ignore_errors=True)
        raise
    return manifest


def _write_export(db: Database, name: str, folder: Path) -> dict[str, Any]:
    with db.reading() as session:
        if db.dialect == "postgresql":  # one snapshot for every file
            session.connection(execution_options={"isolation_level": "REPEATABLE READ"})
        study = get_study(session, name)
        if study.state not in ("ready", "archived") or study.solution is None:
            raise Conflict(f"study {name!r} is {study.state}: only a ready or archived study can be exported")
        busy = session.scalar(
            select(Job.id).where(Job.study_id == study.id, Job.state.not_in(FINISHED)).limit(1)
        )
        if busy is not None:
            raise Conflict(
                f"study {name!r} has jobs queued or running (job {busy}, say): export it once they are done "
                "('prefeval status' shows them)"
            )
        files = {STUDY_FILE: _Written(folder / STUDY_FILE)}
        files[STUDY_FILE].write(_line(_study_record(study)))
        for table in TABLES:
            written = files[table.file] = _Written(folder / table.file)
            for row in session.scalars(_rows_of(table, study)):
                written.write(_line({
                    _file_key(attribute): _plain(getattr(row, attribute))
                    for attribute in _columns(table.model) if attribute not in table.skip
                }))
    entries = {file: written.entry() for file, written in files.items()}
    manifest = {
        "format": FORMAT, "format_version": FORMAT_VERSION, "prefeval_version": _version(),
        "schema_revision": migration_head(), "study": name, "exported_at": utcnow().isoformat(),
        "counts": {table.file.removesuffix(".jsonl"): entries[table.file]["records"] for table in TABLES},
        "files": entries,
    }
    (folder / MANIFEST).write_text(json.dumps(manifest, indent=2) + "\n")
    return manifest


def _study_record(study: Study) -> dict[str, Any]:
    solution = study.solution
    assert solution is not None  # checked by the caller: a ready study has one
    definition = {"name": study.name, "description": study.description, "environment": study.environment.spec,
                  **study.config, "participation": study.participation}
    return {
        "definition": {key: value for key, value in definition.items() if value is not None},
        "state": study.state, "config_hash": study.config_hash, "environment_hash": study.environment.spec_hash,
        "created_at": study.created_at.isoformat(),
        "solution": {figure: getattr(solution, figure) for figure in SOLUTION_FIGURES},
    }


def _rows_of(table: Table, study: Study) -> Any:
    model: Any = table.model
    if model is AuditEntry:  # the study's own: not those of an earlier study of the same name
        return select(AuditEntry).where(
            AuditEntry.study == study.name, AuditEntry.action != "delete", AuditEntry.created_at >= study.created_at
        ).order_by(AuditEntry.id)
    return select(model).where(model.study_id == study.id).order_by(model.created_at if model is Batch else model.id)


# --- import ------------------------------------------------------------------------------------


@dataclasses.dataclass
class _Record:
    where: str
    """file and line, for every message about it"""
    values: dict[str, Any]


def import_study(db: Database, *, folder: Path, name: str | None = None) -> dict[str, Any]:
    """Store the export in ``folder`` as a new study (``name``, by default the exported one's);
    returns what was imported. Raises ExportError naming the file and line of the first problem
    found, Conflict when the name is taken; writes nothing unless everything is imported."""
    folder = Path(folder)
    manifest = _manifest(folder)
    for file in FILES:
        _check_file(folder, file, manifest.files[file])
    study_record = _study_file(folder, manifest.files[STUDY_FILE])
    definition_data = {**study_record.definition, "name": name or study_record.definition.get("name")}
    try:
        StudyIn.model_validate(definition_data)
        definition = parse_study(definition_data, source=STUDY_FILE, limits=resource_limits(db.settings))
    except ValidationError as exc:
        raise ExportError(f"{STUDY_FILE}: definition: {_first_error(exc)}") from None
    except StudyFileError as exc:
        raise ExportError(str(exc)) from None
    if definition.config_hash != study_record.config_hash:
        raise ExportError(
            f"{STUDY_FILE}: the study's configuration reads differently in this prefeval ({_version()}) than in "
            f"the one that exported it ({manifest.prefeval_version}); nothing imported"
        )
    _name_free(db, definition.name)
    records = {table.file: _records(folder, table, manifest.files[table.file].records) for table in TABLES}
    raw_sets = _checked(db, records)
    solved = solve_definition(db, definition)
    _same_solution(solved.solution, study_record.solution)
    try:
        with db.transaction() as session:
            extra: dict[str, Any] = {"created_at": study_record.created_at}
            if solved.solution is not None:
                extra["state"] = study_record.state
            study = insert_study(session, definition, solved, **extra)
            renamed = _store(session, db, study, records, raw_sets)
    except IntegrityError as exc:  # a rival import of the same name, or a row the checks let through
        if _study_exists(db, definition.name):
            raise Conflict(_taken(definition.name)) from None
        raise ExportError(f"the database refused a row: {exc.orig}; nothing imported") from None
    if study.state == "preparing":
        start_preparing(db, study)
    return {
        "study": definition.name, "from": manifest.study, "prefeval_version": manifest.prefeval_version,
        "counts": {table.file.removesuffix(".jsonl"): len(records[table.file]) for table in TABLES},
        "new_batch_ids": renamed, "state": study.state,
    }


def _first_error(exc: ValidationError) -> str:
    error = exc.errors()[0]
    where = ".".join(str(part) for part in error["loc"])
    more = f" (and {exc.error_count() - 1} more)" if exc.error_count() > 1 else ""
    return f"{where + ': ' if where else ''}{error['msg']}{more}"


def _regular_file(path: Path, file: str) -> os.stat_result:
    try:
        info = path.lstat()
    except FileNotFoundError:
        raise ExportError(f"{file} is missing from {path.parent}") from None
    if not stat.S_ISREG(info.st_mode):
        raise ExportError(f"{file} is not a regular file (a link, say): refused")
    return info


def _manifest(folder: Path) -> ManifestIn:
    if not folder.is_dir():
        raise ExportError(f"{folder} is not a folder (give the folder 'prefeval export' wrote)")
    info = _regular_file(folder / MANIFEST, MANIFEST)
    if info.st_size > MAX_MANIFEST_BYTES:
        raise ExportError(f"{MANIFEST} is {info.st_size:,} bytes; at most {MAX_MANIFEST_BYTES:,}")
    body = (folder / MANIFEST).read_bytes()
    try:
        parse_json(body)  # the API's parser first: finite numbers, bounded nesting, clean strings
        manifest = ManifestIn.model_validate_json(body)
    except BodyError as exc:
        raise ExportError(f"{MANIFEST}: {exc}") from None
    except ValidationError as exc:
        raise ExportError(f"{MANIFEST}: {_first_error(exc)}") from None
    if set(manifest.files) != set(FILES):
        raise ExportError(f"{MANIFEST}: 'files' must name {', '.join(FILES)}, got {', '.join(sorted(manifest.files))}")
    if sum(entry.bytes for entry in manifest.files.values()) > MAX_FILE_BYTES:
        raise ExportError(f"the export is over {MAX_FILE_BYTES:,} bytes in all")
    if not known_revision(manifest.schema_revision):
        raise ExportError(
            f"{MANIFEST}: schema revision {manifest.schema_revision!r} is not one this prefeval ({_version()}) knows: "
            "import with the same or a newer prefeval"
        )
    counts = {t.file.removesuffix(".jsonl"): manifest.files[t.file].records for t in TABLES}
    if manifest.counts != counts:
        raise ExportError(f"{MANIFEST}: 'counts' {manifest.counts} disagree with the files' records {counts}")
    return manifest


def _check_file(folder: Path, file: str, entry: FileIn) -> None:
    path = folder / file
    info = _regular_file(path, file)
    if info.st_size != entry.bytes:
        raise ExportError(f"{file} is {info.st_size:,} bytes; the manifest says {entry.bytes:,}: refused")
    digest = hashlib.sha256()
    with path.open("rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    if digest.hexdigest() != entry.sha256:
        raise ExportError(f"{file}: its SHA-256 is not the manifest's (changed since it was exported?): refused")


def _lines(folder: Path, file: str) -> Iterator[tuple[str, bytes]]:
    with (folder / file).open("rb") as handle:
        number = 0
        while line := handle.readline(MAX_LINE_BYTES + 1):
            number += 1
            if len(line) > MAX_LINE_BYTES:
                raise ExportError(f"{file} line {number}: over {MAX_LINE_BYTES:,} bytes")
            yield f"{file} line {number}", line


def _study_file(folder: Path, entry: FileIn) -> StudyRecordIn:
    lines = list(_lines(folder, STUDY_FILE))
    if len(lines) != 1 or entry.records != 1:
        raise ExportError(f"{STUDY_FILE}: one record expected, found {len(lines)}")
    where, line = lines[0]
    try:
        parse_json(line)  # as the manifest
        return StudyRecordIn.model_validate_json(line)
    except BodyError as exc:
        raise ExportError(f"{where}: {exc}") from None
    except ValidationError as exc:
        raise ExportError(f"{where}: {_first_error(exc)}") from None


def _records(folder: Path, table: Table, expected: int) -> list[_Record]:
    model = RECORDS[table.file]
    arrays = [_file_key(a) for a, column in _columns(table.model).items()
              if isinstance(column.type, NumpyArray) and a not in table.skip]
    found: list[_Record] = []
    ids: set[Any] = set()
    for where, line in _lines(folder, table.file):
        try:
            record = model.model_validate_json(line)
        except ValidationError as exc:
            raise ExportError(f"{where}: {_first_error(exc)}") from None
        values = record.model_dump(exclude_unset=True)
        if values["id"] in ids:
            raise ExportError(f"{where}: id {values['id']!r} is given twice in {table.file}")
        ids.add(values["id"])
        for key in arrays:
            if values.get(key) is not None:
                try:
                    values[key] = getattr(record, key).array()
                except ValueError as exc:
                    raise ExportError(f"{where}: {key}: {exc}") from None
        found.append(_Record(where, values))
    if len(found) != expected:
        raise ExportError(f"{table.file}: {len(found)} records; the manifest says {expected}")
    return found


def _checked(db: Database, records: dict[str, list[_Record]]) -> dict[Any, RawDemonstrationSet]:
    """Every reference, and the sets, metadata and results as the service would have stored them;
    returns each set's RawDemonstrationSet by its id."""
    by_id = {file: {r.values["id"]: r for r in rows} for file, rows in records.items()}
    for table in TABLES:
        for record in records[table.file]:
            for column, target in table.references.items():
                if record.values.get(column) not in by_id[target]:
                    raise ExportError(f"{record.where}: {column} {record.values.get(column)!r} is not in {target}")
    for record in records["participants.jsonl"]:
        problems = metadata_problems(record.values.get("metadata") or {}, settings=db.settings)
        if problems:
            raise ExportError(f"{record.where}: {problems[0]}")
    raw_sets: dict[Any, RawDemonstrationSet] = {}
    hashes: set[str] = set()
    for record in records["sets.jsonl"]:
        content = record.values["content"]
        if not isinstance(content, dict):
            raise ExportError(f"{record.where}: content must be a demonstration set (a JSON object)")
        raw = RawDemonstrationSet.from_json(content, source=record.where)
        participant = by_id["participants.jsonl"][record.values["participant_id"]].values["external_id"]
        try:
            check_limits([raw], settings=db.settings)  # the API's contract for a submitted set
            check_demonstration_sets([raw], settings=db.settings)
        except DemonstrationError as exc:
            raise ExportError(f"{record.where}: {exc}") from None
        if raw.to_json() != content:
            raise ExportError(f"{record.where}: content has keys a demonstration set does not take")
        if raw.participant != participant:
            raise ExportError(f"{record.where}: the set is {raw.participant!r}'s, its participant_id {participant!r}'s")
        if raw.content_hash() != record.values["content_hash"] or raw.content_hash() in hashes:
            raise ExportError(f"{record.where}: content_hash is not its content's, or the set is given twice")
        hashes.add(raw.content_hash())
        raw_sets[record.values["id"]] = raw
    jobs = by_id["jobs.jsonl"]
    of_set: set[tuple[Any, str]] = set()
    for record in records["jobs.jsonl"]:
        key = (record.values["demonstration_set_id"], record.values["config_hash"])
        if record.values["state"] not in FINISHED or key in of_set:
            raise ExportError(f"{record.where}: a job must be succeeded or failed, one per set and configuration")
        of_set.add(key)
    evaluated: set[Any] = set()
    for record in records["evaluations.jsonl"]:
        job = jobs[record.values["job_id"]].values
        set_row = by_id["sets.jsonl"][job["demonstration_set_id"]].values
        same = (record.values["batch_id"], record.values["demonstration_set_id"], record.values["participant_id"],
                record.values["config_hash"])
        if job["state"] != "succeeded" or job["id"] in evaluated or same != (
            job["batch_id"], job["demonstration_set_id"], set_row["participant_id"], job["config_hash"]
        ):
            raise ExportError(f"{record.where}: not the one evaluation of a succeeded job, its set and participant")
        evaluated.add(job["id"])
    missing = [
        r.where for r in records["jobs.jsonl"] if r.values["state"] == "succeeded" and r.values["id"] not in evaluated
    ]
    if missing:
        raise ExportError(f"{missing[0]}: a succeeded job without its evaluation in evaluations.jsonl")
    return raw_sets


def _same_solution(solved: Any, exported: SolutionIn) -> None:
    """Refuse a solution computed here whose figures are not the exported study's (the solver's
    rules changed between the two versions): its evaluations would not agree with it."""
    if solved is None:  # a large world: solved after the commit, by the study's prepare job
        return
    for figure in SOLUTION_FIGURES:
        here, there = getattr(solved, figure), getattr(exported, figure)
        if there is None and here in (None, 0.0):
            continue
        if there is None or here is None or not math.isclose(here, there, rel_tol=SOLUTION_TOLERANCE,
                                                              abs_tol=SOLUTION_TOLERANCE):
            raise ExportError(
                f"{STUDY_FILE}: solution.{figure} is {there} in the export, {here} solved here: this prefeval "
                "solves the environment differently; nothing imported"
            )


def _study_exists(db: Database, name: str) -> bool:
    with db.reading() as session:
        return session.scalar(select(Study.id).where(Study.name == name)) is not None


def _taken(name: str) -> str:
    return (f"a study named {name!r} already exists in this database: import under another name with --as NEW_NAME "
            "(?as=NEW_NAME in the API)")


def _name_free(db: Database, name: str) -> None:
    if _study_exists(db, name):
        raise Conflict(_taken(name))


def _store(
    session: Session, db: Database, study: Study, records: dict[str, list[_Record]],
    raw_sets: dict[Any, RawDemonstrationSet],
) -> bool:
    """Every row, with new ids in the export's order; returns whether the batches got new ids
    (theirs were taken: by the exported study itself, or an earlier import of it)."""
    exported_batches = [r.values["id"] for r in records["batches.jsonl"]]
    taken = bool(exported_batches) and session.scalar(
        select(Batch.id).where(Batch.id.in_(exported_batches)).limit(1)
    ) is not None
    ids: dict[str, dict[Any, Any]] = {
        "batches.jsonl": {old: str(uuid.uuid4()) if taken else old for old in exported_batches}
    }
    checker = SubmitContext(  # as a submit checks its sets, the study's state aside (an archived one too)
        id=study.id, name=study.name, config_hash=study.config_hash, environment_hash=study.environment.spec_hash,
        mdp=mdp_of(study.environment), pad_with_stay=study_options_of(study.config).pad_with_stay,
        learner=study.config.get("learner", "demonstrations"),
    )
    rounds: list[list[Any]] = []  # a check takes one set per participant: each one's k-th set in round k
    seen: Counter[str] = Counter()
    for set_id, raw in raw_sets.items():
        if seen[raw.participant] == len(rounds):
            rounds.append([])
        rounds[seen[raw.participant]].append(set_id)
        seen[raw.participant] += 1
    resolved: dict[Any, bytes] = {}
    try:
        for ids_of_round in rounds:
            checked = checker.check([raw_sets[set_id] for set_id in ids_of_round])
            resolved.update(zip(ids_of_round, map(encode_resolved, checked)))
    except DemonstrationError as exc:
        raise ExportError(f"a set does not fit the study's environment: {exc}") from None
    for table in TABLES:
        rows: list[tuple[Any, Any]] = []
        for record in records[table.file]:
            values = dict(record.values)
            old = values.pop("id")
            for column, target in table.references.items():
                values[column] = ids[target][values[column]]
            values = {_attribute(table, key): value for key, value in values.items()}
            if table.model is Batch:
                values["id"] = ids["batches.jsonl"][old]
            if table.model is AuditEntry:
                values["study"] = study.name
                if values.get("batch_id") in ids["batches.jsonl"]:
                    values["batch_id"] = ids["batches.jsonl"][values["batch_id"]]
            else:
                values["study_id"] = study.id
            if table.model is DemonstrationSetRow:
                raw = raw_sets[old]
                values.update(content=raw.to_json(), n_trajectories=len(raw.trajectories),
                              n_comparisons=len(raw.comparisons), resolved=resolved[old],
                              resolved_for=checker.resolution_key)
            rows.append((old, table.model(**values)))
        session.add_all([row for _, row in rows])
        session.flush()  # in the order added: job ids keep the export's order, which "current" reads
        if table.model is not Batch:
            ids[table.file] = {old: row.id for old, row in rows}
    return taken


def _attribute(table: Table, key: str) -> str:
    return key + "_" if key + "_" in _columns(table.model) else key


