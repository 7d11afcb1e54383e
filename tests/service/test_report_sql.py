"""The report's groups aggregated in SQL agree with the computation from every participant's row."""

from __future__ import annotations

import dataclasses

import pytest

from service.errors import UnknownMetadataKey
from service.jobs import claim_jobs, finish_jobs, submit_batch
from service.read.analysis import analyse
from service.read.queries import iter_results, results_page, study_results
from service.read.reports import study_report, study_summary
from service.studies import create_study, load_study_file
from tests.samples import STUDY_FILE, evaluations_for, thesis_sets

# Three batches; the metadata values a group is named after: text, a number and its text (one
# group, "1"), a boolean, null and missing ("(none)"), a nested value.
BATCHES = [
    [{"condition": "A", "dose": 1}, {"condition": "B", "dose": "1"}, {"condition": "A", "dose": 2.5},
     {"condition": "B", "pilot": True}, {"condition": "A", "dose": None}, {"condition": "C", "dose": {"x": 1}}],
    [{"condition": "B", "dose": 1}, {"condition": "A", "pilot": False}, {"condition": "C"}],
    [{"condition": "A", "dose": 2.5}, {"condition": "B", "dose": 1}, {"condition": "B"}],
]
MEANS = ("optimal_return_mean", "least_ideal_return_mean", "learned_return_mean", "evd_mean")


@pytest.fixture
def study_of_batches(store):
    """A study of three evaluated batches; the last resubmits two participants of the first."""
    settings, db = store
    study, _ = create_study(db, load_study_file(STUDY_FILE))
    for k, metadata in enumerate(BATCHES):
        sets = thesis_sets(prefix=f"b{k}-", copies=2)[: len(metadata)]
        if k == 2:  # the latest set of a participant is its current evaluation
            sets[:2] = [dataclasses.replace(s, participant=f"b0-{s.participant.split('-', 1)[1]}") for s in sets[:2]]
        sets = [dataclasses.replace(s, metadata=m) for s, m in zip(sets, metadata)]
        submitted = submit_batch(db, study=study.name, raw_sets=sets)
        claim = claim_jobs(db, job_ids=submitted.job_ids, settings=settings)
        finish_jobs(db, claim=claim, evaluations=evaluations_for(db, study.name, claim))
    return db, study.name


def test_the_report_in_sql_agrees_with_the_computation_from_rows(study_of_batches):
    db, name = study_of_batches
    by = ["condition", "dose", "pilot"]
    report = study_report(db, study=name, by=by, seed=3)
    rows = study_results(db, study=name, current=True)
    assert report["participants"] == rows and len(rows) == 10  # 12 sets, two of them replaced
    direct = analyse(rows=rows, by=by, seed=3)
    assert [(g["by"], g["value"]) for g in report["groups"]] == [(g["by"], g["value"]) for g in direct["groups"]]
    assert ("dose", "1") in [(g["by"], g["value"]) for g in report["groups"]]  # 1 and "1": one group
    assert len([g for g in report["groups"] if g["by"] == "batch"]) == 3
    def exact(group):
        return {k: v for k, v in group.items() if k not in MEANS}

    for sql, from_rows in zip(report["groups"], direct["groups"]):
        assert exact(sql) == exact(from_rows)
        # SQL sums in its own order: the means agree to rounding, everything else exactly.
        assert [sql[k] for k in MEANS] == pytest.approx([from_rows[k] for k in MEANS], rel=1e-12)
    assert report["comparisons"] == direct["comparisons"]
    sizes = [len([g for g in report["groups"] if g["by"] == key]) for key in by]
    assert sizes[0] == 3 and ("pilot", "(none)") in [(g["by"], g["value"]) for g in report["groups"]]
    assert len(report["comparisons"]) == sum(n * (n - 1) // 2 for n in sizes)
    assert study_report(db, study=name, by=["condition"], participants=False)["participants"] == []


def test_the_summary_counts_as_the_rows_do(study_of_batches):
    db, name = study_of_batches
    summary = study_summary(db, study=name)
    rows = study_results(db, study=name, current=True)
    (study,) = [g for g in analyse(rows=rows)["groups"] if g["by"] == "study"]
    assert summary["participants"] == study["participants"] == 10 and summary["evaluations"] == 12
    assert summary["verdicts"] == {v: study[v] for v in ("adaptable", "unadaptable", "undefined") if study[v]}
    assert summary["preference_cases"] == study["preference_cases"]
    assert summary["alpha"]["mean"] == study["alpha_mean"] and summary["alpha"]["median"] == study["alpha_median"]


def test_keyset_pages_are_the_offset_pages(study_of_batches):
    db, name = study_of_batches
    everything = study_results(db, study=name)
    by_offset = [results_page(db, study=name, limit=5, offset=k)[1] for k in (0, 5, 10)]
    total, first = results_page(db, study=name, limit=5)
    _, second = results_page(db, study=name, limit=5, after=first[-1]["job"])
    assert total == 12 and [first, second] == by_offset[:2]
    pages = list(iter_results(db, study=name, page_size=5))
    assert [len(p) for p in pages] == [5, 5, 2] and [r for p in pages for r in p] == everything
    assert list(iter_results(db, study=name, page_size=6)) == [everything[:6], everything[6:]]
    current = [r for p in iter_results(db, study=name, page_size=4, current=True, verdict="adaptable") for r in p]
    assert current == study_results(db, study=name, current=True, verdict="adaptable")


def test_a_key_no_participant_has_is_refused_naming_the_keys(study_of_batches):
    """A typo would group everyone as "(none)", or filter everyone out, and look like an answer."""
    db, name = study_of_batches
    with pytest.raises(UnknownMetadataKey) as refused:
        study_report(db, study=name, by=["condition", "conditon", 'no "such" key'])
    message = str(refused.value)
    assert "'conditon' (did you mean 'condition'?)" in message and """'no "such" key'""" in message
    assert message.endswith("the keys there are: condition, dose, pilot")
    with pytest.raises(UnknownMetadataKey, match=r"'conditon' \(did you mean 'condition'\?\); the keys there"):
        results_page(db, study=name, metadata={"conditon": "A"})
    assert results_page(db, study=name, metadata={"pilot": "true"})[0] == 1  # a key some have is fine


def test_a_study_without_participants_refuses_no_key(store):
    _settings, db = store
    study, _ = create_study(db, load_study_file(STUDY_FILE))
    assert results_page(db, study=study.name, metadata={"condition": "A"}) == (0, [])
    assert [g["by"] for g in study_report(db, study=study.name, by=["condition"])["groups"]] == ["study"]
