"""The fast construction of large coin worlds gives the MDP the generic construction gives."""

from __future__ import annotations

import numpy as np
import pytest

from prefeval.environments import build_environment
from prefeval.mdp import ExecutedActions, TabularMDP

from .test_coinworld import THESIS

WORLDS = [
    THESIS,
    {**THESIS, "slip": 0.3, "horizon": 6},
    {"kind": "coinworld", "grid": ["Q.#D", "NB.Q", "#D.N"], "coins": {"Q": 25, "D": 10, "N": 5},
     "n_coins": 3, "horizon": 9, "slip": 0.1, "stay_penalty": -2},
]


def generic_construction(cls, *, successors, rewards, mix, terminal, **fields):
    """from_executed_actions as it was: the mix as [S, A, E] outcome lists, through from_outcomes."""
    probabilities = np.broadcast_to(mix[None], (len(successors), *mix.shape)).copy()
    probabilities[terminal] = 0.0
    return TabularMDP.from_outcomes(
        next_states=successors, probabilities=probabilities, rewards=np.asarray(rewards)[:, None, :],
        terminal=terminal, executed=ExecutedActions(successors=np.asarray(successors, dtype=np.int64), mix=mix),
        **fields,
    )


@pytest.mark.parametrize("spec", WORLDS)
def test_executed_action_construction_matches_the_generic_one(monkeypatch, spec):
    fast = build_environment(spec)
    monkeypatch.setattr(TabularMDP, "from_executed_actions", classmethod(generic_construction))
    generic = build_environment(spec)
    assert fast.executed is not None and fast.n_states == generic.n_states
    np.testing.assert_array_equal(fast.successors, generic.successors)
    np.testing.assert_array_equal(fast.probabilities, generic.probabilities)
    np.testing.assert_array_equal(fast.rewards, generic.rewards)
    np.testing.assert_array_equal(fast.executed.successors, generic.executed.successors)
    assert (fast.successors != np.arange(fast.n_states)[:, None]).any()  # not a vacuous world


@pytest.mark.parametrize("spec", WORLDS)
def test_the_search_with_a_table_finds_the_states_the_sorted_search_finds(monkeypatch, spec):
    from prefeval.environments import coinworld

    parsed = coinworld.CoinWorldSpec.from_dict(spec)
    *_, with_table, horizon = coinworld._enumerate(parsed, coinworld.DEFAULT_MAX_STATES)
    monkeypatch.setattr(coinworld, "DENSE_CODES", 0)
    *_, sorted_search, sorted_horizon = coinworld._enumerate(parsed, coinworld.DEFAULT_MAX_STATES)
    np.testing.assert_array_equal(with_table, sorted_search)
    assert horizon == sorted_horizon and len(with_table) > 10


def test_the_search_without_a_horizon_stops_at_the_first_finish(monkeypatch):
    from prefeval.environments import coinworld

    for dense in (coinworld.DENSE_CODES, 0):
        monkeypatch.setattr(coinworld, "DENSE_CODES", dense)
        assert build_environment({**THESIS, "horizon": None}).horizon == 4  # the thesis's fewest steps


@pytest.mark.parametrize("spec", WORLDS)
def test_the_compiled_construction_of_large_worlds_gives_the_same_arrays(spec):
    from prefeval.environments import coinworld
    from prefeval.kernels import executed_slots

    mdp = build_environment(spec)
    assert mdp.executed is not None and mdp.n_states * 5 < 1 << 18  # built by the numpy construction
    parsed = coinworld.CoinWorldSpec.from_dict(spec)
    layout, codes, n_coins, states, _ = coinworld._enumerate(parsed, coinworld.DEFAULT_MAX_STATES)
    _, rewards = coinworld._successor_codes(layout, parsed, n_coins, codes, states)  # what the builder passes
    successors, probabilities, slot_rewards = executed_slots(
        mdp.executed.successors, rewards, mdp.executed.mix, mdp.terminal
    )
    np.testing.assert_array_equal(successors, mdp.successors)
    np.testing.assert_array_equal(probabilities, mdp.probabilities)
    np.testing.assert_array_equal(slot_rewards, mdp.rewards)
