"""Q-learning (thesis Algorithm 1) on the MDP as defined: time-indexed, under the MDP's discount."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
import torch

from prefeval.configuration import config_to_dict
from prefeval.environments import build_environment, load_environment, load_spec
from prefeval.errors import ConfigError
from prefeval.planning import evaluate_policy, value_iteration
from prefeval.qlearning import QLearningConfig, q_learning
from prefeval.solution import solve_environment

# One live state. "wait" stays for 1, "leap" ends the episode for 3. With three steps the
# optimum is wait, wait, leap (5): the best action at state 0 depends on the steps left, and
# either stationary policy earns only 3.
TIME_INDEXED = {
    "kind": "tabular",
    "n_states": 2,
    "actions": ["wait", "leap"],
    "transitions": [[0, "wait", 0, 1.0, 1.0], [0, "leap", 1, 1.0, 3.0]],
    "terminal": [1],
    "horizon": 3,
}

# Infinite horizon: "now" ends for 1; "later" waits a step for 10. Under the MDP's γ = 0.05
# "later" is worth 0.5, so "now" is optimal; under γ = 0.9 "later" (9) would be.
DISCOUNTED = {
    "kind": "tabular",
    "n_states": 3,
    "actions": ["now", "later"],
    "transitions": [
        [0, "now", 2, 1.0, 1.0], [0, "later", 1, 1.0, 0.0],
        [1, "now", 2, 1.0, 10.0], [1, "later", 2, 1.0, 10.0],
    ],
    "terminal": [2],
    "horizon": None,
    "discount": 0.05,
}


@pytest.fixture(scope="module")
def thesis():
    return load_environment("examples/thesis/environment.yaml")


def exact_return(mdp) -> float:
    return solve_environment(mdp=mdp).optimal_return


def returns_of(mdp, actions: torch.Tensor) -> float:
    return float(evaluate_policy(mdp=mdp, actions=actions)[0])


def test_thesis_world_default_config_reaches_the_exact_optimum(thesis):
    result = q_learning(mdp=thesis, config=QLearningConfig())
    assert result.actions.shape == (thesis.horizon, thesis.n_states)
    assert result.actions.dtype == torch.int8
    assert exact_return(thesis) == pytest.approx(150.0)
    assert returns_of(thesis, result.actions) == pytest.approx(150.0)
    # The evaluation pipeline's π*: [T, S, 1] in place of value iteration's.
    solution = solve_environment(mdp=thesis, optimal_actions=result.actions[:, :, None])
    assert solution.optimal_return == pytest.approx(150.0)


def test_q_table_holds_only_visited_live_states_with_a_row_per_step(thesis):
    result = q_learning(mdp=thesis, config=QLearningConfig(episodes=50))
    assert 0 < len(result.q_table) < thesis.n_states
    assert all(not thesis.terminal[s] for s in result.q_table)
    assert all(row.shape == (thesis.horizon, thesis.n_actions) for row in result.q_table.values())
    unvisited = np.setdiff1d(np.arange(thesis.n_states), list(result.q_table))
    assert (result.actions[:, unvisited] == 0).all()  # lowest action index


def test_few_episodes_fall_short_of_the_optimum(thesis):
    result = q_learning(mdp=thesis, config=QLearningConfig.from_dict({"episodes": 3, "seed": 1}))
    assert returns_of(thesis, result.actions) < exact_return(thesis) - 1.0


def test_time_indexed_optimum_that_no_stationary_policy_reaches():
    mdp = build_environment(TIME_INDEXED)
    best = exact_return(mdp)
    assert best == pytest.approx(5.0)
    stationary = [
        returns_of(mdp, torch.tensor([choice], dtype=torch.int8))
        for choice in itertools.product(range(mdp.n_actions), repeat=mdp.n_states)
    ]
    assert max(stationary) < best - 1.0

    result = q_learning(mdp=mdp, config=QLearningConfig(episodes=500))
    wait, leap = mdp.action_index("wait"), mdp.action_index("leap")
    assert result.actions[:, 0].tolist() == [wait, wait, leap]
    assert returns_of(mdp, result.actions) == pytest.approx(best)
    # The greedy values are the exact ones: Q_t(0, ·) = (5, 3), (3, 3) → wait first, (1, 3).
    q0 = result.q_table[0]
    assert q0[0, wait] == pytest.approx(5.0) and q0[2, leap] == pytest.approx(3.0)


def test_state_reward_paid_on_arrival():
    mdp = build_environment(TIME_INDEXED)
    # Arriving in 0 pays 1 and in 1 pays 3: the same rewards as the transitions.
    result = q_learning(mdp=mdp, config=QLearningConfig(episodes=500), state_reward=np.array([1.0, 3.0]))
    assert returns_of(mdp, result.actions) == pytest.approx(5.0)
    with pytest.raises(ValueError, match="state_reward"):
        q_learning(mdp=mdp, state_reward=np.zeros(3))


def test_discount_is_the_mdps():
    mdp = build_environment(DISCOUNTED)
    assert not mdp.finite_horizon and mdp.discount == pytest.approx(0.05)
    now, later = mdp.action_index("now"), mdp.action_index("later")
    exact = value_iteration(mdp=mdp, expected_reward=mdp.tensors().expected_reward)
    assert int(exact.actions[0, 0, 0]) == now

    result = q_learning(mdp=mdp, config=QLearningConfig())
    assert result.actions.shape == (1, mdp.n_states)
    assert int(result.actions[0, 0]) == now
    assert returns_of(mdp, result.actions) == pytest.approx(exact_return(mdp))
    assert result.q_table[0][0, later] == pytest.approx(0.05 * 10.0)

    # Another γ is another objective: it prefers "later", which is worse on this MDP.
    other = q_learning(mdp=mdp, config=QLearningConfig.from_dict({"discount": 0.9}))
    assert int(other.actions[0, 0]) == later
    assert returns_of(mdp, other.actions) < exact_return(mdp)


def test_discount_one_refused_without_a_horizon():
    mdp = build_environment(DISCOUNTED)
    with pytest.raises(ConfigError, match="'discount'"):
        q_learning(mdp=mdp, config=QLearningConfig(discount=1.0))


def test_seeded_runs_are_deterministic(thesis):
    config = QLearningConfig(episodes=200, seed=7)
    first, second = q_learning(mdp=thesis, config=config), q_learning(mdp=thesis, config=config)
    assert torch.equal(first.actions, second.actions)
    assert first.q_table.keys() == second.q_table.keys()
    assert all(np.array_equal(first.q_table[s], second.q_table[s]) for s in first.q_table)


def test_slippery_world_runs():
    mdp = build_environment({**load_spec("examples/thesis/environment.yaml"), "slip": 0.2, "horizon": 5})
    result = q_learning(mdp=mdp, config=QLearningConfig(episodes=300))
    assert result.actions.shape == (5, mdp.n_states)
    assert np.isfinite(returns_of(mdp, result.actions))


def test_configuration_round_trips():
    config = QLearningConfig.from_dict({"episodes": 10, "discount": 0.5, "seed": 3})
    assert QLearningConfig.from_dict(config_to_dict(config)) == config
    default = QLearningConfig.from_dict(None)
    assert default.discount is None
    assert QLearningConfig.from_dict(config_to_dict(default)) == default


@pytest.mark.parametrize(
    "data, message",
    [
        ({"episodes": 0}, "'episodes'"),
        ({"max_steps": 0}, "'max_steps'"),
        ({"episodes": 2.5}, "'episodes'"),
        ({"epsilon": 2.0}, "'epsilon'"),
        ({"learning_rate": 0}, "'learning_rate'"),
        ({"discount": 1.5}, "'discount'"),
        ({"discount": -0.1}, "'discount'"),
        ({"discount": "high"}, "'discount'"),
        ({"discount": True}, "'discount'"),
        ({"seed": -1}, "'seed'"),
        ({"seed": "x"}, "'seed'"),
        ({"gamma": 0.9}, "gamma"),
    ],
)
def test_bad_configuration_names_the_key(data, message):
    with pytest.raises(ConfigError, match=message):
        QLearningConfig.from_dict(data)
