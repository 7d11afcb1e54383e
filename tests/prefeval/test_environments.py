"""Grid worlds (gridworld, objectworld, binaryworld) and the tabular loader."""

from __future__ import annotations

import itertools
import json
import math

import numpy as np
import pytest

from prefeval.environments import SpecError, build_environment, load_environment
from prefeval.environments.binaryworld import BinaryWorldSpec, blue_cells, build_binaryworld
from prefeval.environments.gridworld import (
    ACTIONS,
    build_gridworld,
    grid_outcomes,
    grid_transitions,
    slip_matrix,
)
from prefeval.environments.objectworld import ObjectWorldSpec, build_objectworld, object_layout
from prefeval.environments.tabular import build_tabular
from prefeval.mdp import TabularMDP

MOVES = {"Up": (-1, 0), "Down": (1, 0), "Left": (0, -1), "Right": (0, 1), "Stay": (0, 0)}


def dense(mdp: TabularMDP) -> np.ndarray:
    """[S, A, S] transition matrix (small MDPs only)."""
    S, A, U = mdp.probabilities.shape
    out = np.zeros((S, A, S))
    s_idx = np.repeat(np.arange(S), A * U)
    a_idx = np.tile(np.repeat(np.arange(A), U), S)
    np.add.at(out, (s_idx, a_idx, np.broadcast_to(mdp.successors[:, None, :], (S, A, U)).reshape(-1)),
              mdp.probabilities.reshape(-1))
    return out


def brute_force_grid(size: int, slip: float = 0.3) -> np.ndarray:
    out = np.zeros((size * size, 5, size * size))
    for r, c in itertools.product(range(size), range(size)):
        s = r * size + c
        for a, intended in enumerate(ACTIONS):
            for executed in ACTIONS:
                p = 1 - slip if executed == intended else slip / 4
                dr, dc = MOVES[executed]
                nr, nc = r + dr, c + dc
                if not (0 <= nr < size and 0 <= nc < size):
                    nr, nc = r, c
                out[s, a, nr * size + nc] += p
    return out


# -- gridworld dynamics --------------------------------------------------------------------------
def test_action_order_matches_coin_world():
    from prefeval.environments.coinworld import ACTIONS as COIN_ACTIONS

    assert ACTIONS == COIN_ACTIONS == ("Up", "Down", "Left", "Right", "Stay")


def test_slip_matrix_is_seven_tenths_and_0075():
    m = slip_matrix()
    assert np.allclose(np.diag(m), 0.7)
    assert np.allclose(m[~np.eye(5, dtype=bool)], 0.075)
    assert np.allclose(m.sum(axis=1), 1.0)


def test_grid_outcomes_probabilities_and_off_grid_stays():
    size = 4
    next_states, probabilities = grid_outcomes(size)
    assert next_states.shape == probabilities.shape == (16, 5, 5)
    assert np.allclose(probabilities.sum(axis=-1), 1.0)
    # State 0 is the top-left corner: Up and Left go off the grid and stay.
    assert list(next_states[0, 0]) == [0, 4, 0, 1, 0]
    assert np.isclose(probabilities[0, 1, 1], 0.7) and np.isclose(probabilities[0, 1, 0], 0.075)
    # Interior state (1, 1) = 5.
    assert list(next_states[5, 3]) == [1, 9, 4, 6, 5]


def test_sparse_grid_matches_brute_force_and_from_outcomes():
    size = 5
    successors, probabilities = grid_transitions(size)
    assert np.allclose(probabilities.sum(axis=-1), 1.0)
    expected = brute_force_grid(size)
    mdp = build_gridworld({"size": size})
    assert np.allclose(dense(mdp), expected)
    next_states, outcome_p = grid_outcomes(size)
    via_outcomes = TabularMDP.from_outcomes(
        next_states=next_states,
        probabilities=outcome_p,
        rewards=np.zeros(outcome_p.shape),
        features=mdp.features,
        start=mdp.start,
        terminal=mdp.terminal,
        goal=mdp.goal,
        horizon=None,
        discount=0.9,
        action_names=ACTIONS,
    ).validate()
    assert np.allclose(dense(via_outcomes), expected)
    # Corner (0, 0), intending Up: 0.7 + 0.075 (Left) + 0.075 (Stay) stay in place.
    assert np.isclose(expected[0, 0, 0], 0.85)
    assert np.isclose(dense(mdp)[0, 0, 0], 0.85)
    # Each reachable state has a single slot with mass: no spurious ties between slots.
    for s in range(size * size):
        live = successors[s][probabilities[s].sum(axis=0) > 0]
        assert len(live) == len(set(live.tolist()))


def test_gridworld_reward_is_on_arrival_and_linear_in_features():
    mdp = build_gridworld({"size": 6, "seed": 3, "n_features": 4})
    assert mdp.features.dtype == np.float32 and mdp.features.shape == (36, 4)
    # rewards[s, a, u] depends only on the arrival state successors[s, u].
    arrival = mdp.rewards[:, 0, :]
    assert np.allclose(mdp.rewards, arrival[:, None, :])
    by_state = np.zeros(36)
    by_state[mdp.successors.reshape(-1)] = arrival.reshape(-1)
    # The reward of a state is a fixed linear function of its features.
    weights, *_ = np.linalg.lstsq(mdp.features.astype(np.float64), by_state, rcond=None)
    assert np.allclose(mdp.features @ weights, by_state, atol=1e-5)
    assert mdp.horizon is None and mdp.discount == 0.9
    assert np.allclose(mdp.start, 1 / 36) and not mdp.terminal.any() and not mdp.goal.any()
    assert mdp.cells.tolist()[7] == [1, 1] and mdp.grid_shape == (6, 6)


def test_gridworld_options():
    det = build_gridworld({"size": 3, "slip": 0, "start": "corner", "horizon": 5})
    assert det.deterministic and det.horizon == 5 and det.discount == 1.0
    assert det.start[0] == 1.0 and det.start.sum() == 1.0
    with pytest.raises(SpecError, match="'start'"):
        build_gridworld({"size": 3, "start": "middle"})
    with pytest.raises(SpecError, match="'discount'"):
        build_gridworld({"size": 3, "discount": 1.0})  # infinite horizon needs < 1
    with pytest.raises(SpecError, match="'size'"):
        build_gridworld({"size": 2.5})
    with pytest.raises(SpecError, match="'slip'"):
        build_gridworld({"size": 3, "slip": 1.5})
    with pytest.raises(SpecError, match="sise"):
        build_gridworld({"sise": 3})


def test_million_state_gridworld_is_light():
    mdp = build_gridworld({"size": 1000, "seed": 1})
    assert mdp.n_states == 10**6
    assert mdp.features.dtype == np.float32
    assert mdp.successors.shape == (10**6, 5) and mdp.probabilities.shape == (10**6, 5, 5)
    total = sum(a.nbytes for a in (mdp.successors, mdp.probabilities, mdp.rewards, mdp.features, mdp.start))
    assert total < 600e6
    assert np.allclose(mdp.probabilities[::9973].sum(axis=-1), 1.0)


# -- objectworld ---------------------------------------------------------------------------------
def test_objectworld_features_match_brute_force():
    spec = ObjectWorldSpec(size=9, object_probability=0.15, n_colours=3, seed=4)
    layout = object_layout(spec)
    assert len(layout.cells) > 0
    mdp = build_objectworld(spec)
    assert mdp.feature_names == (
        "outer_0_distance", "outer_1_distance", "outer_2_distance",
        "inner_0_distance", "inner_1_distance", "inner_2_distance",
    )
    expected = np.zeros((81, 6))
    for r, c in itertools.product(range(9), range(9)):
        for part, colours in enumerate((layout.outer, layout.inner)):
            for colour in range(3):
                d = [math.dist((r, c), tuple(o)) for o, k in zip(layout.cells, colours) if k == colour]
                expected[r * 9 + c, part * 3 + colour] = min(d) if d else math.sqrt(2 * 81)
    assert np.allclose(mdp.features, expected, atol=1e-5)
    assert np.all(mdp.features[layout.cells[:, 0] * 9 + layout.cells[:, 1], :].min(axis=1) == 0)


def test_objectworld_reward_rule():
    mdp = build_objectworld({"kind": "objectworld", "size": 16, "object_probability": 0.2, "seed": 2})
    reward = np.zeros(mdp.n_states)
    reward[mdp.successors.reshape(-1)] = mdp.rewards[:, 0, :].reshape(-1)
    for s in range(mdp.n_states):
        d0, d1 = mdp.features[s, 0], mdp.features[s, 1]
        assert reward[s] == (5.0 if d0 < 3 and d1 < 2 else -10.0 if d0 < 3 else 0.0)
    assert {5.0, -10.0, 0.0} <= set(reward.tolist())


def test_objectworld_defaults_and_seeding():
    a = build_objectworld({})
    assert a.n_states == 32 * 32 and a.n_features == 4 and a.discount == 0.9 and a.horizon is None
    b = build_objectworld({"seed": 0})
    c = build_objectworld({"seed": 1})
    assert np.array_equal(a.features, b.features) and np.array_equal(a.rewards, b.rewards)
    assert not np.array_equal(a.features, c.features)
    with pytest.raises(SpecError, match="n_colours"):
        build_objectworld({"n_colours": 1})
    with pytest.raises(SpecError, match="colors"):
        build_objectworld({"n_colors": 2})


def test_objectworld_without_objects_uses_the_diagonal():
    mdp = build_objectworld({"size": 5, "object_probability": 0.0})
    assert np.allclose(mdp.features, math.sqrt(50))
    assert np.all(mdp.rewards == 0)


# -- binaryworld ---------------------------------------------------------------------------------
def test_binaryworld_features_and_reward_match_brute_force():
    spec = BinaryWorldSpec(size=7, seed=5)
    blue = blue_cells(spec)
    mdp = build_binaryworld(spec)
    assert mdp.n_features == 9 and mdp.features.dtype == np.float32
    reward = np.zeros(49)
    reward[mdp.successors.reshape(-1)] = mdp.rewards[:, 0, :].reshape(-1)
    counts = set()
    for r, c in itertools.product(range(7), range(7)):
        expected = [
            float(0 <= r + dr < 7 and 0 <= c + dc < 7 and blue[r + dr, c + dc])
            for dr in (-1, 0, 1)
            for dc in (-1, 0, 1)
        ]
        s = r * 7 + c
        assert mdp.features[s].tolist() == expected
        n = int(sum(expected))
        counts.add(n)
        assert reward[s] == {4: 5.0, 5: -5.0}.get(n, 0.0)
    assert {4, 5} <= counts
    assert mdp.features[0, :4].tolist() == [0, 0, 0, 0]  # the corner's off-grid neighbours


def test_binaryworld_seeding():
    a, b, c = (build_binaryworld({"size": 10, "seed": s}) for s in (0, 0, 1))
    assert np.array_equal(a.features, b.features)
    assert not np.array_equal(a.features, c.features)
    assert 0.3 < a.features[:, 4].mean() < 0.7


# -- tabular -------------------------------------------------------------------------------------
CHAIN = {
    "kind": "tabular",
    "name": "chain",
    "n_states": 3,
    "actions": ["left", "right"],
    "transitions": [
        [0, "left", 0, 1.0, 0.0],
        [0, "right", 1, 0.8, 0.0],
        [0, "right", 0, 0.2, -1.0],
        [1, 0, 0, 1.0, 0.0],
        [1, 1, 2, 1.0, 10.0],
    ],
    "terminal": [2],
    "horizon": 4,
}


def test_tabular_json_round_trip(tmp_path):
    path = tmp_path / "chain.json"
    path.write_text(json.dumps(CHAIN))
    mdp = load_environment(path)
    assert mdp.n_states == 3 and mdp.action_names == ("left", "right") and mdp.name == "chain"
    P = dense(mdp)
    assert np.allclose(P[0, 1], [0.2, 0.8, 0.0])
    assert np.allclose(P[0, 0], [1.0, 0.0, 0.0])
    assert np.allclose(P[1, 1], [0.0, 0.0, 1.0])
    assert np.allclose(P[2], 0.0)  # terminal: absorbing, no outgoing mass
    assert mdp.terminal.tolist() == [False, False, True] and mdp.goal.tolist() == [False, False, True]
    assert mdp.start.tolist() == [1.0, 0.0, 0.0]
    assert mdp.horizon == 4 and mdp.discount == 1.0
    assert np.allclose(mdp.features, np.eye(3))
    expected_reward = (mdp.probabilities * mdp.rewards).sum(-1)
    assert np.allclose(expected_reward[0], [0.0, -0.2]) and np.allclose(expected_reward[1], [0.0, 10.0])
    # successors: state 1 reaches 0 and 2.
    reach = mdp.successors[1][mdp.probabilities[1].sum(axis=0) > 0]
    assert sorted(reach.tolist()) == [0, 2]


def test_tabular_options():
    spec = dict(
        CHAIN,
        features=[[0, 1], [1, 1], [2, 0]],
        feature_names=["x", "y"],
        start=[0.5, 0.5, 0.0],
        horizon=None,
        discount=0.95,
        goal=[],
    )
    mdp = build_environment(spec)
    assert mdp.feature_names == ("x", "y") and mdp.features.dtype == np.float32
    assert mdp.start.tolist() == [0.5, 0.5, 0.0] and mdp.horizon is None and mdp.discount == 0.95
    assert not mdp.goal.any() and mdp.terminal[2]
    default_names = build_tabular({"n_states": 1, "n_actions": 2, "transitions": [[0, 0, 0, 1, 0], [0, 1, 0, 1, 1]]})
    assert default_names.action_names == ("a0", "a1")


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (
            {"transitions": CHAIN["transitions"] + [[1, 0, 12, 0.0, 0.0]]},
            r"transitions row 5: next_state 12 is out of range \(n_states is 3\)",
        ),
        (
            {
                "transitions": [
                    [0, "left", 0, 1.0, 0.0],
                    [0, "right", 1, 0.7, 0.0],
                    [0, "right", 0, 0.2, 0.0],
                    [1, 0, 0, 1.0, 0.0],
                    [1, 1, 2, 1.0, 0.0],
                ]
            },
            r"state 0, action 'right' \(rows 1, 2\): probabilities sum to 0\.9, not 1",
        ),
        ({"colour": "red"}, r"unknown key 'colour'"),
        ({"transitions": CHAIN["transitions"] + [[2, 0, 2, 1.0, 0.0]]}, r"transitions row 5: state 2 is terminal"),
        ({"transitions": CHAIN["transitions"][:-1]}, r"state 1, action 'right' has no rows"),
        (
            {"transitions": CHAIN["transitions"] + [[0, "jump", 0, 0.0, 0.0]]},
            r"transitions row 5: unknown action 'jump'",
        ),
        ({"transitions": CHAIN["transitions"] + [[0, 7, 0, 0.0, 0.0]]}, r"transitions row 5: action 7 is out of range"),
        ({"transitions": CHAIN["transitions"] + [[0, 0, 1]]}, r"transitions row 5: expected \[state"),
        ({"transitions": CHAIN["transitions"] + [[0, 0, 1, "half", 0]]}, r"transitions row 5: probability 'half'"),
        (
            {"transitions": CHAIN["transitions"] + [[0.5, 0, 1, 0, 0]]},
            r"transitions row 5: state 0.5 is not an integer",
        ),
        ({"goal": [1]}, r"'goal' state 1 is not terminal"),
        ({"terminal": [3]}, r"'terminal' entry 0: state 3 is out of range"),
        ({"start": 5}, r"'start' state 5 is out of range"),
        ({"start": [0.5, 0.4, 0.0]}, r"'start' probabilities sum to 0\.9"),
        ({"features": [[0], [1]]}, r"'features' must be a list of n_states = 3 rows"),
        ({"features": [[0], [1, 2], [3]]}, r"'features' row 1"),
        ({"feature_names": ["a", "b"]}, r"'feature_names' has 2 names for 3"),
        ({"n_actions": 3}, r"'n_actions' is 3 but 'actions' lists 2"),
        ({"horizon": 0}, r"'horizon' must be at least 1"),
    ],
)
def test_tabular_errors_name_the_row_or_key(change, message):
    with pytest.raises(SpecError, match=message):
        build_environment(dict(CHAIN, **change))


def test_tabular_needs_states_and_actions():
    with pytest.raises(SpecError, match="'n_states' is required"):
        build_tabular({"n_actions": 1, "transitions": [[0, 0, 0, 1, 0]]})
    with pytest.raises(SpecError, match="'n_actions' or 'actions'"):
        build_tabular({"n_states": 1, "transitions": [[0, 0, 0, 1, 0]]})


# -- dispatch and planning -----------------------------------------------------------------------
@pytest.mark.parametrize(
    ("spec", "n_states"),
    [
        ({"kind": "gridworld", "size": 4}, 16),
        ({"kind": "objectworld", "size": 6}, 36),
        ({"kind": "binaryworld", "size": 5}, 25),
        (CHAIN, 3),
    ],
)
def test_build_environment_dispatches(spec, n_states):
    mdp = build_environment(spec)
    assert isinstance(mdp, TabularMDP) and mdp.n_states == n_states
    if spec["kind"] != "tabular":
        assert mdp.name == spec["kind"] and mdp.grid_shape is not None


def test_solve_environment_on_objectworld():
    try:
        from prefeval.solution import solve_environment
    except ImportError as exc:  # planning.py is written alongside; do not fail this file on it
        pytest.skip(f"prefeval.solution.solve_environment does not import yet: {exc}")
    mdp = build_objectworld({"size": 8, "object_probability": 0.25, "seed": 1})
    assert np.ptp(mdp.rewards) > 0  # a non-constant reward, so the two policies must differ
    solution = solve_environment(mdp=mdp)
    assert solution.optimal_return >= solution.least_ideal_return
    assert solution.optimal_return > solution.least_ideal_return
