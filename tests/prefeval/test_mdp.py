"""The two operator forms of an MDP agree, and the sparse build merges outcomes correctly."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from prefeval.environments import build_environment
from prefeval.mdp import TabularMDP
from prefeval.planning import log_likelihood_terms, soft_value_iteration
from prefeval.solution import solve_environment

from .test_coinworld import THESIS


def without_factored_form(mdp: TabularMDP) -> TabularMDP:
    return dataclasses.replace(mdp, executed=None, _tensor_cache={})


@pytest.mark.parametrize(
    "spec",
    [{**THESIS, "slip": 0.2, "horizon": 5}, {"kind": "objectworld", "size": 8, "seed": 2},
     {"kind": "gridworld", "size": 6, "horizon": 5, "seed": 1}],
    ids=["coinworld-slip", "objectworld", "gridworld"],
)
def test_factored_and_per_state_backups_agree(spec):
    mdp = build_environment(spec)
    assert mdp.executed is not None
    plain = without_factored_form(mdp)
    fast, slow = mdp.tensors(torch.float64), plain.tensors(torch.float64)
    values = torch.randn(mdp.n_states, 3, dtype=torch.float64)
    flow = torch.rand(mdp.n_states, mdp.n_actions, 3, dtype=torch.float64)
    assert torch.allclose(fast.expected_next(values), slow.expected_next(values))
    assert torch.allclose(fast.propagate(flow), slow.propagate(flow))
    a, b = solve_environment(mdp=mdp), solve_environment(mdp=plain)
    assert a.optimal_return == pytest.approx(b.optimal_return)
    assert a.least_ideal_return == pytest.approx(b.least_ideal_return)
    assert len(a.ties) == len(b.ties)


def test_outcomes_reaching_the_same_state_share_a_slot():
    # Two actions, three outcome entries of which two reach state 1 (rewards 2 and 4).
    mdp = TabularMDP.from_outcomes(
        next_states=np.array([[[1, 1, 2], [0, 0, 0]], [[1, 1, 1], [1, 1, 1]], [[2, 2, 2], [2, 2, 2]]]),
        probabilities=np.array([[[0.25, 0.25, 0.5], [1, 0, 0]], [[1, 0, 0], [1, 0, 0]], [[0, 0, 0], [0, 0, 0]]]),
        rewards=np.array([[[2, 4, 1], [0, 0, 0]], [[0, 0, 0], [0, 0, 0]], [[0, 0, 0], [0, 0, 0]]]),
        features=np.eye(3, dtype=np.float32), start=np.array([1.0, 0, 0]),
        terminal=np.array([False, False, True]), goal=np.array([False, False, True]),
        horizon=2, discount=1.0, action_names=("a", "b"),
    ).validate()
    succ, probs, rewards = mdp.successors[0], mdp.probabilities[0, 0], mdp.rewards[0, 0]
    to_one = succ == 1
    assert probs[to_one].sum() == pytest.approx(0.5)
    assert rewards[to_one & (probs > 0)][0] == pytest.approx(3.0)  # probability-weighted mean
    assert set(succ[probs > 0].tolist()) == {1, 2}


@pytest.mark.parametrize("spec", [THESIS, {"kind": "gridworld", "size": 5, "seed": 0}], ids=["finite", "infinite"])
def test_log_likelihood_terms_read_the_soft_policy(spec):
    mdp = build_environment(spec)
    reward = torch.randn(mdp.n_states, 2, dtype=torch.float64)
    soft = soft_value_iteration(mdp=mdp, state_reward=reward)
    rng = np.random.default_rng(0)
    n = 40
    steps = torch.as_tensor(rng.integers(0, len(soft.log_policies), n))
    live = np.flatnonzero(~mdp.terminal)
    states = torch.as_tensor(rng.choice(live, n))
    actions = torch.as_tensor(rng.integers(0, mdp.n_actions, n))
    columns = torch.as_tensor(rng.integers(0, 2, n))
    terms = log_likelihood_terms(
        mdp=mdp, solution=soft, state_reward=reward, steps=steps, states=states, actions=actions, columns=columns
    )
    expected = torch.stack([soft.log_policies[t][s, a, c] for t, s, a, c in zip(steps, states, actions, columns)])
    assert torch.allclose(terms, expected, atol=1e-9)
