"""Rewards from pairwise comparisons: the Bradley–Terry loss by hand, ties as 0.5, the random-
answer bound, the ensemble's disagreement, batching, and recovery of π* from true labels."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
import torch

from prefeval.comparisons import (
    Comparison,
    ComparisonConfig,
    ComparisonSet,
    _answers,
    cross_entropy,
    learn_from_comparisons,
    preference_probability,
    return_differences,
)
from prefeval.demonstrations import Trajectory, parse_demonstration_sets, resolve_batch
from prefeval.environments import build_environment, load_environment
from prefeval.errors import ConfigError
from prefeval.planning import arrival_reward, evaluate_policy, value_iteration

TWO_WAYS = {  # from 0, "a" arrives in 1 and "b" in 2; both end there
    "kind": "tabular", "name": "two-ways", "n_states": 3, "actions": ["a", "b"],
    "transitions": [[0, "a", 1, 1.0, 1.0], [0, "b", 2, 1.0, 0.0]],
    "terminal": [1, 2], "start": 0, "horizon": 1,
}


def trajectory(*states: int) -> Trajectory:
    return Trajectory(states=np.array(states), actions=np.zeros(len(states) - 1, dtype=np.int64))


def one_answer(preferred: str) -> list[ComparisonSet]:
    return [
        ComparisonSet(
            participant="p", comparisons=(Comparison(a=trajectory(0, 1), b=trajectory(0, 2), preferred=preferred),)
        )
    ]


@pytest.mark.parametrize("epsilon", [0.0, 0.1])
def test_bradley_terry_loss_and_gradient_by_hand(epsilon):
    mdp = build_environment(TWO_WAYS)
    config = ComparisonConfig(ensemble=1, bootstrap=False, random_answer_rate=epsilon)
    answers = _answers(mdp, one_answer("a"), config, torch.float64)
    reward = torch.tensor([[0.3], [1.2], [-0.4]], dtype=torch.float64, requires_grad=True)
    difference = return_differences(reward, answers, 1)
    probability = preference_probability(difference, random_answer_rate=epsilon)
    loss = cross_entropy(probability, answers.label).sum()
    loss.backward()
    delta = 1.2 - (-0.4)
    sigma = 1 / (1 + np.exp(-delta))
    p = (1 - epsilon) * sigma + epsilon / 2
    assert float(difference.detach()) == pytest.approx(delta)
    assert loss.item() == pytest.approx(-np.log(p))
    slope = -(1 - epsilon) * sigma * (1 - sigma) / p  # d(−log P)/dΔ
    assert reward.grad[:, 0].tolist() == pytest.approx([0.0, slope, -slope])


def test_equal_is_a_label_of_one_half():
    mdp = build_environment(TWO_WAYS)
    answers = _answers(mdp, one_answer("equal"), ComparisonConfig(ensemble=1, bootstrap=False), torch.float64)
    assert float(answers.label) == 0.5 and not bool(answers.strict)
    # The loss of a tie is lowest where the two returns are equal, and symmetric around it.
    deltas = torch.linspace(-3, 3, 61, dtype=torch.float64)
    losses = cross_entropy(preference_probability(deltas[:, None], random_answer_rate=0.1), answers.label)[:, 0]
    assert int(losses.argmin()) == 30
    assert torch.allclose(losses, losses.flip(0))


def test_random_answer_rate_bounds_the_probabilities():
    huge = torch.tensor([-1e6, -50.0, 0.0, 50.0, 1e6], dtype=torch.float64)
    probability = preference_probability(huge, random_answer_rate=0.1)
    assert float(probability.min()) == pytest.approx(0.05) and float(probability.max()) == pytest.approx(0.95)
    # Hence a wrong answer costs at most −log(0.05), whatever R̂ says.
    assert float(cross_entropy(probability, torch.tensor([0.0])).max()) == pytest.approx(-np.log(0.05))


def test_config_errors_name_the_key():
    for bad, key in (({"ensemble": 0}, "ensemble"), ({"random_answer_rate": 1.0}, "random_answer_rate"),
                     ({"learning_rate": 1e308}, "learning_rate"), ({"iterations": 0}, "iterations")):
        with pytest.raises(ConfigError, match=key):
            ComparisonConfig.from_dict(bad)


@pytest.fixture(scope="module")
def thesis():
    mdp = load_environment("examples/thesis/environment.yaml")
    actions = ["Up", "Down", "Left", "Right", "Stay"]
    raw = parse_demonstration_sets(
        [
            {
                "participant": "all",
                "trajectories": [{"actions": list(seq)} for seq in itertools.product(actions, repeat=4)],
            }
        ]
    )
    (every,) = resolve_batch(mdp=mdp, raw_sets=raw, pad_with_stay=True)
    returns = every.true_returns(mdp)
    # A pool as a study draws it (rollouts of π*, π̃ and random policies): every sequence that
    # completes the task (12 of 625) and 20 random others. Uniform pairs of all 625 would
    # rarely show a completing trajectory, and nothing could teach that completing pays.
    rng = np.random.default_rng(0)
    completing = np.flatnonzero(returns > 100)
    others = rng.choice(np.flatnonzero(returns <= 100), size=20, replace=False)
    pool = np.concatenate([completing, others])
    return mdp, [every.trajectories[i] for i in pool], returns[pool]


def true_labelled(thesis, n: int, seed: int, participant: str = "p") -> ComparisonSet:
    _mdp, trajectories, returns = thesis
    rng = np.random.default_rng(seed)
    comparisons = []
    for _ in range(n):
        i, j = rng.choice(len(trajectories), size=2, replace=False)
        preferred = "equal" if abs(returns[i] - returns[j]) < 1e-9 else ("a" if returns[i] > returns[j] else "b")
        comparisons.append(Comparison(a=trajectories[i], b=trajectories[j], preferred=preferred))
    return ComparisonSet(participant=participant, comparisons=tuple(comparisons))


def alpha_of(mdp, reward: np.ndarray) -> float:
    actions = value_iteration(mdp=mdp, expected_reward=arrival_reward(mdp, torch.as_tensor(reward)[:, None])).actions
    return float(evaluate_policy(mdp=mdp, actions=actions)[0]) / 150.0


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_sixty_true_comparisons_on_the_thesis_sample_give_an_optimal_policy(thesis, seed):
    mdp = thesis[0]
    (result,) = learn_from_comparisons(mdp=mdp, comparison_sets=[true_labelled(thesis, 60, seed=seed)])
    assert alpha_of(mdp, result.learned_reward) == pytest.approx(1.0)
    assert result.accuracy > 0.9 and result.loss[-1] < result.loss[0]
    assert result.member_rewards.shape == (5, mdp.n_states)
    # Each member scaled to unit spread, not centred (a constant per step would change π̂).
    assert np.allclose(result.member_rewards.std(axis=1), 1.0, atol=1e-9)
    assert not np.allclose(result.member_rewards.mean(axis=1), 0, atol=1e-3)


def test_disagreement_falls_as_comparisons_grow(thesis):
    mdp = thesis[0]
    few, many = learn_from_comparisons(
        mdp=mdp, comparison_sets=[true_labelled(thesis, 10, seed=1, participant="few"),
                                  true_labelled(thesis, 160, seed=1, participant="many")],
    )
    assert many.disagreement < few.disagreement


def test_batched_equals_one_at_a_time(thesis):
    mdp = thesis[0]
    config = ComparisonConfig(iterations=40)
    sets = [true_labelled(thesis, 20, seed=s, participant=f"p{s}") for s in range(3)]
    together = learn_from_comparisons(mdp=mdp, comparison_sets=sets, config=config, dtype=torch.float64)
    for comparison_set, batched in zip(sets, together):
        (alone,) = learn_from_comparisons(mdp=mdp, comparison_sets=[comparison_set], config=config, dtype=torch.float64)
        assert np.allclose(alone.learned_reward, batched.learned_reward, atol=1e-8)
        assert alone.loss == pytest.approx(batched.loss, rel=1e-9)
