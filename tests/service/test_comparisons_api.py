"""Comparisons through the service: validation and limits at the API, dedup in SQL, migration 0005."""

from __future__ import annotations

import json

import pytest
from alembic import command
from sqlalchemy import create_engine, select, text

from prefeval.demonstrations import DemonstrationError, parse_demonstration_sets, resolve_batch
from prefeval.evaluation import evaluate
from service.inputs import check_demonstration_sets
from service.jobs import claim_jobs, finish_jobs, submit_batch
from service.store.db import Database, alembic_config, schema_differences, upgrade
from service.store.models import DemonstrationSetRow, EvaluationRow
from service.studies import config_of, create_study, load_study_file, mdp_of, solution_of
from tests.samples import ADMIN, THESIS, THESIS_SETS, bearer, make_settings, row_counts, study_document

OPTIMAL = {"actions": ["Up", "Down", "Right", "Left"]}  # E[R] 150
ADAPTABLE = {"actions": ["Down", "Up", "Right", "Left"]}  # 135
STAYING = {"actions": ["Down", "Up", "Stay", "Stay"]}  # 8
COMPARING = {
    "participant": "C1",
    "metadata": {"condition": "comparisons"},
    "comparisons": [
        {"a": OPTIMAL, "b": STAYING, "preferred": "a"},
        {"a": STAYING, "b": ADAPTABLE, "preferred": "b"},
        {"a": OPTIMAL, "b": OPTIMAL, "preferred": "equal"},
    ],
}


API_SETTINGS = {"PREFEVAL_MAX_TRAJECTORY_LENGTH": 50, "PREFEVAL_MAX_COMPARISONS_PER_SET": 4}


@pytest.fixture
def submit(api):
    """The submit token's headers on the thesis world's study, learning from comparisons."""
    study = study_document(learner="comparisons", comparisons={"ensemble": 2, "iterations": 20})
    assert api.post("/studies", json=study, headers=bearer(ADMIN)).status_code == 201
    made = api.post("/studies/thesis-sample/tokens", json={"scope": "submit"}, headers=bearer(ADMIN))
    return bearer(made.json()["token"])


def fresh(document: dict) -> dict:
    """A copy sharing no object with ``document`` (deepcopy keeps the sides that alias one dict)."""
    return json.loads(json.dumps(document))


def with_comparison(index: int, side: str, trajectory: dict) -> dict:
    changed = fresh(COMPARING)
    changed["comparisons"][index - 1][side] = trajectory
    return changed


def test_a_bad_comparison_is_refused_whole_naming_participant_comparison_side_and_step(api, submit):
    before = row_counts(api.db)
    bad = with_comparison(2, "b", {"actions": ["Down", "Up", "Fly", "Stay"]})
    good = dict(COMPARING, participant="C0")
    response = api.post("/studies/thesis-sample/batches", json=[good, bad], headers=submit)
    assert response.status_code == 422
    assert response.json()["problems"] == [
        {
            "reason": "unknown action 'Fly' (actions are Up, Down, Left, Right, Stay)",
            "participant": "C1",
            "trajectory": None,
            "step": 3,
            "source": "request item 2",
            "comparison": 2,
            "side": "b",
        }
    ]
    assert "participant C1, comparison 2, side b, step 3: unknown action 'Fly'" in response.json()["detail"]
    assert row_counts(api.db) == before  # the good set of the batch was not stored either


@pytest.mark.parametrize(
    ("change", "where", "reason"),
    [
        (lambda s: s["comparisons"][0].update(preferred="both"), (1, None), "'preferred' must be one of a, b, equal"),
        (lambda s: s["comparisons"][2].pop("b"), (3, "b"), "'b' (a trajectory) is missing"),
        (lambda s: s["comparisons"][1]["a"].update(cells=[[1, 1]]), (2, "a"), None),
        (lambda s: s["comparisons"][1]["b"].update(cells=[[1, "x"]]), (2, "b"), "comparisons[1].b.cells[0]"),
        (lambda s: s["comparisons"][0]["a"].update(actions=["Up", "x" * 201]), (1, "a"), "at most 200 characters"),
        (lambda s: s.update(comparisons={"a": OPTIMAL}), (None, None), "'comparisons' must be a list"),
        (lambda s: s.update(comparisons=[]), (None, None), "'trajectories' or 'comparisons' must be a non-empty"),
    ],
)
def test_each_refusal_names_the_comparison_and_side(api, submit, change, where, reason):
    bad = fresh(COMPARING)
    change(bad)
    response = api.post("/studies/thesis-sample/batches", json=bad, headers=submit)
    assert response.status_code == 422, response.text
    problems = response.json()["problems"]
    assert problems and all(p["participant"] == "C1" for p in problems)
    assert (problems[0]["comparison"], problems[0]["side"]) == where
    if reason:
        assert reason in problems[0]["reason"]
    assert row_counts(api.db)["demonstration_sets"] == 0


def test_a_control_character_in_a_side_names_its_step(api, submit, tmp_path):
    bad = with_comparison(1, "a", {"actions": ["Up", "Down", "Ri\x07ght", "Left"]})
    # Refused by the body's check, before any set is read: the set is the batch's item.
    response = api.post("/studies/thesis-sample/batches", json=[COMPARING, bad], headers=submit)
    (problem,) = response.json()["problems"]
    assert (problem["source"], problem["comparison"], problem["side"], problem["step"]) == ("request item 2", 1, "a", 3)
    assert problem["reason"].startswith("[1].comparisons[0].a.actions[2]: contains the control character")
    # The command line reads the file, then checks each set: the participant is named too.
    settings, _ = make_settings(tmp_path)
    with pytest.raises(DemonstrationError) as refused:
        check_demonstration_sets(parse_demonstration_sets(bad), settings=settings)
    (problem,) = refused.value.problems
    assert (problem.participant, problem.comparison, problem.side, problem.step) == ("C1", 1, "a", 3)


def test_comparison_limits_name_their_setting_and_side(api, submit):
    many = dict(COMPARING, comparisons=COMPARING["comparisons"] * 2)  # 6 > 4
    refused = api.post("/studies/thesis-sample/batches", json=many, headers=submit)
    assert refused.status_code == 422 and "6 comparisons; the limit is 4 (PREFEVAL_MAX_COMPARISONS_PER_SET)" in (
        refused.json()["detail"]
    )
    long = with_comparison(3, "a", {"actions": ["Stay"] * 51})
    (problem,) = api.post("/studies/thesis-sample/batches", json=long, headers=submit).json()["problems"]
    assert (problem["comparison"], problem["side"]) == (3, "a")
    assert problem["reason"] == "51 entries; the limit is 50 (PREFEVAL_MAX_TRAJECTORY_LENGTH)"
    past_horizon = with_comparison(1, "b", {"actions": ["Stay"] * 5})
    (problem,) = api.post("/studies/thesis-sample/batches", json=past_horizon, headers=submit).json()["problems"]
    assert (problem["comparison"], problem["side"], problem["step"]) == (1, "b", 5)
    assert problem["reason"] == "5 steps is longer than the horizon (4)"
    assert row_counts(api.db)["demonstration_sets"] == 0


def test_comparisons_take_part_in_the_dedup_hash(store):
    _settings, db = store
    create_study(db, load_study_file(THESIS / "study.yaml"))
    both = dict(COMPARING, trajectories=[ADAPTABLE])
    (first,) = parse_demonstration_sets(both)
    one = submit_batch(db, study="thesis-sample", raw_sets=[first])
    again = submit_batch(db, study="thesis-sample", raw_sets=parse_demonstration_sets(fresh(both)))
    assert (again.batch_id, again.job_ids, again.new_job_ids) == (one.batch_id, one.job_ids, [])
    # Only the answer to one comparison differs: another set, another job.
    changed = fresh(both)
    changed["comparisons"][2]["preferred"] = "a"
    other = submit_batch(db, study="thesis-sample", raw_sets=parse_demonstration_sets(changed))
    assert other.new_job_ids and other.job_ids != one.job_ids
    # The same trajectories without the comparisons: another set again.
    without = {k: v for k, v in both.items() if k != "comparisons"}
    plain = submit_batch(db, study="thesis-sample", raw_sets=parse_demonstration_sets(without))
    assert plain.new_job_ids
    with db.reading() as session:
        rows = session.scalars(select(DemonstrationSetRow).order_by(DemonstrationSetRow.id)).all()
    assert [(r.n_trajectories, r.n_comparisons) for r in rows] == [(1, 3), (1, 3), (1, 0)]
    assert rows[0].content["comparisons"] == both["comparisons"]
    assert "comparisons" not in rows[2].content  # a set without comparisons is stored (and hashed) as before


def test_migration_0005_keeps_evaluations_as_demonstrations_and_goes_back(empty_settings):
    settings = empty_settings
    upgrade(settings)
    db = Database(settings)
    study, _ = create_study(db, load_study_file(THESIS / "study.yaml"))
    demonstrations = parse_demonstration_sets(THESIS_SETS[0])
    submit_batch(db, study="thesis-sample", raw_sets=demonstrations)
    both = dict(COMPARING, trajectories=[OPTIMAL])  # the study learns from demonstrations: it needs some
    comparing = submit_batch(db, study="thesis-sample", raw_sets=parse_demonstration_sets(both))
    claim = claim_jobs(db, job_ids=[1], settings=settings)
    with db.reading() as session:
        row = session.get(type(study), study.id)
        mdp, solution, config = mdp_of(row.environment), solution_of(row.solution), config_of(row)
    sets = resolve_batch(mdp=mdp, raw_sets=[j.raw for j in claim.jobs])
    finish_jobs(db, claim=claim, evaluations=evaluate(mdp=mdp, demonstrations=sets, config=config, solution=solution))
    db.dispose()

    command.downgrade(alembic_config(settings), "0004")  # the set with comparisons goes, with its job
    engine = create_engine(settings.sqlalchemy_url)
    with engine.connect() as connection:
        assert connection.execute(text("SELECT id FROM demonstration_sets")).scalars().all() == [1]
        assert connection.execute(text("SELECT id FROM jobs")).scalars().all() == [1]
        assert connection.execute(text("SELECT count(*) FROM evaluations")).scalar() == 1
    engine.dispose()
    upgrade(settings)  # up again: what 0004 stored reads as demonstrations
    assert schema_differences(settings) == []
    db = Database(settings)
    with db.reading() as session:
        (evaluation,) = session.scalars(select(EvaluationRow)).all()
        (stored,) = session.scalars(select(DemonstrationSetRow)).all()
    db.dispose()
    assert (evaluation.learner, evaluation.comparison_accuracy, evaluation.member_rewards) == (
        "demonstrations", None, None,
    )
    assert stored.n_comparisons == 0
    assert comparing.job_ids == [2]


def comparison_study(**comparisons) -> dict:
    return study_document(
        "pairs", learner="comparisons", comparisons={"ensemble": 3, "iterations": 150, **comparisons}
    )


def test_suggestions_through_the_api_cold_then_from_the_ensemble(api):
    created = api.post("/studies", json=comparison_study(query_ties_first=True), headers=bearer(ADMIN))
    assert created.status_code == 201, created.text
    assert created.json()["config"]["learner"] == "comparisons"
    tokens = {
        scope: bearer(api.post("/studies/pairs/tokens", json={"scope": scope}, headers=bearer(ADMIN)).json()["token"])
        for scope in ("submit", "read")
    }
    route = "/studies/pairs/participants/{}/suggestions"

    cold = api.get(route.format("newcomer"), headers=tokens["submit"])
    assert cold.status_code == 200, cold.text
    cold = cold.json()
    assert (cold["evaluation_job"], cold["learner"], cold["ensemble"], cold["answered"]) == (None, None, 0, 0)
    assert len(cold["suggestions"]) == 5 and all(p["disagreement"] == 0 for p in cold["suggestions"])
    ties = [p["tie"] for p in cold["suggestions"]]
    assert ties[0] and ties == sorted(ties, reverse=True)  # the thesis world ties: those first
    assert all(p["true_returns"][0] == pytest.approx(p["true_returns"][1]) for p in cold["suggestions"] if p["tie"])
    assert api.get(route.format("newcomer"), headers=tokens["read"]).json() == cold  # seeded: the same again

    posted = api.post("/studies/pairs/batches", json=dict(COMPARING), headers=tokens["submit"])
    assert posted.status_code == 202, posted.text
    (job,) = posted.json()["job_ids"]
    evaluation = api.get(f"/jobs/{job}", headers=tokens["submit"]).json()["evaluation"]
    assert evaluation["learner"] == "comparisons"
    assert evaluation["comparison_accuracy"] == 1.0  # two strict answers, both ordered as R̂ orders them
    assert 0.0 <= evaluation["ensemble_disagreement"] < 0.25

    warm = api.get(route.format("C1"), params={"n": 8}, headers=tokens["read"]).json()
    assert (warm["evaluation_job"], warm["learner"], warm["ensemble"], warm["answered"]) == (job, "comparisons", 3, 3)
    assert len(warm["suggestions"]) == 8
    answered = {frozenset((json.dumps(c["a"]), json.dumps(c["b"]))) for c in COMPARING["comparisons"]}
    assert all(frozenset((json.dumps(p["a"]), json.dumps(p["b"]))) not in answered for p in warm["suggestions"])
    ranked = [p["disagreement"] for p in warm["suggestions"] if p["tie"] == warm["suggestions"][0]["tie"]]
    assert ranked == sorted(ranked, reverse=True) and max(ranked) > 0

    too_many = api.get(route.format("C1"), params={"n": 51}, headers=tokens["read"])
    assert too_many.status_code == 422 and "PREFEVAL_MAX_SUGGESTIONS" in too_many.json()["detail"]
    assert api.get(route.format("C1"), params={"n": 0}, headers=tokens["read"]).status_code == 422
    assert api.get(route.format("C1")).status_code == 401
    assert api.get("/studies/nope/participants/C1/suggestions", headers=bearer(ADMIN)).status_code == 404
    assert api.post("/studies", json=study_document("other"), headers=bearer(ADMIN)).status_code == 201
    other = api.post("/studies/other/tokens", json={"scope": "read"}, headers=bearer(ADMIN)).json()["token"]
    assert api.get(route.format("C1"), headers=bearer(other)).status_code == 403
    assert api.get(route.format("C%071"), headers=tokens["read"]).status_code == 422  # a control character


def test_a_set_without_what_the_learner_needs_is_refused_whole(api):
    assert api.post("/studies", json=comparison_study(), headers=bearer(ADMIN)).status_code == 201
    assert api.post("/studies", json=study_document(), headers=bearer(ADMIN)).status_code == 201
    before = row_counts(api.db)
    bad = with_comparison(1, "a", {"actions": ["Up", "Hop"]})
    refused = api.post("/studies/pairs/batches", json=[COMPARING, THESIS_SETS[0], dict(bad, participant="C2")],
                       headers=bearer(ADMIN))
    assert refused.status_code == 422
    problems = [(p["participant"], p["comparison"], p["reason"]) for p in refused.json()["problems"]]
    assert problems == [  # every problem of the batch: what the learner needs, then what the world refuses
        ("P01-adaptable", None, "learner comparisons needs comparisons; this set has none (give it "
                                "'comparisons', or set 'learner: demonstrations' in the study file)"),
        ("C2", 1, "unknown action 'Hop' (actions are Up, Down, Left, Right, Stay)"),
    ]
    refused = api.post("/studies/thesis-sample/batches", json=COMPARING, headers=bearer(ADMIN))
    assert refused.status_code == 422 and refused.json()["problems"][0]["reason"] == (
        "learner demonstrations needs demonstrations ('trajectories'); this set has none (give it "
        "'trajectories', or set 'learner: comparisons' in the study file)"
    )
    assert row_counts(api.db) == before
