"""Rewards on states, actions and transitions (``reward_inputs``): the MaxEnt gradient, soft
value iteration, π̂ where only an action reward can say what the teacher did, Bradley–Terry
returns, and comparisons whose episodes have different lengths."""

from __future__ import annotations

import itertools
from dataclasses import replace

import numpy as np
import pytest
import torch

from prefeval import irl
from prefeval.comparisons import ComparisonConfig, ComparisonSet, normalised_members
from prefeval.demonstrations import Comparison, DemonstrationSet, Trajectory
from prefeval.environments import build_environment
from prefeval.errors import ConfigError
from prefeval.evaluation import EvaluationConfig, evaluate
from prefeval.planning import soft_value_iteration
from prefeval.rewards import (
    REWARD_INPUTS,
    action_reward,
    expected_reward,
    network_inputs,
    reward_shape,
    slot_reward,
    step_entries,
)

# A stochastic world whose every random outcome has probability 1/2, so a demonstration set can
# list each outcome of a fixed plan exactly as often as it happens: "go" from 0 reaches 1 or 2;
# from 1 and 2 "go" reaches the terminal 3 or goes back to 0; "wait" stays (a bump).
HALVES = {
    "kind": "tabular", "name": "halves", "n_states": 4, "actions": ["wait", "go"],
    "transitions": [
        [0, "wait", 0, 1.0, -1.0], [0, "go", 1, 0.5, 0.0], [0, "go", 2, 0.5, 1.0],
        [1, "wait", 1, 1.0, -1.0], [1, "go", 3, 0.5, 5.0], [1, "go", 0, 0.5, 0.0],
        [2, "wait", 2, 1.0, -1.0], [2, "go", 3, 0.5, 5.0], [2, "go", 0, 0.5, 0.0],
    ],
    "features": [[0.0, 1.0], [1.0, 0.5], [1.0, -0.5], [2.0, 0.0]],
    "terminal": [3], "start": 0, "horizon": 3,
}


def halves(horizon):
    spec = dict(HALVES, horizon=horizon)
    if horizon is None:
        spec["discount"] = 0.8
    return build_environment(spec)


def every_outcome(mdp, plan, n_steps):
    """Every trajectory of the deterministic ``plan`` (state -> action) for ``n_steps`` steps or
    until a terminal state, each listed as often as its probability says (counts in 1/2^n_steps)."""
    trajectories = [([0], [], 1)]  # (states, actions, count)
    for _ in range(n_steps):
        grown = []
        for states, actions, count in trajectories:
            s = states[-1]
            if mdp.terminal[s]:
                grown.append((states, actions, 2 * count))
                continue
            a = plan[s]
            for u, p in enumerate(mdp.probabilities[s, a]):
                if p > 0:
                    grown.append(([*states, int(mdp.successors[s, u])], [*actions, a], round(2 * p * count)))
        trajectories = grown
    return [Trajectory(np.array(s), np.array(a)) for s, a, count in trajectories for _ in range(count)]


def random_reward(mdp, kind, seed, columns=1):
    return torch.as_tensor(np.random.default_rng(seed).normal(size=(*reward_shape(mdp, kind), columns)))


def gradient_and_finite_differences(mdp, demos, kind, seed):
    """(the step IRL takes as ∂NLL/∂r, the NLL's central differences, entry by entry) at a
    random reward of ``kind``, for one participant's tensors ``demos``."""
    tolerance = 1e-13

    def nll(reward):
        state, acting = irl._planning_rewards(mdp, reward, kind)
        soft = soft_value_iteration(mdp=mdp, state_reward=state, action_reward=acting, tolerance=tolerance)
        return irl._negative_log_likelihood(mdp, soft, state, demos, 1, acting=acting), soft

    reward = random_reward(mdp, kind, seed=seed)
    _, soft = nll(reward)
    gradient = -irl._reward_gradient(mdp, soft, demos, 1, kind)
    assert gradient.shape == reward.shape
    numeric = torch.zeros_like(reward)
    eps = 1e-6
    for index in itertools.product(*(range(n) for n in reward.shape)):
        bump = torch.zeros_like(reward)
        bump[index] = eps
        numeric[index] = (nll(reward + bump)[0] - nll(reward - bump)[0]) / (2 * eps)
    return gradient, numeric, soft


@pytest.mark.parametrize("kind", REWARD_INPUTS)
@pytest.mark.parametrize("horizon", [3, None])
def test_gradient_matches_finite_differences(kind, horizon):
    """The step IRL takes is the gradient of the demonstrations' log-likelihood, on a stochastic
    world, with a discount and with a finite horizon for a set that lists every outcome of the
    demonstrator's plan as often as it happens (where the thesis's μ_D − E[μ] is it too)."""
    mdp = halves(horizon)
    plan = {0: 1, 1: 1, 2: 0}
    if horizon is None:
        trajectories = [Trajectory(np.array([0, 1, 0, 2, 2]), np.array([1, 1, 1, 0])),
                        Trajectory(np.array([0, 2, 3]), np.array([1, 1]))]
    else:
        trajectories = every_outcome(mdp, plan, horizon)
    demo = DemonstrationSet("p", tuple(trajectories))
    demos = irl._demos_as_tensors(mdp, [demo], torch.float64, propagation_tolerance=1e-13, reward_inputs=kind)
    gradient, numeric, _ = gradient_and_finite_differences(mdp, demos, kind, seed=3)
    assert torch.allclose(gradient, numeric, atol=1e-7), (gradient - numeric).abs().max()
    assert numeric.abs().max() > 1e-2  # not vacuous


@pytest.mark.parametrize("kind", REWARD_INPUTS)
def test_finite_horizon_gradient_is_exact_for_an_unlucky_set(kind):
    """Three trajectories whose slips are not the world's odds (two of three "go"s from 1 and 2
    fall back to 0): the step is still the gradient of the log-likelihood, by finite differences.
    The thesis's μ_D − E[μ] is the gradient only in expectation over the outcomes: not here."""
    mdp = halves(3)
    demo = DemonstrationSet("p", (
        Trajectory(np.array([0, 1, 0, 2]), np.array([1, 1, 1])),
        Trajectory(np.array([0, 2, 0, 1]), np.array([1, 1, 1])),
        Trajectory(np.array([0, 1, 3]), np.array([1, 1])),
    ))
    demos = irl._demos_as_tensors(mdp, [demo], torch.float64, propagation_tolerance=1e-13, reward_inputs=kind)
    assert demos.injections is not None
    gradient, numeric, soft = gradient_and_finite_differences(mdp, demos, kind, seed=5)
    assert torch.allclose(gradient, numeric, atol=1e-7), (gradient - numeric).abs().max()
    # Without the slips' correction: the thesis's step, off by more than the tolerance.
    thesis = replace(demos, injections=None, expected_arrival_correction=None)
    old = -irl._reward_gradient(mdp, soft, thesis, 1, kind)
    assert (old - numeric).abs().max() > 1e-2


def test_a_deterministic_world_keeps_the_thesis_step():
    """No slip: nothing is added, so the step is μ_D − E[μ] bit for bit (the thesis's line 7)."""
    mdp = build_environment({"kind": "gridworld", "size": 4, "slip": 0.0, "seed": 3, "horizon": 4})
    demo = DemonstrationSet("p", (Trajectory(np.array([0, 1, 5, 6, 10]), np.array([3, 1, 3, 1])),))
    demos = irl._demos_as_tensors(mdp, [demo], torch.float64)
    assert demos.injections is None and demos.expected_arrival_correction is None


def paid(kind, reward, s, a, u, s2):
    """What a step s -a-> s2 (slot u) is paid under a reward of ``kind``."""
    if kind == "state":
        return reward[s2]
    return reward[s, a] if kind == "state_action" else reward[s, a, u]


def brute_soft_values(mdp, kind, reward, n_steps):
    """Soft value iteration written out state by state, action by action, outcome by outcome."""
    S, A, U = mdp.probabilities.shape
    values = np.zeros(S)
    history = [values]
    for _ in range(n_steps):
        q = np.zeros((S, A))
        for s, a in itertools.product(range(S), range(A)):
            for u in range(U):
                p, s2 = mdp.probabilities[s, a, u], mdp.successors[s, u]
                q[s, a] += p * (paid(kind, reward, s, a, u, s2) + mdp.discount * values[s2])
        new = np.log(np.exp(q).sum(axis=1))
        new[mdp.terminal] = 0.0
        values = new
        history.append(values)
    return history, q


@pytest.mark.parametrize("kind", REWARD_INPUTS)
@pytest.mark.parametrize("horizon", [3, None])
def test_soft_value_iteration_matches_a_brute_force(kind, horizon):
    mdp = halves(horizon)
    reward = random_reward(mdp, kind, seed=5)
    state, acting = irl._planning_rewards(mdp, reward, kind)
    soft = soft_value_iteration(mdp=mdp, state_reward=state, action_reward=acting, tolerance=1e-13)
    n_steps = horizon if horizon is not None else 400
    history, q = brute_soft_values(mdp, kind, reward[..., 0].numpy(), n_steps)
    assert np.allclose(soft.values[:, 0].numpy(), history[-1], atol=1e-9)
    if horizon is None:  # the stationary policy: softmax of the brute force's converged Q
        policy = np.exp(q - history[-1][:, None])
        live = ~mdp.terminal
        assert np.allclose(soft.policies[0][live, :, 0].numpy(), policy[live], atol=1e-9)
    else:
        for t in range(horizon):
            assert np.allclose(soft.step_values[t, :, 0].numpy(), history[horizon - t], atol=1e-12)


@pytest.mark.parametrize("kind", REWARD_INPUTS)
def test_expected_reward_of_each_shape(kind):
    """The planner's r̄ [S, A, B] and the sampled per-slot reward agree: Σ_u T · slot = r̄."""
    mdp = halves(3)
    reward = random_reward(mdp, kind, seed=7, columns=2)
    expected = expected_reward(mdp=mdp, reward=reward)
    assert expected.shape == (mdp.n_states, mdp.n_actions, 2)
    for b in range(2):
        slots = slot_reward(mdp=mdp, reward=reward[..., b].numpy())
        assert np.allclose((mdp.probabilities * slots).sum(-1), expected[..., b].numpy())
    assert np.all(expected[mdp.terminal].numpy() == 0)  # terminal states do not act
    if kind != "state":
        assert torch.equal(action_reward(mdp=mdp, reward=reward), expected)


def test_network_inputs_rows_follow_the_reward_array():
    mdp = halves(3)
    features = torch.as_tensor(mdp.features, dtype=torch.float64)
    assert torch.equal(network_inputs(mdp=mdp, state_features=features, reward_inputs="state"), features)
    pairs = network_inputs(mdp=mdp, state_features=features, reward_inputs="state_action")
    assert pairs.shape == (mdp.n_states * mdp.n_actions, mdp.n_features + mdp.n_actions)
    S, A, U = mdp.probabilities.shape
    outcomes = network_inputs(mdp=mdp, state_features=features, reward_inputs="transition").view(S, A, U, -1)
    for s, a, u in itertools.product(range(S), range(A), range(U)):
        row = pairs[s * A + a]
        assert torch.equal(row[: mdp.n_features], features[s]) and row[mdp.n_features + a] == 1 and row.sum() == (
            features[s].sum() + 1
        )
        assert torch.equal(outcomes[s, a, u], torch.cat([row, features[mdp.successors[s, u]]]))


# -- where only r(s, a) can say what the teacher did -------------------------------------------
# Two cells side by side, no terminal: moving to the other cell earns 1, Stay or a move into the
# wall earns 0. A state reward pays the same for arriving in a cell by a move and by a bump, so
# its greedy policy can never alternate (both cells reach both cells); the teacher alternates.
SHUTTLE = {
    "kind": "tabular", "name": "shuttle", "n_states": 2, "actions": ["Stay", "Left", "Right"],
    "transitions": [
        [0, "Stay", 0, 1.0, 0.0], [0, "Left", 0, 1.0, 0.0], [0, "Right", 1, 1.0, 1.0],
        [1, "Stay", 1, 1.0, 0.0], [1, "Left", 0, 1.0, 1.0], [1, "Right", 1, 1.0, 0.0],
    ],
    "features": [[0.0], [1.0]], "start": 0, "horizon": 4,
}


@pytest.mark.parametrize("hidden_sizes", [[16], [32, 32]])
def test_only_an_action_reward_recovers_a_teacher_that_never_bumps(hidden_sizes):
    """(Linear MaxEnt's r(s, a) = w·f(s) + c_a has no state-action interaction: it cannot say
    "Right in 0, Left in 1" either; a hidden layer can.)"""
    mdp = build_environment(SHUTTLE)
    teacher = DemonstrationSet("p", (Trajectory(np.array([0, 1, 0, 1, 0]), np.array([2, 1, 2, 1])),))
    alphas = {}
    for kind in REWARD_INPUTS:
        config = EvaluationConfig.from_dict({"reward_inputs": kind, "irl": {"hidden_sizes": hidden_sizes}})
        (e,) = evaluate(mdp=mdp, demonstrations=[teacher], config=config)
        assert e.reward_inputs == kind and e.learned_reward.shape == reward_shape(mdp, kind)
        alphas[kind] = e.alpha
        if kind != "state":
            assert e.learned_actions == ["Right", "Left", "Right", "Left"]
    assert alphas["state_action"] == alphas["transition"] == 1.0
    # The brute force: every deterministic time-indexed policy of a state reward either stays
    # or bumps once it prefers a cell; the best that never alternates twice earns at most 2 of 4.
    assert alphas["state"] <= 0.5


@pytest.mark.parametrize("kind", ["state_action", "transition"])
def test_learner_both_takes_action_rewards(kind):
    """Demonstrations and answers on one r(s, a): the demonstration term's gradient has the
    reward's shape, and the teacher who never bumps is recovered."""
    mdp = build_environment(SHUTTLE)
    shuttle = Trajectory(np.array([0, 1, 0, 1, 0]), np.array([2, 1, 2, 1]))
    bumps = Trajectory(np.array([0, 1, 1, 1, 1]), np.array([2, 0, 2, 0]))
    teacher = DemonstrationSet("p", (shuttle,), comparisons=(Comparison(shuttle, bumps, "a"),))
    config = EvaluationConfig.from_dict({"learner": "both", "reward_inputs": kind})
    (e,) = evaluate(mdp=mdp, demonstrations=[teacher], config=config)
    assert e.learned_reward.shape == reward_shape(mdp, kind) and e.member_rewards.shape[1:] == reward_shape(mdp, kind)
    assert e.learned_actions == ["Right", "Left", "Right", "Left"] and e.alpha == 1.0
    assert e.training_curve.visitation_gap and e.training_curve.comparison_loss


def test_reward_inputs_is_a_study_setting():
    # Always written: a stored configuration without it is one from before (migration 0006).
    assert EvaluationConfig().to_dict()["reward_inputs"] == "state"
    config = EvaluationConfig.from_dict({"reward_inputs": "transition"})
    assert config.reward_inputs == "transition" and config.to_dict()["reward_inputs"] == "transition"
    assert EvaluationConfig.from_dict(config.to_dict()) == config
    with pytest.raises(ConfigError, match="'reward_inputs' must be one of state, state_action, transition"):
        EvaluationConfig.from_dict({"reward_inputs": "actions"})


# -- Bradley–Terry under action rewards --------------------------------------------------------
@pytest.mark.parametrize("kind", REWARD_INPUTS)
def test_bradley_terry_returns_sum_the_steps(kind):
    """Σ R̂(a) − Σ R̂(b) as the learner computes it, against the steps summed by hand."""
    from prefeval.comparisons import _answers, return_differences

    mdp = halves(None)
    a = Trajectory(np.array([0, 2, 0, 1, 3]), np.array([1, 1, 1, 1]))
    b = Trajectory(np.array([0, 0, 1]), np.array([0, 1]))
    answers = _answers(mdp, [ComparisonSet("p", (Comparison(a, b, "a"),))], ComparisonConfig(bootstrap=False,
                       ensemble=1), torch.float64, kind)
    reward = random_reward(mdp, kind, seed=11)[..., 0]

    def by_hand(trajectory):
        total = 0.0
        for t, (s, act, s2) in enumerate(zip(trajectory.states[:-1], trajectory.actions, trajectory.states[1:])):
            u = next(u for u in range(mdp.successors.shape[1])
                     if mdp.successors[s, u] == s2 and mdp.probabilities[s, act, u] > 0)
            total += mdp.discount**t * float(paid(kind, reward, s, act, u, s2))
        return total

    difference = return_differences(reward.reshape(-1, 1), answers, 1)
    assert float(difference[0, 0]) == pytest.approx(by_hand(a) - by_hand(b), abs=1e-12)
    assert by_hand(a) != pytest.approx(by_hand(b))
    entries = step_entries(mdp=mdp, states=a.states, actions=a.actions, reward_inputs=kind)
    assert len(entries) == len(a)


# -- comparisons: normalising a member must not change its π̂ -----------------------------------
# A corridor 0-1-2 with the goal 3 behind 2 and a horizon of 5: the episode ends when the goal is
# reached, at step 3 or later, or runs all 5 steps: episodes have different lengths.
CORRIDOR = {
    "kind": "tabular", "name": "corridor", "n_states": 4, "actions": ["Stay", "Back", "On"],
    "transitions": [
        [0, "Stay", 0, 1.0, -1.0], [0, "Back", 0, 1.0, -1.0], [0, "On", 1, 1.0, 0.0],
        [1, "Stay", 1, 1.0, -1.0], [1, "Back", 0, 1.0, 0.0], [1, "On", 2, 1.0, 0.0],
        [2, "Stay", 2, 1.0, -1.0], [2, "Back", 1, 1.0, 0.0], [2, "On", 3, 1.0, 10.0],
    ],
    "terminal": [3], "start": 0, "horizon": 5,
}
# The same corridor with R a state reward: every arrival in 0-2 costs 1 (a bump as much as a
# move), arriving at the goal pays 10; the sooner the better.
ARRIVALS = dict(CORRIDOR, name="arrivals", transitions=[
    [s, a, s2, 1.0, 10.0 if s2 == 3 else -1.0]
    for s in range(3) for a, s2 in (("Stay", s), ("Back", max(s - 1, 0)), ("On", s + 1))
])


def greedy_plan(mdp, reward):
    """Brute force: (the states visited, their return under R) of the best action sequence from
    the start under a learned ``reward`` of any shape, every sequence enumerated, ties to the
    first in index order."""
    best, best_value = None, -np.inf
    slots = slot_reward(mdp=mdp, reward=reward)
    for plan in itertools.product(range(mdp.n_actions), repeat=mdp.horizon):
        s, value, true, states = 0, 0.0, 0.0, [0]
        for a in plan:
            if mdp.terminal[s]:
                break
            u = int(np.argmax(mdp.probabilities[s, a]))
            value += slots[s, a, u]
            true += mdp.rewards[s, a, u]
            s = int(mdp.successors[s, u])
            states.append(s)
        if value > best_value + 1e-9:
            best, best_value = (tuple(states), true), value
    return best


def test_member_normalisation_keeps_each_members_policy():
    mdp = build_environment(CORRIDOR)
    raw = torch.as_tensor(np.random.default_rng(0).normal(size=(mdp.n_states, 1, 40)) - 0.5)
    normalised = normalised_members(raw)
    assert torch.allclose(normalised.std(dim=0, unbiased=False), torch.ones(1, 40, dtype=torch.float64))
    kept = [greedy_plan(mdp, raw[:, 0, k].numpy()) for k in range(40)]
    assert kept == [greedy_plan(mdp, normalised[:, 0, k].numpy()) for k in range(40)]
    assert len({len(states) for states, _ in kept}) > 1  # members whose episodes end at different steps
    centred = raw - raw.mean(dim=0, keepdim=True)  # what the ensemble did before: it changes π̂
    changed = sum(a != greedy_plan(mdp, centred[:, 0, k].numpy()) for k, a in enumerate(kept))
    assert changed > 0


@pytest.mark.parametrize(("world", "kind"), [
    ("arrivals", "state"), ("corridor", "state"), ("corridor", "state_action"), ("corridor", "transition"),
])
def test_optimal_comparers_recover_the_optimum_with_unequal_lengths(world, kind):
    """Five comparers who answer by R, on pairs of every length (the goal ends an episode at
    step 3, 4 or 5, or never): α is the brute force's (its optimum under R̂, scored under R),
    and 1 for each wherever R̂ can hold R: a state reward where R is one, r(s, a) and r(s, a, s′)
    where a Stay costs and a move does not."""
    mdp = build_environment({"arrivals": ARRIVALS, "corridor": CORRIDOR}[world])
    plans = list(itertools.product(range(mdp.n_actions), repeat=mdp.horizon))
    rng = np.random.default_rng(0)

    def rollout(plan):
        states, actions = [0], []
        for a in plan:
            if mdp.terminal[states[-1]]:
                break
            actions.append(a)
            states.append(int(mdp.successors[states[-1], int(np.argmax(mdp.probabilities[states[-1], a]))]))
        return Trajectory(np.array(states), np.array(actions))

    from prefeval.demonstrations import true_return

    sets = []
    for p in range(5):
        comparisons = []
        for i, j in rng.integers(len(plans), size=(40, 2)):
            a, b = rollout(plans[i]), rollout(plans[j])
            ra, rb = true_return(mdp, a), true_return(mdp, b)
            comparisons.append(Comparison(a, b, "equal" if ra == rb else "a" if ra > rb else "b"))
        sets.append(DemonstrationSet(f"p{p}", (), comparisons=tuple(comparisons)))
    lengths = {len(c.a) for s in sets for c in s.comparisons}
    assert len(lengths) >= 3  # episodes of different lengths
    config = EvaluationConfig.from_dict({"learner": "comparisons", "reward_inputs": kind})
    evaluations = evaluate(mdp=mdp, demonstrations=sets, config=config)
    optimum = greedy_plan(mdp, mdp.tensors(torch.float64).expected_reward.numpy())[1]
    for e in evaluations:
        brute = greedy_plan(mdp, e.learned_reward)[1] / optimum
        assert e.alpha == pytest.approx(brute)
        assert e.member_rewards.shape == (5, *reward_shape(mdp, kind))
    alphas = [e.alpha for e in evaluations]
    if (world, kind) != ("corridor", "state"):
        assert alphas == pytest.approx([1.0] * 5)
