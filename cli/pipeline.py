"""The study pipeline's commands: database, studies, submit, workers, status, results, demo.

Each command builds its context (service.context: the settings, database, queue and tracker)
from the environment once, and calls the service layer with it; nothing here knows SQL or
Celery beyond which function to call.
"""

from __future__ import annotations

import contextlib
import io
import itertools
import json
import shutil
import sys
import time
from pathlib import Path

import click

from cli.output import duration_text, interval, number, print_agreement, print_table, progress_bar
from prefeval.verdict import VERDICTS
from service.errors import ServiceError, TrackingUnavailable

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"
DEMO_REPORT = "report"
"""Where ``prefeval demo`` writes the study report, in the directory it runs in."""
TABLE_COLUMNS = (
    "participant", "alpha", "alpha_interval", "beta", "learned_return", "optimal_return", "least_ideal_return",
    "verdict", "preference_case", "mlflow_run_id",
)
SET_COLUMNS = ("submitted_at", "current")
"""Which set a row evaluates, in a table that may hold more than the current ones (``results
--all-sets``, a submit that sent sets again)."""


def _context():
    """The command's context (service.context): built from the environment once per command,
    the one place the command line reads its settings."""
    from service.context import Context  # lazy: `prefeval --help` stays fast

    meta = click.get_current_context().find_root().meta
    if "prefeval.context" not in meta:
        meta["prefeval.context"] = Context.from_env()
    return meta["prefeval.context"]


def _settings():
    return _context().settings


def _database(*, check: bool = True):
    db = _context().database
    if check:
        db.check_schema()
    return db


# --- db, config ----------------------------------------------------------------------------


@click.group()
def db() -> None:
    """The SQL store's schema.

    \b
    Example:
      PREFEVAL_DATABASE_URL=postgresql://prefeval@localhost/prefeval prefeval db upgrade
    """


@db.command("upgrade")
@click.option("--revision", default="head", show_default=True, help="Alembic revision to bring the database to.")
def db_upgrade(revision: str) -> None:
    """Bring the database to the newest schema (creates it when empty).

    \b
    Example:
      prefeval db upgrade
    """
    from service.store.db import upgrade  # lazy: `prefeval --help` stays fast

    settings = _settings()
    before, after = upgrade(settings, revision)
    where = settings.describe_database()
    if before == after:
        click.echo(f"{where}: already at revision {after}")
    else:
        click.echo(f"{where}: upgraded from {before or 'an empty database'} to revision {after}")


@click.command("config")
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object.")
def config(as_json: bool) -> None:
    """Print the settings in use, each with its environment variable and where it came from.

    \b
    Example:
      PREFEVAL_BROKER_URL=redis://localhost:6379/0 prefeval config
    """
    settings = _settings()
    rows = settings.describe()
    if as_json:
        click.echo(json.dumps({variable: value for variable, value, _ in rows}))
        return
    click.echo(f"mode: {'embedded (jobs run in-process)' if settings.embedded else 'queue (Celery workers)'}")
    print_table([{"variable": v, "value": value, "from": src} for v, value, src in rows], ["variable", "value", "from"])


# --- studies --------------------------------------------------------------------------------


@click.group()
def study() -> None:
    """Create and inspect studies.

    \b
    Example:
      prefeval study create examples/thesis/study.yaml
      prefeval study list
      prefeval study show thesis-sample
    """


@study.command("create")
@click.argument("study_file", type=click.Path(exists=True, dir_okay=False))
def study_create(study_file: str) -> None:
    """Create a study from STUDY_FILE (YAML): name, environment, reward_observability.

    The environment's solution (π*, π̃, β) is computed once, here. Creating the same study
    again changes nothing.

    \b
    Example:
      prefeval study create examples/thesis/study.yaml
    """
    from service.studies import create_study, load_study_file, resource_limits  # lazy: `prefeval --help` stays fast

    definition = load_study_file(study_file, limits=resource_limits(_settings()))
    db = _database()
    created_study, created = create_study(db, definition)
    _echo_study_created(created_study.name, created)
    _echo_where_to_look(_settings(), db, created_study.name)


def _echo_study_created(name: str, created: bool) -> None:
    from service.studies import describe_study  # lazy: `prefeval --help` stays fast

    info = describe_study(_database(check=False), name)
    verb = "created" if created else "already exists, unchanged:"
    click.echo(
        f"study {name} {verb} {info['environment']['name']} ({info['environment']['n_states']:,} states), "
        f"optimal_return {number(info['optimal_return'], 6)}, "
        f"least_ideal_return {number(info['least_ideal_return'], 6)}, "
        f"beta {number(info['beta'])}{' (fixed)' if info['beta_fixed'] else ''}"
    )


@study.command("list")
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object per study, one per line.")
def study_list(as_json: bool) -> None:
    """List the studies with their job counts.

    \b
    Example:
      prefeval study list
    """
    from service.studies import list_studies  # lazy: `prefeval --help` stays fast

    with _database().reading() as session:
        rows = list_studies(session)
    if as_json:
        for row in rows:
            click.echo(json.dumps(row))
        return
    if not rows:
        click.echo("no studies yet; create one with 'prefeval study create STUDY.yaml'")
        return
    for row in rows:
        row["beta"] = number(row["beta"])
    print_table(rows, ["name", "environment", "reward_observability", "beta", "jobs", "succeeded", "created_at"])


BASE_URL = click.option(
    "--base-url", envvar="PREFEVAL_PUBLIC_URL", default="http://127.0.0.1:8000", show_default=True,
    help="Where participants reach 'prefeval serve' (or PREFEVAL_PUBLIC_URL): the links start with it.",
)


@study.command("show")
@click.argument("name")
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object.")
@BASE_URL
def study_show(name: str, as_json: bool, base_url: str) -> None:
    """Show a study: environment, solution, configuration, job and verdict counts.

    \b
    Example:
      prefeval study show thesis-sample
    """
    from service.studies import describe_study  # lazy: `prefeval --help` stays fast

    info = describe_study(_database(), name)
    if as_json:
        click.echo(json.dumps(info))
        return
    env = info["environment"]
    lines = [
        ("study", info["name"] + (f" ({info['description']})" if info["description"] else "")),
        (
            "environment",
            f"{env['name']} ({env['kind']}, {env['n_states']:,} states, horizon {env['horizon']}, "
            f"{env['spec_hash'][:12]})",
        ),
        ("reward_observability", info["reward_observability"]),
        ("score", info["score"]),
        ("optimal_return", number(info["optimal_return"], 6)),
        ("least_ideal_return", number(info["least_ideal_return"], 6)),
        ("beta", number(info["beta"]) + (" (fixed)" if info["beta_fixed"] else "")),
        ("has_ties", f"yes, {len(info['ties'])} tie(s)" if info["has_ties"] else "no"),
        ("learner", " ".join([info["config"].get("learner", "demonstrations"), *_comparison_settings(info["config"])])),
        ("irl", json.dumps(info["config"]["irl"])),
        ("solver", info["config"]["solver"]),
        ("jobs", ", ".join(f"{k} {v}" for k, v in info["jobs"].items())),
        ("verdicts", ", ".join(f"{k} {v}" for k, v in sorted(info["verdicts"].items())) or "-"),
        ("mlflow_experiment_id", info["mlflow_experiment_id"] or "- (nothing logged yet)"),
    ]
    if info["participation"]:
        from service.participation import participation_link  # lazy: `prefeval --help` stays fast

        link = participation_link(info["participation"], study=info["name"], base_url=base_url)
        lines.append(("participation", f"{info['participation']['mode']}: {link}"))
    width = max(len(k) for k, _ in lines)
    for key, value in lines:
        click.echo(f"{key.ljust(width)}  {value}")


def _comparison_settings(config: dict) -> list[str]:
    """The comparison learner's settings as JSON, when the study learns from comparisons."""
    return [json.dumps(config["comparisons"])] if "comparisons" in config else []

@study.command("archive")
@click.argument("name")
@click.option("--undo", is_flag=True, help="Take the study out of the archive: ready for submits again.")
def study_archive(name: str, undo: bool) -> None:
    """Archive study NAME: read-only, submits to it are refused (its results stay readable).

    \b
    Example:
      prefeval study archive thesis-sample
    """
    from service.stewardship import archive_study  # lazy: `prefeval --help` stays fast

    outcome = archive_study(_database(), study=name, operator=_operator(), archived=not undo)
    state = "archived" if not undo else "ready"
    click.echo(f"study {name} {'was already' if outcome.again else 'is now'} {state}")


@study.command("delete")
@click.argument("name")
@click.option("--yes", is_flag=True, help="Delete without asking to type the study's name.")
@click.option("--reason", help="Why (kept in the audit log).")
def study_delete(name: str, yes: bool, reason: str | None) -> None:
    """Delete study NAME with everything in it: participants, sets, jobs, evaluations, tokens,
    and its MLflow experiment's runs (the experiment is marked deleted). Asks for the name first.

    \b
    Example:
      prefeval study delete pilot-by-mistake --yes
    """
    from service.stewardship import delete_study, study_contents  # lazy: `prefeval --help` stays fast

    db = _database()
    counts = study_contents(db, study=name)
    click.echo(
        f"deleting study {name} deletes {counts['participants']} participant(s), {counts['sets']} set(s), "
        f"{counts['evaluations']} evaluation(s), {counts['jobs']} job(s), {counts['tokens']} token(s) and "
        f"{counts['mlflow_runs']} MLflow run(s) with its experiment; this cannot be undone"
    )
    if not yes:
        typed = click.prompt("type the study's name to delete it", default="", show_default=False)
        if typed != name:
            raise ServiceError(f"{typed!r} is not {name!r}: nothing deleted")
    outcome = delete_study(_context(), study=name, operator=_operator(), reason=reason)
    _echo_outcome(f"study {name}", "deleted", outcome)


def _operator() -> str:
    """Who the audit log records for a command: the user running it."""
    import getpass  # lazy: `prefeval --help` stays fast

    try:
        return f"{getpass.getuser()} (command line)"
    except (KeyError, OSError):  # no user name for this uid (a container)
        return "command line"


def _echo_outcome(what: str, verb: str, outcome) -> None:
    """One line for an action of service.stewardship, and the MLflow warning on stderr."""
    removed = outcome.entry["removed"]
    counts = ", ".join(f"{v} {k.replace('_', ' ')}" for k, v in removed.items() if isinstance(v, int))
    state = {"pending": "; MLflow deletion pending", "done": "; deleted in MLflow too"}.get(
        outcome.entry["mlflow_state"], ""
    )
    if outcome.again:
        click.echo(f"{what} was already {verb} (audit entry {outcome.entry['id']}){state}")
    else:
        done = f"{what} {verb}" + (f": {counts}" if counts else "")
        click.echo(f"{done}{state} (audit entry {outcome.entry['id']})")
    if outcome.warning:
        click.echo(f"warning: {outcome.warning}", err=True)


# --- participants: withdrawal and exclusion -------------------------------------------------------


@click.group()
def participant() -> None:
    """Withdraw participants, or exclude them (or a batch) from the analysis.

    \b
    Example:
      prefeval participant withdraw thesis-sample P02 --reason "consent withdrawn"
      prefeval participant exclude thesis-sample P03 --reason "did not follow the instructions"
      prefeval participant exclude thesis-sample --batch 1f0c --reason "test submission"
      prefeval participant include thesis-sample P03
    """


@participant.command("withdraw")
@click.argument("name")
@click.argument("participant_id", metavar="PARTICIPANT")
@click.option("--reason", required=True, help="Why (kept in the audit log; no personal data, please).")
def participant_withdraw(name: str, participant_id: str, reason: str) -> None:
    """Delete everything of PARTICIPANT in study NAME: sets, jobs, evaluations and MLflow runs.

    The audit log keeps who, when, why and an opaque hash of the id. If MLflow cannot be
    reached, the SQL side is done and the runs are deleted by the same command again or by
    'prefeval sync'.

    \b
    Example:
      prefeval participant withdraw thesis-sample P02 --reason "consent withdrawn"
    """
    from service.stewardship import withdraw_participant  # lazy: `prefeval --help` stays fast

    _database()  # refuse a database that is not at head
    outcome = withdraw_participant(
        _context(), study=name, participant=participant_id, reason=reason, operator=_operator()
    )
    _echo_outcome(f"participant {participant_id} of study {name}", "withdrawn", outcome)


@participant.command("sessions")
@click.argument("name")
@click.option("--json", "as_json", is_flag=True, help="One JSON object a line, with each session's episodes as posted.")
def participant_sessions(name: str, as_json: bool) -> None:
    """The study app's sessions of study NAME: each participant, where they stand (in progress,
    finished, abandoned), their episodes and their completion code once their set is in.

    An abandoned session (past its expiry, unfinished) never submitted a set: its episodes are
    kept here (--json shows them), not in 'results'.

    \b
    Example:
      prefeval participant sessions pilot
    """
    from service.participation import mark_abandoned, session_rows  # lazy: `prefeval --help` stays fast

    db = _database()
    mark_abandoned(db, study=name)
    rows = session_rows(db, study=name)
    if as_json:
        for row in rows:
            click.echo(json.dumps(row))
        return
    if not rows:
        click.echo(f"study {name}: no app session yet", err=True)
        return
    shown = [{**row, "condition": row["condition"] or "-", "batch": row["batch"] or "-",
              "completion_code": row["completion_code"] or "-"} for row in rows]
    print_table(shown, ["participant", "state", "stage", "episodes_done", "condition", "completion_code",
                        "started_at", "expires_at", "batch"])


@participant.command("exclude")
@click.argument("name")
@click.argument("participant_id", metavar="[PARTICIPANT]", required=False)
@click.option("--batch", help="Exclude this batch instead (its id, or the start of only one).")
@click.option("--reason", required=True, help="Why: shown in 'results' and kept in the audit log.")
def participant_exclude(name: str, participant_id: str | None, batch: str | None, reason: str) -> None:
    """Leave PARTICIPANT (or --batch) of study NAME out of the report's groups and statistics and
    the summary; nothing is deleted, and 'results' shows the reason in its excluded column.

    \b
    Example:
      prefeval participant exclude thesis-sample P03 --reason "did not follow the instructions"
    """
    _exclusion(name, participant_id, batch, reason, excluded=True)


@participant.command("include")
@click.argument("name")
@click.argument("participant_id", metavar="[PARTICIPANT]", required=False)
@click.option("--batch", help="Include this batch instead (its id, or the start of only one).")
def participant_include(name: str, participant_id: str | None, batch: str | None) -> None:
    """Take an excluded PARTICIPANT (or --batch) of study NAME back into the analysis.

    \b
    Example:
      prefeval participant include thesis-sample P03
    """
    _exclusion(name, participant_id, batch, None, excluded=False)


def _exclusion(name: str, participant_id: str | None, batch: str | None, reason: str | None, *, excluded: bool) -> None:
    from service.stewardship import exclude  # lazy: `prefeval --help` stays fast

    if (participant_id is None) == (batch is None):
        raise click.UsageError("give a PARTICIPANT or --batch BATCH_ID, not both")
    outcome = exclude(
        _database(), study=name, participant=participant_id, batch=batch, reason=reason, operator=_operator(),
        excluded=excluded,
    )
    what = f"participant {participant_id}" if participant_id is not None else f"batch {outcome.entry['batch'] or batch}"
    verb = "excluded" if excluded else "included"
    if outcome.again:
        click.echo(f"{what} of study {name} was already {verb}; nothing changed")
    else:
        click.echo(f"{what} of study {name} {verb} (audit entry {outcome.entry['id']})")



# --- submit, status, results ---------------------------------------------------------------


@click.command()
@click.argument("name")
@click.argument("files", nargs=-1, required=True, type=click.Path(exists=True, dir_okay=False))
@click.option("--wait", is_flag=True, help="Show a progress bar until the batch is done, then its results.")
def submit(name: str, files: tuple[str, ...], wait: bool) -> None:
    """Submit a batch of demonstration sets to study NAME.

    FILES hold JSON (one set or a list) or JSON Lines. The whole batch is checked first and
    refused whole, with every problem listed, if any set is bad. A set sent again is the same
    job. Without a broker (the embedded mode) the jobs run here, before this returns.

    \b
    Example:
      prefeval submit thesis-sample examples/thesis/participants.jsonl --wait
    """
    # Lazy: `prefeval --help` stays fast.
    from prefeval.demonstrations import read_demonstration_files
    from service.studies import submit_context
    from service.submission import submit_and_publish

    settings = _settings()
    db = _database()

    def check(raw_sets):  # against the study's environment, where a file has problems of its own
        with db.reading() as session:
            submit_context(db, session, name).check(raw_sets)

    raw_sets = read_demonstration_files(files, check=check)
    bar = None

    def stored(submitted):  # the batch is committed: say so before any job runs
        nonlocal bar
        _echo_batch(submitted)
        if settings.embedded and submitted.to_publish:
            bar = progress_bar(len(submitted.to_publish), "evaluating (embedded)")
            return lambda part: bar.update(len(part))
        return None

    try:
        submitted = submit_and_publish(
            _context(), study=name, raw_sets=raw_sets, source=", ".join(files), on_stored=stored
        )
    finally:
        if bar is not None:
            bar.render_finish()
    if submitted.warning:
        click.echo(f"warning: {submitted.warning}", err=True)
    elif submitted.to_publish and not settings.embedded:
        click.echo(f"published to {settings.queue}; follow it with 'prefeval status {name}'")
    if (wait and submitted.published) or settings.embedded:
        if not settings.embedded:
            _wait(db, submitted.job_ids)
        _print_results(_results(db, name, job_ids=submitted.job_ids), "table", sets=bool(submitted.resubmitted))
    if not submitted.warning:
        _echo_where_to_look(settings, db, name)


def _echo_batch(submitted) -> None:
    new = submitted.new_job_ids
    click.echo(
        f"batch {submitted.batch_id}: {len(submitted.job_ids)} job(s), {len(new)} new"
        + (f", {len(submitted.job_ids) - len(new)} already submitted" if len(new) < len(submitted.job_ids) else "")
    )
    for known in submitted.resubmitted:
        click.echo(f"  {known['note']}")


def _wait(db, job_ids: list[int], poll_seconds: float = 0.5) -> None:
    from service.read.queries import batch_progress  # lazy: `prefeval --help` stays fast

    state = batch_progress(db, job_ids=job_ids)
    with progress_bar(len(job_ids), "evaluating") as bar:
        shown = 0.0
        while True:
            step = state["done"] - shown
            if step > 0:
                bar.update(step)  # whole and partial jobs (IRL progress of running ones)
                shown = state["done"]
            if state["finished"]:
                break
            time.sleep(poll_seconds)
            state = batch_progress(db, job_ids=job_ids)
    jobs = state["jobs"]
    if jobs["failed"]:
        click.echo(f"{jobs['failed']} job(s) failed; 'prefeval status' gives the reasons", err=True)


def _results(db, name, **filters):
    from service.read.queries import study_results  # lazy: `prefeval --help` stays fast

    return study_results(db, study=name, **filters)


def _print_results(
    rows: list[dict], fmt: str = "table", *, why_empty: str = "no results yet", sets: bool = False
) -> None:
    """Rows as a table (``_export_results`` writes the file formats); ``sets``: with the columns
    that say which set each row evaluates and whether it is the current one."""
    if not rows:
        click.echo(why_empty)
        return
    columns = [*TABLE_COLUMNS, *(SET_COLUMNS if sets else ())]
    table = [
        {
            **{c: row[c] for c in columns if c in row},
            "current": "yes" if row["current"] else "no",
            "submitted_at": row["submitted_at"][:19].replace("T", " "),  # UTC, to the second
            "alpha_interval": interval(row["alpha_min"], row["alpha_max"]),
            **{
                c: number(row[c], 6)
                for c in ("alpha", "beta", "learned_return", "optimal_return", "least_ideal_return")
            },
            "mlflow_run_id": row["mlflow_run_id"] or "- (not in MLflow yet)",
            "excluded": row.get("excluded") or "-",
        }
        for row in rows
    ]
    # The column only where a row is excluded (prefeval participant exclude): else it says nothing.
    excluded = ("excluded",) if any(row.get("excluded") for row in rows) else ()
    print_table(table, [*columns, *excluded])
    print_agreement(rows)


def _export_results(db, name: str, fmt: str, *, output: Path | None, filters: dict) -> int:
    """The study's rows as one JSON array, JSON Lines, CSV or Parquet (metadata as
    ``metadata.KEY`` columns; the header or schema even with no row), to ``output`` or stdout,
    read from SQL a page at a time (each page after the last one's job): a study of any size
    in the memory of a page. Returns the rows written."""
    from service.read.queries import ROW_KEYS, iter_results  # lazy: `prefeval --help` stays fast
    from service.read.reports import csv_chunks, metadata_columns, parquet_pages

    def pages(**options):
        return iter_results(db, study=name, **filters, **options)

    if fmt == "parquet":
        if output is not None:
            return parquet_pages(pages, output, columns=ROW_KEYS)
        buffer = io.BytesIO()  # Parquet's footer is written last: stdout may be a pipe
        written = parquet_pages(pages, buffer, columns=ROW_KEYS)
        sys.stdout.buffer.write(buffer.getvalue())
        sys.stdout.buffer.flush()
        return written
    written = 0

    def counted(rows):
        nonlocal written
        written += len(rows)
        return rows

    if fmt == "csv":
        keys = metadata_columns(pages(metadata_only=True))
        chunks = csv_chunks((counted(p) for p in pages()), columns=ROW_KEYS, metadata_columns=keys)
    elif fmt == "jsonl":
        chunks = ("".join(json.dumps(row) + "\n" for row in counted(p)) for p in pages())
    else:  # what json.dumps(rows) writes: "[", the rows joined by ", ", "]" (pages are never empty)
        chunks = itertools.chain(
            ["["], (("" if i == 0 else ", ") + ", ".join(json.dumps(row) for row in counted(p))
                    for i, p in enumerate(pages())), ["]\n"])
    with contextlib.ExitStack() as stack:
        sink = stack.enter_context(output.open("w", encoding="utf-8", newline="")) if output else None
        for chunk in chunks:
            if sink is None:
                click.echo(chunk, nl=False)
            else:
                sink.write(chunk)
    return written


def _metadata_filters(pairs: tuple[str, ...]) -> dict[str, str]:
    filters = {}
    for pair in pairs:
        key, sep, value = pair.partition("=")
        if not sep or not key:
            raise click.BadParameter(f"{pair!r} is not KEY=VALUE", param_hint="--metadata")
        filters[key] = value
    return filters


REPORT_COLUMNS = (
    "by", "value", "participants", "adaptable", "unadaptable", "depends", "undefined", "share_adaptable",
    "share_adaptable_ci", "alpha_mean", "alpha_median", "alpha_ci",
)
COMPARISON_COLUMNS = (
    "by", "a", "b", "share_difference", "share_difference_ci", "fisher_p", "fisher_p_holm", "alpha_difference",
    "alpha_effect", "alpha_effect_ci", "mannwhitney_p", "mannwhitney_p_holm", "small_n",
)


def _cell(value) -> str:
    if isinstance(value, list):
        return "[" + ", ".join(number(v) for v in value) + "]"
    return number(value) if isinstance(value, float) else "-" if value is None else str(value)


PARTICIPANT_FIGURES = 12
"""Participant figures in a report by default (service.read.reports.PARTICIPANT_FIGURES: loaded
late, for `prefeval --help`)."""


@click.command()
@click.argument("name")
@click.option("--by", "by", multiple=True, metavar="KEY", help="Group by this metadata key too (repeatable).")
@click.option("--seed", default=0, show_default=True, type=click.IntRange(0, 2**32 - 1), help="Bootstrap seed.")
@click.option("--json", "as_json", is_flag=True, help="Print the whole report as one JSON object.")
@click.option(
    "--out", "out", type=click.Path(file_okay=False, path_type=Path), metavar="DIR",
    help="Also write report.html, the figures (PNG, SVG), participants.csv and .parquet into DIR, "
    "and log them to the study in MLflow.",
)
@click.option(
    "--figures", "figures_of", default=str(PARTICIPANT_FIGURES), show_default=True, metavar="N|all",
    callback=lambda _ctx, _param, value: _figure_count(value),
    help="Participant figures in --out's report: N, chosen to show each verdict and group first, or all.",
)
def report(
    name: str, by: tuple[str, ...], seed: int, as_json: bool, out: Path | None, figures_of: int | None
) -> None:
    """The study as a whole: each participant once (its current evaluation), groups by study,
    batch and each --by key, and comparisons between the groups of a key.

    Share adaptable with a Wilson 95% interval, α's mean and median with a seeded bootstrap 95%
    interval; between two groups, the difference in share adaptable (Newcombe's interval,
    Fisher's exact test) and in α (Mann–Whitney U).

    With --out, the report is also written to DIR as one self-contained report.html (figures
    embedded, nothing fetched from the network) beside its figures and the per-participant
    exports, and logged to the study's "study report" run in MLflow; if MLflow cannot be
    reached that is a warning, and the files are written all the same.

    \b
    Example:
      prefeval report thesis-sample --by condition
      prefeval report thesis-sample --by condition --out report/
    """
    from service.read.reports import study_report  # lazy: `prefeval --help` stays fast

    db = _database()
    document = study_report(db, study=name, by=by, seed=seed)
    if as_json:
        click.echo(json.dumps(document))
    elif not document["participants"]:
        click.echo(f"no evaluations in study {name} yet")
    else:
        print_table([{c: _cell(g[c]) for c in REPORT_COLUMNS} for g in document["groups"]], list(REPORT_COLUMNS))
        if document["comparisons"]:
            click.echo("")
            rows = [{c: _cell(x[c]) for c in COMPARISON_COLUMNS} for x in document["comparisons"]]
            print_table(rows, list(COMPARISON_COLUMNS))
        print_agreement(document["participants"])
    if document["excluded"] and not as_json:
        click.echo(f"{document['excluded']} participant(s) excluded from the analysis")
    if document["participants"] and not as_json:
        _echo_where_to_look(_settings(), db, name)
    if out is not None:  # last: where the report is ends the output
        if not as_json:
            click.echo("")
        _write_report(db, name, out=out, by=by, seed=seed, err=as_json, figures_of=figures_of)


def _figure_count(value: str) -> int | None:
    if value == "all":
        return None
    if not value.isdigit():
        raise click.BadParameter(f"{value!r} is neither a count nor 'all'", param_hint="--figures")
    return int(value)


def _write_report(
    db, name: str, *, out: Path, by: tuple[str, ...], seed: int, err: bool = False,
    figures_of: int | None = PARTICIPANT_FIGURES,
) -> None:
    """Write the report folder, log it to MLflow (a warning if MLflow cannot be reached: the
    files are the report, MLflow a copy), then say where it is."""
    from service.read.reports import write_report  # lazy: `prefeval --help` stays fast
    from service.tracking import report_experiment_name

    written = write_report(db, study=name, out=out, by=by, seed=seed, figures_of=figures_of)
    try:
        tracker = _context().tracker  # opened here: a tracking server that is down is a warning
        run_id = tracker.log_study_report(study=name, folder=written.folder, description=_description(db, name))
        where = report_experiment_name(name)
        click.echo(f"logged to MLflow as run {run_id} (\"study report\") of experiment {where}", err=err)
    except TrackingUnavailable as exc:
        click.echo(f"warning: the report is not in MLflow: {exc}", err=True)
    # Last, so that it is the line a reader looks for.
    click.echo(f"report of study {name} ({len(written.files)} files in {written.folder}): {written.html}", err=err)


def _description(db, study: str) -> str | None:
    from service.studies import describe_study  # lazy: `prefeval --help` stays fast

    return describe_study(db, study).get("description")


@click.command()
@click.argument("name")
@click.option(
    "--format", "fmt", type=click.Choice(["table", "json", "jsonl", "csv", "parquet"]), default="table",
    show_default=True,
    help="json: one array; jsonl: one object a line; csv and parquet: metadata as metadata.KEY columns.",
)
@click.option(
    "--output", "-o", "output", type=click.Path(dir_okay=False, writable=True, path_type=Path), metavar="FILE",
    help="Write to FILE instead of stdout (parquet needs it, or a stdout that is not a terminal).",
)
@click.option("--verdict", type=click.Choice(VERDICTS), help="Only participants with this verdict.")
@click.option("--batch", "batch", help="Only this batch (its id, or the start of it).")
@click.option(
    "--metadata", "metadata", multiple=True, metavar="KEY=VALUE",
    help="Only participants whose metadata KEY is VALUE (repeatable).",
)
@click.option("--all-sets", is_flag=True, help="Every evaluated set, not only each participant's latest.")
def results(
    name: str, fmt: str, output: Path | None, verdict: str | None, batch: str | None, metadata: tuple[str, ...],
    all_sets: bool,
) -> None:
    """One row per participant of study NAME (its latest set's evaluation): α, β, returns,
    verdict, preference case, MLflow run. CSV and Parquet have the metadata as
    ``metadata.KEY`` columns. Parquet is binary: it goes to --output FILE, or to stdout only
    when stdout is not a terminal (a pipe or a file).

    \b
    Example:
      prefeval results thesis-sample --format csv --metadata condition=A > condition-a.csv
      prefeval results thesis-sample --format parquet --output results.parquet
    """
    if fmt == "parquet" and output is None and sys.stdout.isatty():
        raise click.UsageError("parquet is binary: give --output FILE, or redirect stdout to a file or a pipe")
    if fmt == "table" and output is not None:
        raise click.UsageError("--output needs a file format: --format json, jsonl, csv or parquet")
    filters = _metadata_filters(metadata)
    db = _database()
    selection = {"verdict": verdict, "batch": batch, "metadata": filters or None, "current": not all_sets}
    why = f"no evaluations in study {name} yet"
    if fmt == "table":
        rows = _results(db, name, **selection)
        if not rows and (verdict or batch or filters) and _any_results(db, name):
            why = f"no participant of study {name} matches the filter"
        _print_results(rows, fmt, why_empty=why, sets=all_sets)
        return
    written = _export_results(db, name, fmt, output=output, filters=selection)
    if output is not None:
        click.echo(f"{written} row(s) written to {output}", err=True)
    if not written:  # the output is still valid ([], the CSV header): the reason goes to stderr
        if (verdict or batch or filters) and _any_results(db, name):
            why = f"no participant of study {name} matches the filter"
        click.echo(why, err=True)


def _any_results(db, name: str) -> bool:
    from service.read.queries import results_page  # lazy: `prefeval --help` stays fast

    return results_page(db, study=name, limit=0)[0] > 0


@click.command()
@click.argument("name")
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object.")
def status(name: str, as_json: bool) -> None:
    """Job counts by state; done of total with how many failed, run and wait, and the time left at
    the last 10 minutes' rate; running jobs with their progress, failures with their reasons.

    \b
    Example:
      prefeval status thesis-sample
    """
    from service.participation import mark_abandoned  # lazy: `prefeval --help` stays fast
    from service.read.queries import study_status  # lazy: as above

    db = _database()
    mark_abandoned(db, study=name)  # the study app's expired sessions, flagged as the workers' sweep does
    info = study_status(db, study=name, workers_log=not _settings().embedded)
    if as_json:
        click.echo(json.dumps(info))
        return
    click.echo(f"study {info['study']}: " + ", ".join(f"{k} {v}" for k, v in info["jobs"].items()))
    pace = ""
    if info["eta_seconds"]:
        pace = f"; about {duration_text(info['eta_seconds'])} left at {info['jobs_per_minute']:g} jobs a minute"
    elif info["done"] < info["total"]:
        pace = "; no job finished in the last 10 minutes, so no time left to give"
    click.echo(
        f"  {info['done']} of {info['total']} done ({info['failed']} failed), {info['running']} running, "
        f"{info['queued']} queued{pace}"
    )
    for job in info["running_jobs"]:
        click.echo(
            f"  running  job {job['job']} {job['participant']}: {job['progress']:.0%} "
            f"(attempt {job['attempts']}, {job['worker']}, lease until {job['lease_expires_at']})"
        )
    for job in info["failed_jobs"]:
        click.echo(f"  failed   job {job['job']} {job['participant']}: {job['error']}")
    if info["being_logged"]:
        click.echo(
            f"  {info['being_logged']} evaluation(s) of the last 2 minutes not yet in MLflow: their workers log them"
        )
    if left := info["not_in_mlflow"] - info["being_logged"]:
        click.echo(f"  {left} evaluation(s) not yet in MLflow after 2 minutes; 'prefeval sync' logs them")
    if sessions := info.get("sessions"):
        click.echo("  app sessions: " + ", ".join(f"{k.replace('_', ' ')} {v}" for k, v in sessions.items()))


@click.command()
@click.argument("name")
@click.argument("participant")
@click.option("--n", "n", default=5, show_default=True, type=click.IntRange(min=1), help="Pairs to propose.")
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object (each pair in the set's trajectory form).")
def suggest(name: str, participant: str, n: int, as_json: bool) -> None:
    """The next N pairs to ask PARTICIPANT of study NAME to compare, best first.

    Ranked by the disagreement of the ensemble of the participant's current evaluation (the ties
    of R first when the study says query_ties_first), never a pair already answered. Without an
    evaluation (a new participant) the candidates come in a seeded order. At most
    PREFEVAL_MAX_SUGGESTIONS.

    \b
    Example:
      prefeval suggest pairs P01 --n 3
    """
    from service.suggestions import participant_suggestions  # lazy: `prefeval --help` stays fast

    settings = _settings()
    document = participant_suggestions(
        _database(), settings=settings, study=name, participant=participant, n=n
    )
    if as_json:
        click.echo(json.dumps(document))
        return
    basis = (
        f"the {document['ensemble']}-member ensemble of job {document['evaluation_job']} ({document['learner']})"
        if document["ensemble"] else "a cold start (no ensemble yet: a seeded order)"
    )
    click.echo(f"participant {participant}: {document['answered']} comparison(s) answered; ranked by {basis}")
    if not document["suggestions"]:
        click.echo("no pair left to suggest")
        return
    rows = [
        {
            "rank": rank, "tie": "yes" if pair["tie"] else "no", "disagreement": number(pair["disagreement"]),
            "a": _steps(pair["a"]), "b": _steps(pair["b"]),
            "true_returns": " / ".join(number(v) for v in pair["true_returns"]),
        }
        for rank, pair in enumerate(document["suggestions"], start=1)
    ]
    print_table(rows, ["rank", "tie", "disagreement", "a", "b", "true_returns"])


def _steps(trajectory: dict) -> str:
    """A suggested trajectory on one line: its actions (and states where the world needs them)."""
    text = " ".join(str(a) for a in trajectory["actions"])
    return f"{text} (states {' '.join(str(s) for s in trajectory['states'])})" if "states" in trajectory else text


# --- moving a study: export and import ---------------------------------------------------------


@click.command("export")
@click.argument("name")
@click.option("--out", "out", required=True, type=click.Path(file_okay=False),
              help="A new (or empty) folder to write the study's files into.")
def export(name: str, out: str) -> None:
    """Write study NAME, everything it holds, as JSON files with a manifest, to import elsewhere.

    The study file and environment, every participant, batch, demonstration set, job and
    evaluation, exclusions and the study's audit log; not its tokens, nor its MLflow runs.

    \b
    Example:
      prefeval export thesis-sample --out thesis-sample-export
    """
    from service.portable import export_study  # lazy: `prefeval --help` stays fast

    manifest = export_study(_database(), study=name, out=Path(out))
    click.echo(f"study {name} exported to {out}: {_counts_text(manifest['counts'])}")


@click.command("import")
@click.argument("folder", type=click.Path(exists=True, file_okay=False))
@click.option("--as", "new_name", metavar="NEW_NAME", help="Import under this name instead of the exported one.")
def import_(folder: str, new_name: str | None) -> None:
    """Store the study that 'prefeval export' wrote to FOLDER, with the same results.

    Every file is checked against the manifest and every record validated first; then one
    transaction: nothing is stored unless all of it is. Nothing is learned again; the
    evaluations reach MLflow with 'prefeval sync' (or the next worker's sweep).

    \b
    Example:
      prefeval import thesis-sample-export
      prefeval import thesis-sample-export --as thesis-sample-copy
    """
    from service.portable import import_study  # lazy: `prefeval --help` stays fast

    imported = import_study(_database(), folder=Path(folder), name=new_name)
    click.echo(f"study {imported['study']} imported from {folder}: {_counts_text(imported['counts'])}")
    if imported["new_batch_ids"]:
        click.echo("its batches have new ids: theirs are taken in this database (by the exported study, or an "
                   "earlier import of it)")
    click.echo("its evaluations are not in MLflow yet: 'prefeval sync' logs them")


def _counts_text(counts: dict[str, int]) -> str:
    return (f"{counts['participants']} participant(s), {counts['batches']} batch(es), {counts['sets']} set(s), "
            f"{counts['jobs']} job(s), {counts['evaluations']} evaluation(s), {counts['audit']} audit entr(ies)")


# --- workers, requeue, sync ----------------------------------------------------------------


@click.command()
@click.option("--concurrency", "-c", type=click.IntRange(min=1), default=1, show_default=True, help="Pool processes.")
@click.option("--loglevel", default="INFO", show_default=True, help="Celery log level.")
def worker(concurrency: int, loglevel: str) -> None:
    """Run a Celery worker on the configured broker (needs PREFEVAL_BROKER_URL).

    \b
    Example:
      PREFEVAL_BROKER_URL=redis://localhost:6379/0 prefeval worker --concurrency 2
    """
    from workers.worker import run_worker  # lazy: `prefeval --help` stays fast

    run_worker(concurrency=concurrency, loglevel=loglevel)  # the worker builds its own context


@click.command()
def requeue() -> None:
    """Publish again the jobs whose lease ran out or whose message was lost.

    Workers do this every PREFEVAL_SWEEP_SECONDS; in the embedded mode this runs them here.

    \b
    Example:
      prefeval requeue
    """
    from service.dispatch import requeue_lost  # lazy: `prefeval --help` stays fast

    _database()  # refuse a database that is not at head
    count = requeue_lost(_context())
    click.echo(f"{count} job(s) published again" if count else "nothing to publish again")


@click.command()
def sync() -> None:
    """Log to MLflow the evaluations that are in SQL but not yet in MLflow.

    \b
    Example:
      MLFLOW_TRACKING_URI=http://localhost:5000 prefeval sync
    """
    from service.stewardship import finish_pending  # lazy: `prefeval --help` stays fast
    from service.sync import sync_evaluations  # lazy: `prefeval --help` stays fast

    settings = _settings()
    report = sync_evaluations(_database(), settings=settings)
    click.echo(f"{report.logged} evaluation(s) logged to MLflow, {report.pending} still pending")
    if report.error:
        raise ServiceError(f"MLflow: {report.error}")
    finished = finish_pending(_context())  # withdrawals and deletions whose MLflow side was cut short
    if finished:
        click.echo(f"{finished} withdrawal(s) or deletion(s) finished in MLflow")


# --- demo ------------------------------------------------------------------------------------


@click.command()
def demo() -> None:
    """Run the thesis sample study here: create it, submit its participants, print the results,
    then write the study report into report/ (report.html, figures, CSV, Parquet).

    Uses the settings in force; with none set, everything stays in this directory
    (prefeval.db, mlflow.db, mlruns/) and the jobs run in-process.

    \b
    Example:
      mkdir try && cd try && prefeval demo
    """
    from service.store.db import upgrade  # lazy: `prefeval --help` stays fast
    from service.studies import create_study, load_study_file, resource_limits
    from service.submission import submit_and_publish

    settings = _settings()
    upgrade(settings)
    db = _database()
    definition = load_study_file(EXAMPLES / "thesis" / "study.yaml", limits=resource_limits(settings))
    created_study, created = create_study(db, definition)
    _echo_study_created(created_study.name, created)
    participants = EXAMPLES / "thesis" / "participants.jsonl"
    from prefeval.demonstrations import read_demonstration_file  # lazy: `prefeval --help` stays fast

    submitted = submit_and_publish(
        _context(),
        study=created_study.name,
        raw_sets=read_demonstration_file(participants),
        source=str(participants),
        on_stored=lambda batch: _echo_batch(batch),
    )
    if submitted.warning:
        click.echo(f"warning: {submitted.warning}", err=True)
        return
    if not settings.embedded:
        _wait(db, submitted.job_ids)
    click.echo("")
    _print_results(_results(db, created_study.name, job_ids=submitted.job_ids), "table")
    click.echo("")
    _echo_where_to_look(settings, db, created_study.name)
    click.echo("")
    # The study as a whole, last: the figures and tables of every participant, by condition.
    _write_report(db, created_study.name, out=Path.cwd() / DEMO_REPORT, by=("condition",), seed=0)


def _experiment_of(db, study: str) -> str | None:
    from service.studies import get_study  # lazy: `prefeval --help` stays fast

    with db.reading() as session:
        return get_study(session, study).mlflow_experiment_id


MLFLOW_UI_START_SECONDS = 240
"""How long ``prefeval ui`` waits for the MLflow UI to answer (35 s with one worker on 2 cores)."""


def _study_page(*, experiment_id: str | None, base: str) -> str:
    """The study's runs table (the classic view, on the saved view of α, β and the verdict), or
    the experiments' list where nothing is logged yet."""
    from service.tracking import WORKFLOW_TYPE, runs_table_url  # lazy: `prefeval --help` stays fast

    if experiment_id is None:
        return f"{base.rstrip('/')}/#/experiments?workflowType={WORKFLOW_TYPE}"
    return runs_table_url(experiment_id=experiment_id, base=base)


def _is_server(tracking_uri: str) -> bool:
    """A tracking server (opened as it is), not a local store (served by ``prefeval ui``)."""
    return tracking_uri.startswith(("http://", "https://"))


def _show_page(page: str, *, browser: bool) -> None:
    click.echo(page)
    if browser:
        import webbrowser  # lazy: `prefeval --help` stays fast

        webbrowser.open(page)


def _echo_where_to_look(settings, db, name: str, *, err: bool = False) -> None:
    """One line: where the study's runs are in the MLflow UI (on stderr with ``err``: beside JSON)."""
    if _is_server(settings.tracking_uri):  # its UI's address, as the report links it: no password printed
        click.echo(f"MLflow: {_study_page(experiment_id=_experiment_of(db, name), base=settings.mlflow_ui)}", err=err)
    else:
        click.echo(f"MLflow: 'prefeval ui {name}' opens the study's runs", err=err)


@click.command()
@click.argument("name", required=False)
@click.option("--port", default=0, type=click.IntRange(0, 65535), help="Port of the MLflow UI  [default: a free one]")
@click.option("--host", default="127.0.0.1", show_default=True, help="Address to listen on.")
@click.option("--no-browser", is_flag=True, help="Print the address; open no browser.")
def ui(name: str | None, port: int, host: str, no_browser: bool) -> None:
    """The MLflow UI on this project's store, opened on a study's runs.

    A local store (the default sqlite:///mlflow.db): starts ``mlflow ui`` with one worker (MLflow's
    default of 16 took about 4 GiB and 90 s to answer on 2 cores) on a free port, serving the
    artifacts in mlruns/ beside the store, and stops it on Ctrl-C. A tracking server: opens it.

    \b
    Example:
      prefeval ui thesis-sample
    """
    import socket  # lazy: `prefeval --help` stays fast
    import subprocess
    import urllib.request

    from service.tracking import LOCAL_ARTIFACTS, local_artifact_root

    settings = _settings()
    experiment_id = _experiment_of(_database(), name) if name else None
    uri = settings.tracking_uri
    if _is_server(uri):
        _show_page(_study_page(experiment_id=experiment_id, base=settings.mlflow_ui), browser=not no_browser)
        return
    root = local_artifact_root(uri)
    folder = root.parent if root is not None else Path.cwd()
    if port == 0:
        with socket.socket() as probe:  # a free port now; MLflow binds it a moment later
            probe.bind((host, 0))
            port = probe.getsockname()[1]
    mlflow = shutil.which("mlflow") or str(Path(sys.executable).with_name("mlflow"))
    command = [mlflow, "ui", "--backend-store-uri", uri, "--artifacts-destination", LOCAL_ARTIFACTS,
               "--host", host, "--port", str(port), "--workers", "1"]
    click.echo(f"starting the MLflow UI on {uri} (a minute or so on a small machine)", err=True)
    server = subprocess.Popen(command, cwd=folder)
    base = f"http://{host}:{port}"
    try:
        deadline = time.monotonic() + MLFLOW_UI_START_SECONDS
        while True:
            try:
                with urllib.request.urlopen(f"{base}/health", timeout=5):
                    break
            except OSError:
                if server.poll() is not None:
                    raise TrackingUnavailable(
                        f"the MLflow UI exited ({server.returncode})", hint="see its output above"
                    ) from None
                if time.monotonic() > deadline:
                    waited = f"the MLflow UI did not answer within {MLFLOW_UI_START_SECONDS} s"
                    raise TrackingUnavailable(waited) from None
                time.sleep(0.25)
        _show_page(_study_page(experiment_id=experiment_id, base=base), browser=not no_browser)
        server.wait()
    except KeyboardInterrupt:
        pass
    finally:
        if server.poll() is None:
            server.terminate()
            server.wait(15)


# --- the HTTP API and its tokens --------------------------------------------------------------

SERVE_LOOP = "asyncio" if sys.platform == "win32" else "uvloop"
SERVE_HTTP = "httptools"
"""The event loop and HTTP parser of ``prefeval serve``: libuv's loop and the C parser (both
dependencies; uvloop has no Windows build). A submit's server CPU with them against asyncio and
h11: docs/benchmarks.md ("One submit's cost")."""


@click.command()
@click.option("--host", default="127.0.0.1", show_default=True, help="Address to listen on.")
@click.option("--port", default=8000, show_default=True, type=click.IntRange(1, 65535), help="Port to listen on.")
@click.option("--workers", "processes", default=1, show_default=True, type=click.IntRange(min=1), help="API processes.")
def serve(host: str, port: int, processes: int) -> None:
    """Serve the HTTP API (OpenAPI document at /openapi.json, docs at /docs).

    \b
    Example:
      PREFEVAL_ADMIN_TOKEN=$(openssl rand -hex 32) prefeval serve --host 0.0.0.0 --port 8000
    """
    import uvicorn  # lazy: `prefeval --help` stays fast

    settings = _settings()
    _database()  # refuse to start on a database that is not at head
    if not settings.admin_token:
        click.echo("note: PREFEVAL_ADMIN_TOKEN is unset, so no one can create studies or tokens over HTTP", err=True)
    uvicorn.run(
        "cli.pipeline:api_app", factory=True, host=host, port=port, workers=processes, log_level="info",
        loop=SERVE_LOOP, http=SERVE_HTTP,
    )


def api_app():
    """``prefeval serve``'s factory in each API process: service.api makes the app; importing
    workers.tasks registers the task the embedded mode runs in the API process."""
    from service.api import app_from_env  # lazy: `prefeval --help` stays fast

    return app_from_env()


@click.command()
def openapi() -> None:
    """Print the API's OpenAPI document (the one kept in docs/openapi.json).

    \b
    Example:
      prefeval openapi > openapi.json
    """
    from service.api import create_app  # lazy: `prefeval --help` stays fast

    click.echo(json.dumps(create_app(_settings()).openapi(), indent=2, sort_keys=True))


@click.group()
def token() -> None:
    """API tokens of a study: submit (the study's app) and read (analysis).

    \b
    Example:
      prefeval token create thesis-sample --scope submit --label "web app"
      prefeval token list thesis-sample
      prefeval token revoke 3
    """


@token.command("create")
@click.argument("name")
@click.option("--scope", type=click.Choice(["submit", "read"]), required=True, help="What the token may do.")
@click.option("--label", help="What the token is for.")
def token_create(name: str, scope: str, label: str | None) -> None:
    """Create a token for study NAME; it is printed once and stored only as a hash.

    \b
    Example:
      prefeval token create thesis-sample --scope read
    """
    from service.tokens import create_token  # lazy: `prefeval --help` stays fast

    secret, info = create_token(_database(), study=name, scope=scope, label=label)
    click.echo(secret)
    click.echo(f"token {info['id']} ({scope}) for study {name}; it is not shown again", err=True)


@token.command("list")
@click.argument("name")
def token_list(name: str) -> None:
    """List study NAME's tokens (their prefixes; the tokens themselves are not kept).

    \b
    Example:
      prefeval token list thesis-sample
    """
    from service.tokens import list_tokens  # lazy: `prefeval --help` stays fast

    rows = list_tokens(_database(), study=name)
    if not rows:
        click.echo(f"study {name} has no tokens")
        return
    for row in rows:
        row["label"], row["revoked_at"] = row["label"] or "-", row["revoked_at"] or "-"
    print_table(rows, ["id", "scope", "prefix", "label", "created_at", "revoked_at"])


@token.command("revoke")
@click.argument("token_id", type=int)
def token_revoke(token_id: int) -> None:
    """Revoke token TOKEN_ID: requests with it are refused from now on.

    \b
    Example:
      prefeval token revoke 3
    """
    from service.tokens import revoke_token  # lazy: `prefeval --help` stays fast

    info = revoke_token(_database(), token_id=token_id)
    click.echo(f"token {token_id} ({info['scope']}) of study {info['study']} revoked at {info['revoked_at']}")


@click.command()
@click.argument("name")
@click.option("--n", "count", type=click.IntRange(1, 100_000), required=True, help="How many links.")
@click.option("--out", "out", type=click.Path(dir_okay=False, path_type=Path), required=True, help="The CSV to write.")
@BASE_URL
def invite(name: str, count: int, out: Path, base_url: str) -> None:
    """Write single-use invitation links for an invited study's app (a CSV: label, link).

    Each link opens one participant's session once; only a hash of each is stored, so the CSV
    is the one copy: keep it as you would the participants' contact list.

    \b
    Example:
      prefeval invite pilot --n 200 --out links.csv
    """
    import csv  # lazy: `prefeval --help` stays fast
    from urllib.parse import quote  # lazy: as above

    from service.participation import create_invites  # lazy: as above

    if out.exists():
        raise click.UsageError(f"{out} exists: the links it holds would be lost; name another file")
    made = create_invites(_database(), study=name, n=count)
    base = f"{base_url.rstrip('/')}/participate/{quote(name, safe='')}?invite="
    with out.open("w", newline="", encoding="utf-8") as handle:
        writer = csv.writer(handle)
        writer.writerow(["label", "link"])
        writer.writerows((label, base + secret) for label, secret in made)
    click.echo(f"wrote {len(made)} invitation link(s) for {name} to {out}")


COMMANDS = (
    db, config, study, participant, submit, status, invite, results, report, suggest, export, import_, worker,
    requeue, sync, demo, serve, openapi, token, ui,
)
