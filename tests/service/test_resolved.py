"""A set is resolved once, at the submit's check, and kept on its row (service.store.resolved):
what is evaluated from the kept form is what resolving again gives, array for array."""

from __future__ import annotations

import dataclasses
import io
import logging

import numpy as np
import pytest
from sqlalchemy import select, update

import prefeval.demonstrations
from prefeval.demonstrations import parse_demonstration_sets, resolve_batch
from prefeval.environments import load_environment
from prefeval.evaluation import evaluate
from service import running
from service.context import Context
from service.jobs import submit_batch
from service.store.models import DemonstrationSetRow, EvaluationRow, Study
from service.store.resolved import (
    StoredSet,
    decode_resolved,
    encode_resolved,
    resolution_key,
    sets_of,
)
from service.studies import config_of, mdp_of, set_key_of, solution_of
from service.suggestions import participant_suggestions
from tests.samples import THESIS, THESIS_SETS

ANSWERS = {  # P01's and P02's walks as a pairwise answer, beside P03's demonstration
    **THESIS_SETS[2], "participant": "P04-both",
    "comparisons": [
        {"a": {"actions": ["Down", "Up", "Right", "Left"]}, "b": {"actions": ["Down", "Up", "Stay", "Stay"]},
         "preferred": "a"},
        {"a": {"cells": [[1, 1], [2, 1], [1, 1], [1, 2], [1, 1]]}, "b": {"actions": ["Right", "Left", "Down", "Up"]},
         "preferred": "equal"},
    ],
}


def same(found, expected, where: str = "") -> None:
    """Equal value for value: arrays in dtype and every element (NaN equal to NaN), dataclasses
    field by field."""
    if isinstance(expected, np.ndarray):
        assert isinstance(found, np.ndarray) and found.dtype == expected.dtype, where
        assert np.array_equal(found, expected, equal_nan=expected.dtype.kind == "f"), where
    elif dataclasses.is_dataclass(expected):
        for f in dataclasses.fields(expected):
            same(getattr(found, f.name), getattr(expected, f.name), f"{where}.{f.name}")
    elif isinstance(expected, (list, tuple)):
        assert len(found) == len(expected), where
        for i, (a, b) in enumerate(zip(found, expected)):
            same(a, b, f"{where}[{i}]")
    elif isinstance(expected, float) and np.isnan(expected):
        assert np.isnan(found), where
    else:
        assert found == expected, where


def thesis_world(db, name: str):
    with db.reading() as session:
        row = session.scalar(select(Study).where(Study.name == name))
        return mdp_of(row.environment), solution_of(row.solution), config_of(row), set_key_of(row), row.environment


def counting(monkeypatch) -> list[str]:
    """The participants ``resolve_demonstrations`` is called for from now on (resolve_batch too)."""
    real, calls = prefeval.demonstrations.resolve_demonstrations, []

    def resolve(*, raw, **kwargs):
        calls.append(raw.participant)
        return real(raw=raw, **kwargs)

    monkeypatch.setattr(prefeval.demonstrations, "resolve_demonstrations", resolve)
    monkeypatch.setattr("service.store.resolved.resolve_demonstrations", resolve)
    return calls


def test_an_evaluation_from_the_stored_form_equals_one_resolved_again(study, monkeypatch):
    settings, db, name = study
    raw = parse_demonstration_sets([*THESIS_SETS, ANSWERS])
    submitted = submit_batch(db, study=name, raw_sets=raw)
    mdp, solution, config, key, environment = thesis_world(db, name)
    assert key == resolution_key(environment_hash=environment.spec_hash, pad_with_stay=False)
    with db.reading() as session:
        rows = session.scalars(select(DemonstrationSetRow).order_by(DemonstrationSetRow.id)).all()
    assert [r.resolved_for for r in rows] == [key] * len(raw) and all(r.resolved for r in rows)

    calls = counting(monkeypatch)
    result = running.evaluate_jobs(Context(settings=settings, database=db), submitted.job_ids)
    assert result["succeeded"] == len(raw) and calls == []  # the worker read every set from its row
    kept, fresh = sets_of([StoredSet.of_row(r) for r in rows], mdp=mdp, key=key, pad_with_stay=False)
    assert (fresh, calls) == ([], [])
    again = resolve_batch(mdp=mdp, raw_sets=raw, pad_with_stay=False)
    same(kept, again)  # the sets: participant, metadata, each trajectory's states and actions (int64)
    assert kept[3].comparisons[1].preferred == "equal"
    from_kept = evaluate(mdp=mdp, demonstrations=kept, config=config, solution=solution, spec=environment.spec)
    from_again = evaluate(mdp=mdp, demonstrations=again, config=config, solution=solution, spec=environment.spec)
    same(from_kept, from_again)  # every figure, R̂, π̂ and the training curve
    with db.reading() as session:  # and what the worker stored is that evaluation
        stored = {r.job_id: r for r in session.scalars(select(EvaluationRow))}
    for job_id, expected in zip(submitted.job_ids, from_again, strict=True):
        row = stored[job_id]
        same(row.learned_reward, expected.learned_reward, "learned_reward")
        same(row.learned_policy, expected.learned_policy, "learned_policy")
        assert (row.alpha, row.training_curve["loss"]) == (expected.alpha, expected.training_curve.loss)
    # The next pairs to ask: the answers read from the rows too.
    calls.clear()
    asked = participant_suggestions(db, settings=settings, study=name, participant="P04-both", n=2)
    assert asked["answered"] == 2 and calls == []


def test_a_set_stored_before_0007_is_resolved_once_by_the_worker_and_kept(study, monkeypatch):
    """No backfill: a row without a form (or with another key's) is resolved where it is read;
    the worker keeps what it resolved, and a submit of the same set again stores its own."""
    settings, db, name = study
    raw = parse_demonstration_sets(THESIS_SETS)
    submitted = submit_batch(db, study=name, raw_sets=raw)
    mdp, _, _, key, _ = thesis_world(db, name)
    with db.transaction() as session:  # P01 as 0006 stored it, P02 kept for another world
        session.execute(update(DemonstrationSetRow).where(DemonstrationSetRow.id == 1).values(
            resolved=None, resolved_for=None))
        session.execute(update(DemonstrationSetRow).where(DemonstrationSetRow.id == 2).values(resolved_for="0" * 64))
    calls = counting(monkeypatch)
    result = running.evaluate_jobs(Context(settings=settings, database=db), submitted.job_ids)
    assert result["succeeded"] == 3 and calls == ["P01-adaptable", "P02-unadaptable"]
    with db.reading() as session:
        rows = session.scalars(select(DemonstrationSetRow).order_by(DemonstrationSetRow.id)).all()
    assert [r.resolved_for for r in rows] == [key] * 3
    same(sets_of([StoredSet.of_row(r) for r in rows], mdp=mdp, key=key, pad_with_stay=False)[0],
         resolve_batch(mdp=mdp, raw_sets=raw))

    with db.transaction() as session:
        session.execute(update(DemonstrationSetRow).values(resolved=None, resolved_for=None))
    calls.clear()
    assert submit_batch(db, study=name, raw_sets=raw).new_job_ids == []  # the same sets again
    assert sorted(calls) == sorted(s.participant for s in raw)  # the submit's check, once each
    with db.reading() as session:
        assert session.scalars(select(DemonstrationSetRow.resolved_for)).all() == [key] * 3


def test_the_form_round_trips_padding_comparisons_and_many_trajectories():
    mdp = load_environment(THESIS / "environment.yaml")
    short = {"participant": "short", "trajectories": [{"actions": ["Down", "Up"]}, {"actions": ["Right"]}]}
    raw = parse_demonstration_sets([*THESIS_SETS, ANSWERS, short])
    for resolved, source in zip(resolve_batch(mdp=mdp, raw_sets=raw, pad_with_stay=True), raw):
        data = encode_resolved(resolved)
        back = decode_resolved(data, raw=source, n_states=mdp.n_states, n_actions=mdp.n_actions)
        same(back, resolved)
        assert len(data) < 100  # tens of bytes for the thesis sets
    assert [len(t) for t in back.trajectories] == [4, 4]  # padded with Stay to the horizon


def test_a_form_is_used_only_for_its_world_and_padding(caplog):
    mdp = load_environment(THESIS / "environment.yaml")
    (raw,) = parse_demonstration_sets([THESIS_SETS[0]])
    (resolved,) = resolve_batch(mdp=mdp, raw_sets=[raw])
    key = resolution_key(environment_hash="a" * 64, pad_with_stay=False)
    assert key != resolution_key(environment_hash="b" * 64, pad_with_stay=False)
    assert key != resolution_key(environment_hash="a" * 64, pad_with_stay=True)
    # A form of another world, bytes that are not a form, and an .npz with a pickled array: none used.
    wrong = dataclasses.replace(resolved, trajectories=(dataclasses.replace(
        resolved.trajectories[0], states=resolved.trajectories[0].states + mdp.n_states),))
    pickled = io.BytesIO()
    np.savez(pickled, counts=np.array([1, 0], dtype=object), lengths=np.array([4]), states=np.zeros(5, int),
             actions=np.zeros(4, int))
    for data in (encode_resolved(wrong), b"not an npz", pickled.getvalue()):
        with pytest.raises(ValueError):
            decode_resolved(data, raw=raw, n_states=mdp.n_states, n_actions=mdp.n_actions)
        with caplog.at_level(logging.WARNING, logger="prefeval.store"):
            sets, fresh = sets_of([StoredSet(raw.to_json(), data, key)], mdp=mdp, key=key, pad_with_stay=False)
        assert fresh == [0] and "resolving it again" in caplog.text
        same(sets, [resolved])
    good = StoredSet(raw.to_json(), encode_resolved(resolved), key)
    assert sets_of([good], mdp=mdp, key=key, pad_with_stay=False)[1] == []
    other = resolution_key(environment_hash="b" * 64, pad_with_stay=False)
    assert sets_of([good], mdp=mdp, key=other, pad_with_stay=False)[1] == [0]  # another world: resolved
