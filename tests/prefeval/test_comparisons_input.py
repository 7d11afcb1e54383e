"""Comparisons as input: parsing, resolving on the thesis sample, and every problem's place."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from prefeval.demonstrations import (
    DemonstrationError,
    RawDemonstrationSet,
    parse_demonstration_sets,
    read_demonstration_file,
    resolve_batch,
)
from prefeval.environments import load_environment

ROOT = Path(__file__).resolve().parents[2]
ADAPTABLE = ["Down", "Up", "Right", "Left"]
UNADAPTABLE = ["Down", "Up", "Stay", "Stay"]


@pytest.fixture(scope="module")
def thesis():
    return load_environment(ROOT / "examples" / "thesis" / "environment.yaml")


def comparison(a=ADAPTABLE, b=UNADAPTABLE, preferred="a"):
    return {"a": {"actions": list(a)}, "b": {"actions": list(b)}, "preferred": preferred}


def problems_of(mdp, *sets):
    with pytest.raises(DemonstrationError) as info:
        resolve_batch(mdp=mdp, raw_sets=parse_demonstration_sets(list(sets)))
    return info.value.problems


def test_comparisons_only_resolve_with_their_labels(thesis):
    cells = {"cells": [[1, 1], [2, 1], [1, 1], [1, 2], [1, 1]]}  # the adaptable sequence, start cell first
    raw = parse_demonstration_sets({
        "participant": "P1",
        "comparisons": [comparison(), {"a": cells, "b": {"actions": ADAPTABLE}, "preferred": "equal"}],
    })
    (resolved,) = resolve_batch(mdp=thesis, raw_sets=raw)
    assert resolved.trajectories == ()
    assert [c.preferred for c in resolved.comparisons] == ["a", "equal"]
    assert [c.label for c in resolved.comparisons] == [1.0, 0.5]
    first = resolved.comparisons[0]
    assert first.a.states.tolist() != first.b.states.tolist() and len(first.a) == len(first.b) == 4
    assert resolved.comparisons[1].a.states.tolist() == resolved.comparisons[1].b.states.tolist()


def test_both_kinds_in_one_set(thesis):
    raw = parse_demonstration_sets(
        {"participant": "P1", "trajectories": [{"actions": ADAPTABLE}], "comparisons": [comparison(preferred="b")]}
    )
    (resolved,) = resolve_batch(mdp=thesis, raw_sets=raw)
    assert len(resolved.trajectories) == 1 and len(resolved.comparisons) == 1


def test_json_round_trip_keeps_the_hash_of_sets_without_comparisons(tmp_path):
    plain = RawDemonstrationSet("P1", ({"actions": ADAPTABLE},), {"c": 1})
    assert "comparisons" not in plain.to_json()
    only = RawDemonstrationSet("P2", (), {}, comparisons=(comparison(),))
    assert "trajectories" not in only.to_json() and only.to_json()["comparisons"] == [comparison()]
    for raw in (plain, only):
        assert RawDemonstrationSet.from_json(raw.to_json()).content_hash() == raw.content_hash()
    path = tmp_path / "sets.jsonl"
    path.write_text("".join(json.dumps(r.to_json()) + "\n" for r in (plain, only)))
    assert [r.content_hash() for r in read_demonstration_file(path)] == [plain.content_hash(), only.content_hash()]
    assert only.content_hash() != RawDemonstrationSet("P2", (), {}, comparisons=(comparison("b"),)).content_hash()


@pytest.mark.parametrize(
    ("item", "expected"),
    [
        ({"participant": "P1"}, "participant P1: 'trajectories' or 'comparisons' must be a non-empty list"),
        ({"participant": "P1", "comparisons": {}}, "participant P1: 'comparisons' must be a list"),
        ({"participant": "P1", "comparisons": [3]},
         "participant P1, comparison 1: a comparison must be an object with 'a', 'b' and 'preferred'"),
        ({"participant": "P1", "comparisons": [comparison(preferred="both")]},
         "participant P1, comparison 1: 'preferred' must be one of a, b, equal, got 'both'"),
        ({"participant": "P1", "comparisons": [{"a": {"actions": ADAPTABLE}, "preferred": "a"}]},
         "participant P1, comparison 1, side b: 'b' (a trajectory) is missing"),
        ({"participant": "P1", "comparisons": [{**comparison(), "b": {"moves": []}, "why": 1}]},
         "participant P1, comparison 1: unknown key 'why'"),
    ],
)
def test_shape_problems_name_the_comparison_and_side(item, expected):
    with pytest.raises(DemonstrationError) as info:
        parse_demonstration_sets(item)
    assert expected in [str(p) for p in info.value.problems]


def test_every_problem_names_participant_comparison_side_and_step(thesis):
    problems = problems_of(
        thesis,
        {"participant": "P1", "comparisons": [comparison(), comparison(b=["Down", "Fly", "Up", "Up"])]},
        {"participant": "P2", "trajectories": [{"actions": ADAPTABLE}],
         "comparisons": [comparison(a=["Down", "Up"], preferred="equal")]},
    )
    assert [str(p) for p in problems] == [
        "input item 1, participant P1, comparison 2, side b, step 2: "
        "unknown action 'Fly' (actions are Up, Down, Left, Right, Stay)",
        "input item 2, participant P2, comparison 1, side a, step 3: stops after 2 steps, before the horizon (4), "
        "without finishing the task (to accept it, set 'pad_with_stay: true' in the study file or --config)",
    ]
    assert (problems[0].participant, problems[0].comparison, problems[0].side, problems[0].step) == ("P1", 2, "b", 2)
    assert problems[0].trajectory is None


def test_padding_applies_to_both_sides(thesis):
    raw = parse_demonstration_sets({"participant": "P1", "comparisons": [comparison(a=["Down", "Up"])]})
    (resolved,) = resolve_batch(mdp=thesis, raw_sets=raw, pad_with_stay=True)
    assert len(resolved.comparisons[0].a) == 4
