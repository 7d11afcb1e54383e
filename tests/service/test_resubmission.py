"""Resubmission made explicit: each result row says whether its set is the participant's current
one and when it came; a set sent again says whose evaluation is current. And the preference
itself (the tie analysis) in every result row."""

from __future__ import annotations

import csv
import dataclasses
import io
from datetime import datetime

from service.jobs import claim_jobs, finish_jobs, submit_batch
from service.read.queries import resubmitted_sets, study_results
from service.studies import create_study, load_study_file
from tests.samples import STUDY_FILE, THESIS_SETS, bearer, evaluations_for, thesis_sets


def _evaluated(settings, db, study: str, raw_sets):
    """Submit ``raw_sets`` as one batch and evaluate it here; (its job ids, the evaluations)."""
    submitted = submit_batch(db, study=study, raw_sets=raw_sets)
    claim = claim_jobs(db, job_ids=submitted.job_ids, settings=settings)
    evaluations = evaluations_for(db, study, claim)
    finish_jobs(db, claim=claim, evaluations=evaluations)
    return submitted.job_ids, evaluations


def _one_participant(store):
    """Participant "again" with two evaluated sets (P02's, then P01's) and a third set queued."""
    settings, db = store
    study, _ = create_study(db, load_study_file(STUDY_FILE))
    p01, p02, p03 = (dataclasses.replace(s, participant="again") for s in thesis_sets())
    (older,), _ = _evaluated(settings, db, study.name, [p02])
    (newer,), (evaluation,) = _evaluated(settings, db, study.name, [p01])
    (queued,) = submit_batch(db, study=study.name, raw_sets=[p03]).job_ids
    return db, study.name, (older, newer, queued), evaluation


def test_each_row_says_whether_its_set_is_current_and_when_it_came(store):
    db, name, (older, newer, _), evaluation = _one_participant(store)
    every = study_results(db, study=name)
    assert [(r["job"], r["current"]) for r in every] == [(older, False), (newer, True)]
    first, second = (datetime.fromisoformat(r["submitted_at"]) for r in every)
    assert first.tzinfo is not None and first < second
    (current,) = study_results(db, study=name, current=True)
    assert current["job"] == newer and current["current"] is True
    assert current["submitted_at"] == every[1]["submitted_at"]
    # The preference itself, as the evaluation found it.
    assert current["tie_preferences"] == evaluation.tie_preferences and current["tie_preferences"]
    assert current["new_ties"] == evaluation.new_ties


def test_a_set_sent_again_says_whose_evaluation_is_current(store):
    db, name, (older, newer, queued), _ = _one_participant(store)
    at = {r["job"]: r["submitted_at"] for r in study_results(db, study=name)}
    old, latest, waiting = resubmitted_sets(db, study=name, job_ids=[older, newer, queued, older])
    assert (old["participant"], old["job"], old["current"], old["current_job"]) == ("again", older, False, newer)
    assert old["submitted_at"] == at[older] and old["current_submitted_at"] == at[newer]
    when = datetime.fromisoformat(at[newer]).strftime("%Y-%m-%d %H:%M:%S UTC")
    assert old["note"].startswith("again: this set was submitted before (")
    assert f"the current evaluation is of a later set, submitted {when} (job {newer})" in old["note"]
    assert latest["current"] and latest["current_job"] == newer
    assert f"its evaluation (job {newer}) is the current one, until a later set" in latest["note"]
    assert f"(job {queued}, queued) is evaluated" in latest["note"]
    assert not waiting["current"] and waiting["current_job"] == newer
    assert f"it has no evaluation (job {queued} is queued)" in waiting["note"]
    assert f"the current evaluation is of an earlier set, submitted {when} (job {newer})" in waiting["note"]


def test_a_participant_without_any_evaluation_is_said_to_have_none(store):
    _, db = store
    study, _ = create_study(db, load_study_file(STUDY_FILE))
    (job,) = submit_batch(db, study=study.name, raw_sets=thesis_sets()[:1]).job_ids
    (found,) = resubmitted_sets(db, study=study.name, job_ids=[job])
    assert found["current_job"] is None and found["current_submitted_at"] is None and not found["current"]
    assert found["note"].endswith("P0-P01-adaptable has no current evaluation yet")


def test_the_api_says_whose_evaluation_is_current_and_exports_the_preference(api, tokens):
    send = bearer(tokens["submit"])
    first = dict(THESIS_SETS[1], participant="again")  # unadaptable
    latest = dict(THESIS_SETS[0], participant="again")  # adaptable, with ties of R reached
    older, newer = (api.post("/studies/thesis-sample/batches", json=s, headers=send).json() for s in (first, latest))
    assert older["resubmitted"] == [] and newer["resubmitted"] == []
    again = api.post("/studies/thesis-sample/batches", json=first, headers=send)
    assert again.status_code == 202
    (known,) = again.json()["resubmitted"]
    assert known["job"] == older["job_ids"][0] and known["current_job"] == newer["job_ids"][0]
    assert known["current"] is False and "the current evaluation is of a later set" in known["note"]

    read = bearer(tokens["read"])
    rows = api.get("/studies/thesis-sample/results", headers=read).json()["results"]
    assert [(r["job"], r["current"]) for r in rows] == [(older["job_ids"][0], False), (newer["job_ids"][0], True)]
    assert rows[0]["submitted_at"] == known["submitted_at"] and rows[1]["submitted_at"] == known["current_submitted_at"]
    job = api.get(f"/jobs/{newer['job_ids'][0]}", headers=read).json()["evaluation"]
    assert rows[1]["tie_preferences"] == job["tie_preferences"] and job["tie_preferences"]
    assert rows[1]["new_ties"] == job["new_ties"]
    text = api.get("/studies/thesis-sample/results", params={"format": "csv"}, headers=read).text
    cells = list(csv.DictReader(io.StringIO(text)))
    assert [c["current"] for c in cells] == ["False", "True"]
    assert int(cells[1]["tie_preferences_count"]) == len(job["tie_preferences"])
    assert int(cells[1]["new_ties_count"]) == len(job["new_ties"])
    (report_row,) = api.get("/studies/thesis-sample/report", headers=read).json()["participants"]
    assert report_row["current"] is True and report_row["job"] == newer["job_ids"][0]
