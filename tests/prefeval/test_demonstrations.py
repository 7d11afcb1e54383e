"""Demonstration sets: parsing, resolving against the thesis sample coin world, and refusal.

The thesis sample (examples/thesis/environment.yaml) is the map

    # Q #
    N B Q
    # D #

with the base at row 1, column 1; Up is row − 1. Two coins must be collected within 4 steps.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from prefeval.demonstrations import (
    DemonstrationError,
    DemonstrationProblem,
    DemonstrationSet,
    RawDemonstrationSet,
    parse_demonstration_sets,
    read_demonstration_file,
    resolve_batch,
    resolve_demonstrations,
)
from prefeval.environments import build_environment, load_environment, load_spec

ROOT = Path(__file__).resolve().parents[2]
THESIS_ENV = ROOT / "examples" / "thesis" / "environment.yaml"
THESIS_DEMOS = ROOT / "examples" / "thesis" / "participants.jsonl"

ADAPTABLE = ["Down", "Up", "Right", "Left"]  # dime, home, quarter, home: 10 + 0 + 25 + 100
UNADAPTABLE = ["Down", "Up", "Stay", "Stay"]  # dime, home, wait, wait: 10 + 0 - 1 - 1
ADAPTABLE_CELLS = [[2, 1], [1, 1], [1, 2], [1, 1]]
BASE = [1, 1]
ACTION_INDEX = {"Up": 0, "Down": 1, "Left": 2, "Right": 3, "Stay": 4}


@pytest.fixture(scope="module")
def thesis():
    return load_environment(THESIS_ENV)


def _variant(**changes):
    spec = load_spec(THESIS_ENV)
    spec.update(changes)
    return build_environment(spec)


@pytest.fixture(scope="module")
def thesis_horizon6():
    return _variant(horizon=6)


@pytest.fixture(scope="module")
def slippery():
    return _variant(slip=0.2)


def one_set(*trajectories, participant="P01", **extra):
    return {"participant": participant, "trajectories": list(trajectories), **extra}


def resolve(mdp, *trajectories, participant="P01", pad_with_stay=False):
    [raw] = parse_demonstration_sets(one_set(*trajectories, participant=participant))
    return resolve_demonstrations(mdp=mdp, raw=raw, pad_with_stay=pad_with_stay)


def refusal(
    mdp, *trajectories, participant="P01", pad_with_stay=False
) -> tuple[DemonstrationError, DemonstrationProblem]:
    with pytest.raises(DemonstrationError) as info:
        resolve(mdp, *trajectories, participant=participant, pad_with_stay=pad_with_stay)
    assert len(info.value.problems) == 1, info.value.problems
    return info.value, info.value.problems[0]


# -- reading files ------------------------------------------------------------------------------

def test_one_set_file_parses(tmp_path):
    path = tmp_path / "one.json"
    path.write_text(json.dumps(one_set({"actions": ADAPTABLE}, metadata={"condition": "A"})))
    [raw] = read_demonstration_file(path)
    assert raw.participant == "P01"
    assert raw.metadata == {"condition": "A"}
    assert raw.trajectories == ({"actions": ADAPTABLE},)
    assert raw.source == str(path)


def test_list_of_sets_file_parses(tmp_path):
    path = tmp_path / "list.json"
    sets = [one_set({"actions": ADAPTABLE}, participant="P01"), one_set({"actions": UNADAPTABLE}, participant="P02")]
    path.write_text(json.dumps(sets, indent=2))
    raw = read_demonstration_file(path)
    assert [r.participant for r in raw] == ["P01", "P02"]
    assert raw[1].trajectories == ({"actions": UNADAPTABLE},)


def test_json_lines_file_parses(tmp_path):
    path = tmp_path / "sets.jsonl"
    lines = [
        json.dumps(one_set({"actions": ADAPTABLE}, participant="P01")),
        "",  # blank lines are skipped
        json.dumps(one_set({"actions": UNADAPTABLE}, {"cells": ADAPTABLE_CELLS}, participant="P02")),
    ]
    path.write_text("\n".join(lines) + "\n")
    raw = read_demonstration_file(path)
    assert [r.participant for r in raw] == ["P01", "P02"]
    assert len(raw[1].trajectories) == 2
    assert raw[1].source == f"{path} line 3"


def test_thesis_sample_file_parses_and_resolves(thesis):
    raw = read_demonstration_file(THESIS_DEMOS)
    assert [r.participant for r in raw] == ["P01-adaptable", "P02-unadaptable", "P03-optimal"]
    sets = resolve_batch(mdp=thesis, raw_sets=raw)
    assert all(isinstance(s, DemonstrationSet) for s in sets)
    assert [s.metadata["condition"] for s in sets] == ["thesis 3.3.1", "thesis 3.3.2", "optimal"]


def test_invalid_json_line_is_refused_naming_the_line(tmp_path):
    path = tmp_path / "bad.jsonl"
    path.write_text(json.dumps(one_set({"actions": ADAPTABLE})) + "\n" + '{"participant": "P02", "trajectories": [\n')
    with pytest.raises(DemonstrationError) as info:
        read_demonstration_file(path)
    [problem] = info.value.problems
    assert problem.source == f"{path} line 2"
    assert "not valid JSON" in problem.reason
    assert f"{path} line 2" in str(info.value)


def test_missing_participant_is_refused(tmp_path):
    path = tmp_path / "anon.jsonl"
    lines = [one_set({"actions": ADAPTABLE}), {"trajectories": [{"actions": ADAPTABLE}]}]
    path.write_text("".join(json.dumps(line) + "\n" for line in lines))
    with pytest.raises(DemonstrationError) as info:
        read_demonstration_file(path)
    [problem] = info.value.problems
    assert "'participant'" in problem.reason and "missing" in problem.reason
    assert problem.source == f"{path} line 2"
    assert f"{path} line 2" in str(info.value)


def test_missing_participant_in_a_list_names_the_item(tmp_path):
    path = tmp_path / "list.json"
    path.write_text(json.dumps([one_set({"actions": ADAPTABLE}), {"trajectories": [{"actions": ADAPTABLE}]}]))
    with pytest.raises(DemonstrationError) as info:
        read_demonstration_file(path)
    [problem] = info.value.problems
    assert "'participant'" in problem.reason and "missing" in problem.reason
    assert problem.source == f"{path} item 2"


@pytest.mark.parametrize("participant", ["", "   ", None])
def test_empty_participant_is_refused(participant):
    with pytest.raises(DemonstrationError, match="participant"):
        parse_demonstration_sets({"participant": participant, "trajectories": [{"actions": ADAPTABLE}]})


# -- the three ways of writing a trajectory agree -----------------------------------------------

def test_actions_cells_and_states_give_the_same_trajectory(thesis):
    by_actions = resolve(thesis, {"actions": ADAPTABLE}).trajectories[0]
    assert by_actions.actions.tolist() == [ACTION_INDEX[a] for a in ADAPTABLE]
    assert by_actions.states[0] == np.flatnonzero(thesis.start > 0)[0]
    assert thesis.cells[by_actions.states].tolist() == [BASE, *ADAPTABLE_CELLS]
    assert thesis.terminal[by_actions.states[-1]]
    assert len(by_actions) == 4

    variants = [
        {"cells": ADAPTABLE_CELLS},
        {"cells": [BASE, *ADAPTABLE_CELLS]},  # the start cell listed first
        {"states": by_actions.states.tolist()},
        {"states": by_actions.states.tolist(), "actions": ADAPTABLE},
    ]
    for trajectory in variants:
        resolved = resolve(thesis, trajectory).trajectories[0]
        assert resolved.states.tolist() == by_actions.states.tolist(), trajectory
        assert resolved.actions.tolist() == by_actions.actions.tolist(), trajectory


def test_unadaptable_trajectory_as_cells_matches_actions(thesis):
    by_actions = resolve(thesis, {"actions": UNADAPTABLE}).trajectories[0]
    by_cells = resolve(thesis, {"cells": [[2, 1], [1, 1], [1, 1], [1, 1]]}).trajectories[0]
    assert by_cells.states.tolist() == by_actions.states.tolist()
    assert by_cells.actions.tolist() == [ACTION_INDEX[a] for a in UNADAPTABLE]


def test_states_with_actions_that_do_not_match_are_refused(thesis):
    states = resolve(thesis, {"actions": ADAPTABLE}).trajectories[0].states.tolist()
    _error, problem = refusal(thesis, {"states": states, "actions": ["Down", "Up", "Left", "Left"]})
    assert (problem.participant, problem.trajectory, problem.step) == ("P01", 1, 3)
    assert "cannot follow" in problem.reason and "Left" in problem.reason


# -- every bad input names participant, trajectory, step and reason -----------------------------

def test_unknown_action_is_refused(thesis):
    error, problem = refusal(thesis, {"actions": ADAPTABLE}, {"actions": ["Down", "Jump", "Right", "Left"]})
    assert (problem.participant, problem.trajectory, problem.step) == ("P01", 2, 2)
    assert "unknown action 'Jump'" in problem.reason
    assert "Up, Down, Left, Right, Stay" in problem.reason  # says what the actions are
    assert str(error) == f"bad demonstration: participant P01, trajectory 2, step 2: {problem.reason}"


def test_cell_not_one_move_away_is_refused(thesis):
    # From the dime (2, 1) the quarter at (1, 2) is a diagonal: two moves.
    error, problem = refusal(thesis, {"cells": [[2, 1], [1, 2], [1, 1]]})
    assert (problem.participant, problem.trajectory, problem.step) == ("P01", 1, 2)
    assert problem.reason == "cell (1, 2) is not one move away from (2, 1)"
    assert "participant P01, trajectory 1, step 2" in str(error)


def test_cell_into_a_wall_is_refused(thesis):
    _, problem = refusal(thesis, {"cells": [[1, 0], [0, 0]]})  # (0, 0) is '#'
    assert (problem.trajectory, problem.step) == (1, 2)
    assert "not one move away" in problem.reason


def test_longer_than_the_horizon_is_refused(thesis):
    error, problem = refusal(thesis, {"actions": ["Stay"] * 5})
    assert (problem.participant, problem.trajectory, problem.step) == ("P01", 1, 5)
    assert problem.reason == "5 steps is longer than the horizon (4)"
    assert "participant P01, trajectory 1, step 5" in str(error)


def test_stopping_early_without_finishing_is_refused(thesis):
    error, problem = refusal(thesis, {"actions": ["Down", "Up"]})
    assert (problem.participant, problem.trajectory) == ("P01", 1)
    assert "stops after 2 steps, before the horizon (4), without finishing the task" in problem.reason
    assert "set 'pad_with_stay: true' in the study file" in problem.reason  # says how to get it accepted
    assert "participant P01, trajectory 1" in str(error)


def test_stopping_early_names_the_first_missing_step(thesis):
    error, problem = refusal(thesis, {"actions": ["Down", "Up"]})
    assert problem.step == 3
    assert "step 3" in str(error)


def test_stopping_early_is_padded_with_stay_when_asked(thesis):
    padded = resolve(thesis, {"actions": ["Down", "Up"]}, pad_with_stay=True).trajectories[0]
    assert padded.actions.tolist() == [ACTION_INDEX[a] for a in UNADAPTABLE]
    assert len(padded) == thesis.horizon
    full = resolve(thesis, {"actions": UNADAPTABLE}).trajectories[0]
    assert padded.states.tolist() == full.states.tolist()


def test_finished_early_is_not_padded(thesis_horizon6):
    # Finishing the task before the horizon is a complete trajectory: no padding needed or added.
    done = resolve(thesis_horizon6, {"actions": ADAPTABLE}).trajectories[0]
    assert len(done) == 4 and thesis_horizon6.terminal[done.states[-1]]
    padded = resolve(thesis_horizon6, {"actions": ADAPTABLE}, pad_with_stay=True).trajectories[0]
    assert padded.actions.tolist() == done.actions.tolist()


@pytest.mark.parametrize("states", [[0, 999], [0, -1], [0, "4"]])
def test_state_index_out_of_range_is_refused(thesis, states):
    error, problem = refusal(thesis, {"states": states})
    assert (problem.participant, problem.trajectory) == ("P01", 1)
    assert f"state index {states[1]!r} is out of range" in problem.reason
    assert f"{thesis.n_states} states" in problem.reason
    assert "participant P01, trajectory 1" in str(error)


def test_state_index_out_of_range_names_the_step(thesis):
    # s_k is the state that step k arrives at.
    error, problem = refusal(thesis, {"states": [0, 4, 999]})
    assert problem.step == 2
    assert "participant P01, trajectory 1, step 2: state index 999 is out of range" in str(error)


def test_start_state_index_out_of_range_is_refused(thesis):
    error, problem = refusal(thesis, {"states": [999, 4]})
    assert (problem.participant, problem.trajectory) == ("P01", 1)
    assert "index 999 is out of range" in problem.reason
    assert "participant P01, trajectory 1" in str(error)


def test_actions_after_the_episode_ended_are_refused(thesis_horizon6):
    error, problem = refusal(thesis_horizon6, {"actions": [*ADAPTABLE, "Stay", "Stay"]})
    assert (problem.participant, problem.trajectory, problem.step) == ("P01", 1, 5)
    assert problem.reason == "the episode already ended at step 4"
    assert "participant P01, trajectory 1, step 5" in str(error)


def test_cells_after_the_episode_ended_are_refused(thesis_horizon6):
    _, problem = refusal(thesis_horizon6, {"cells": [*ADAPTABLE_CELLS, [1, 2]]})
    assert (problem.trajectory, problem.step) == (1, 5)
    assert "already ended at step 4" in problem.reason


def test_every_bad_trajectory_of_a_set_is_listed(thesis):
    with pytest.raises(DemonstrationError) as info:
        resolve(thesis, {"actions": ["Jump"] * 4}, {"actions": ADAPTABLE}, {"cells": [[0, 0]]})
    problems = info.value.problems
    assert [(p.trajectory, p.step) for p in problems] == [(1, 1), (3, 1)]
    assert str(info.value).startswith("2 problem(s) in the demonstrations")


def test_same_participant_twice_in_a_batch_is_refused(thesis):
    raw = parse_demonstration_sets([
        one_set({"actions": ADAPTABLE}, participant="P01"),
        one_set({"actions": UNADAPTABLE}, participant="P01"),
    ])
    with pytest.raises(DemonstrationError) as info:
        resolve_batch(mdp=thesis, raw_sets=raw)
    [problem] = info.value.problems
    assert problem.participant == "P01"
    assert "appears twice in the batch (sets 1 and 2)" in problem.reason


def test_batch_lists_problems_of_every_set(thesis):
    raw = parse_demonstration_sets([
        one_set({"actions": ADAPTABLE}, participant="P01"),
        one_set({"actions": ["Down", "Jump", "Right", "Left"]}, participant="P02"),
        one_set({"actions": UNADAPTABLE}, participant="P03"),
        one_set({"actions": ADAPTABLE}, {"cells": [[2, 1], [1, 2]]}, participant="P04"),
    ])
    with pytest.raises(DemonstrationError) as info:
        resolve_batch(mdp=thesis, raw_sets=raw)
    problems = info.value.problems
    assert [(p.participant, p.trajectory, p.step) for p in problems] == [("P02", 1, 2), ("P04", 2, 2)]
    message = str(info.value)
    assert "participant P02, trajectory 1, step 2: unknown action 'Jump'" in message
    assert "participant P04, trajectory 2, step 2: cell (1, 2) is not one move away" in message


# -- a stochastic world -------------------------------------------------------------------------

def test_stochastic_world_refuses_action_names(slippery):
    assert not slippery.deterministic
    _error, problem = refusal(slippery, {"actions": ADAPTABLE})
    assert (problem.participant, problem.trajectory) == ("P01", 1)
    assert "stochastic" in problem.reason
    assert "'cells' or 'states'" in problem.reason


def test_stochastic_world_accepts_cells(slippery):
    for cells in (ADAPTABLE_CELLS, [BASE, *ADAPTABLE_CELLS]):
        t = resolve(slippery, {"cells": cells}).trajectories[0]
        assert t.actions.tolist() == [ACTION_INDEX[a] for a in ADAPTABLE]
        assert slippery.cells[t.states].tolist() == [BASE, *ADAPTABLE_CELLS]
        assert slippery.terminal[t.states[-1]]


# -- what a set shows ---------------------------------------------------------------------------

def test_arrival_visitation_sums_to_the_trajectory_length(thesis):
    one = resolve(thesis, {"actions": ADAPTABLE})
    mu = one.arrival_visitation(thesis.n_states)
    assert mu.shape == (thesis.n_states,)
    assert mu.sum() == pytest.approx(4)
    assert mu[one.trajectories[0].states[0]] == 0  # the start is not arrived at
    assert np.all(mu[one.trajectories[0].states[1:]] == 1)

    two = resolve(thesis, {"actions": ADAPTABLE}, {"actions": UNADAPTABLE})
    assert two.arrival_visitation(thesis.n_states).sum() == pytest.approx(4)  # averaged over trajectories

    padded = resolve(thesis, {"actions": ["Down", "Up"]}, pad_with_stay=True)
    assert padded.arrival_visitation(thesis.n_states).sum() == pytest.approx(thesis.horizon)


def test_true_returns(thesis):
    demos = resolve(thesis, {"actions": ADAPTABLE}, {"actions": UNADAPTABLE}, {"cells": ADAPTABLE_CELLS})
    assert demos.true_returns(thesis).tolist() == pytest.approx([135.0, 8.0, 135.0])
    optimal = resolve(thesis, {"actions": ["Up", "Down", "Right", "Left"]})
    assert optimal.true_returns(thesis).tolist() == pytest.approx([150.0])


# -- content hash -------------------------------------------------------------------------------

def test_content_hash_is_stable_under_key_order():
    a = RawDemonstrationSet(
        "P01", ({"actions": ADAPTABLE, "start": 0},), {"condition": "A", "session": 2}, source="a.jsonl"
    )
    b = RawDemonstrationSet(
        "P01", ({"start": 0, "actions": list(ADAPTABLE)},), {"session": 2, "condition": "A"}, source="b.jsonl line 7"
    )
    assert a.content_hash() == b.content_hash()
    [parsed] = parse_demonstration_sets(json.loads(
        '{"trajectories": [{"start": 0, "actions": ["Down", "Up", "Right", "Left"]}],'
        ' "metadata": {"session": 2, "condition": "A"}, "participant": "P01"}'
    ))
    assert parsed.content_hash() == a.content_hash()
    assert len(a.content_hash()) == 64


def test_content_hash_changes_with_a_trajectory():
    base = RawDemonstrationSet("P01", ({"actions": ADAPTABLE},))
    assert base.content_hash() != RawDemonstrationSet("P01", ({"actions": UNADAPTABLE},)).content_hash()
    assert base.content_hash() != RawDemonstrationSet("P01", ({"cells": ADAPTABLE_CELLS},)).content_hash()
    assert base.content_hash() != RawDemonstrationSet("P01", ({"actions": ADAPTABLE},) * 2).content_hash()
    assert base.content_hash() != RawDemonstrationSet("P02", ({"actions": ADAPTABLE},)).content_hash()


def test_a_broken_json_file_reports_its_one_syntax_error(tmp_path):
    path = tmp_path / "broken.json"
    path.write_text('[\n  {"participant": "P01",\n   "trajectories": [{"actions": ["Up"]}]},\n]\n')
    with pytest.raises(DemonstrationError) as info:
        read_demonstration_file(path)
    assert len(info.value.problems) == 1
    assert "line 4" in str(info.value) and "not valid JSON" in str(info.value)
