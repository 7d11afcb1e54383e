"""Deep MaxEnt IRL: the gradient, the visitation, batching, stopping, the losses."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from prefeval import irl
from prefeval.demonstrations import DemonstrationSet, Trajectory, parse_demonstration_sets, resolve_batch
from prefeval.environments import build_environment
from prefeval.errors import ConfigError, DivergenceError
from prefeval.irl import IRLConfig, learn_rewards
from prefeval.planning import expected_visitation, soft_value_iteration

from .test_coinworld import THESIS

THESIS_DEMOS = [
    {"participant": "adaptable", "trajectories": [{"actions": ["Down", "Up", "Right", "Left"]}]},
    {"participant": "unadaptable", "trajectories": [{"actions": ["Down", "Up", "Stay", "Stay"]}]},
    {"participant": "optimal", "trajectories": [{"actions": ["Up", "Down", "Right", "Left"]},
                                                {"actions": ["Right", "Left", "Up", "Down"]}]},
]


@pytest.fixture(scope="module")
def thesis():
    mdp = build_environment(THESIS)
    return mdp, resolve_batch(mdp=mdp, raw_sets=parse_demonstration_sets(THESIS_DEMOS))


def log_likelihood(mdp, reward, demo):
    """Σ_ζ Σ_t log π_t(a_t | s_t) under the soft-optimal policy of a state reward [S]."""
    soft = soft_value_iteration(mdp=mdp, state_reward=reward[:, None])
    total = 0.0
    for traj in demo.trajectories:
        for t, (s, a) in enumerate(zip(traj.states[:-1], traj.actions)):
            total = total + soft.log_policies[min(t, len(soft.log_policies) - 1)][s, a, 0]
    return total / len(demo.trajectories)


def closed_form_gradient(mdp, reward, demo):
    """μ_D − E[μ] (thesis Algorithm 2, line 7)."""
    soft = soft_value_iteration(mdp=mdp, state_reward=reward[:, None])
    start = torch.zeros(mdp.n_states, 1, dtype=torch.float64)
    for traj in demo.trajectories:
        start[traj.states[0], 0] += 1.0 / len(demo.trajectories)
    n_steps = mdp.horizon if mdp.finite_horizon else len(demo.trajectories[0])
    visitation = expected_visitation(mdp=mdp, policies=soft.policies, start=start, n_steps=n_steps)
    return torch.as_tensor(demo.arrival_visitation(mdp.n_states)) - visitation[:, 0]


@pytest.mark.parametrize("which", [0, 1, 2])
def test_maxent_gradient_matches_finite_differences_of_the_log_likelihood(thesis, which):
    mdp, sets = thesis
    demo = sets[which]
    reward = torch.as_tensor(np.random.default_rng(which).normal(size=mdp.n_states))
    gradient = closed_form_gradient(mdp, reward, demo)
    eps = 1e-6
    numeric = torch.zeros(mdp.n_states, dtype=torch.float64)
    for s in range(mdp.n_states):  # central differences, state by state
        bump = torch.zeros_like(reward)
        bump[s] = eps
        numeric[s] = (log_likelihood(mdp, reward + bump, demo) - log_likelihood(mdp, reward - bump, demo)) / (2 * eps)
    assert torch.allclose(gradient, numeric, atol=1e-6), (gradient - numeric).abs().max()
    assert gradient.abs().max() > 1e-3  # the check is not vacuous


def test_maxent_gradient_on_a_gridworld_with_two_trajectories():
    mdp = build_environment({"kind": "gridworld", "size": 4, "slip": 0.0, "seed": 3, "horizon": 4})
    demo = DemonstrationSet("p", (
        Trajectory(np.array([0, 1, 5, 6, 10]), np.array([3, 1, 3, 1])),
        Trajectory(np.array([0, 4, 4, 5, 9]), np.array([1, 4, 3, 1])),
    ))
    reward = torch.as_tensor(np.random.default_rng(1).normal(size=mdp.n_states))
    gradient = closed_form_gradient(mdp, reward, demo)
    eps = 1e-6
    numeric = torch.zeros(mdp.n_states, dtype=torch.float64)
    for s in range(mdp.n_states):
        bump = torch.zeros_like(reward)
        bump[s] = eps
        numeric[s] = (log_likelihood(mdp, reward + bump, demo) - log_likelihood(mdp, reward - bump, demo)) / (2 * eps)
    assert torch.allclose(gradient, numeric, atol=1e-6)
    assert gradient.sum().abs() < 1e-9  # both visitations hold one unit of mass per step


# A stochastic chain 0-1-2-3 with a terminal goal 4, no horizon: "right" moves on with 0.8 and
# stays with 0.2, "left" moves back with 0.9 and on with 0.1; from 3 "right" may end the episode.
CHAIN = {
    "kind": "tabular", "name": "chain", "n_states": 5, "actions": ["left", "right"],
    "transitions": [
        [0, "left", 0, 1.0, 0.0], [0, "right", 1, 0.8, 0.0], [0, "right", 0, 0.2, 0.0],
        [1, "left", 0, 0.9, 0.0], [1, "left", 2, 0.1, 0.0], [1, "right", 2, 0.8, 0.0], [1, "right", 1, 0.2, 0.0],
        [2, "left", 1, 0.9, 0.0], [2, "left", 3, 0.1, 0.0], [2, "right", 3, 0.8, 0.0], [2, "right", 2, 0.2, 0.0],
        [3, "left", 2, 0.9, 0.0], [3, "left", 4, 0.1, 0.0], [3, "right", 4, 0.8, 1.0], [3, "right", 3, 0.2, 0.0],
    ],
    "terminal": [4], "start": 0, "horizon": None, "discount": 0.8,
}

DISCOUNTED_CASES = {
    "gridworld": (
        {"kind": "gridworld", "size": 4, "slip": 0.0, "seed": 3},
        [[([0, 1, 5, 6, 10], [3, 1, 3, 1]), ([0, 4, 4, 5, 9], [1, 4, 3, 1])], [([15, 14, 10, 6], [2, 0, 0])]],
    ),
    "gridworld with slip": (
        {"kind": "gridworld", "size": 4, "slip": 0.3, "seed": 3},
        [[([0, 1, 5, 6, 10], [3, 1, 3, 1]), ([0, 4, 4, 5, 9], [1, 4, 3, 1])], [([15, 14, 10, 6], [2, 0, 0])]],
    ),
    "chain with a terminal state": (
        CHAIN,
        [[([0, 1, 2, 3, 4], [1, 1, 1, 1]), ([0, 0, 1, 1, 2, 3], [1, 1, 0, 1, 1])], [([2, 1, 1, 0], [0, 1, 0])]],
    ),
}


@pytest.mark.parametrize("case", sorted(DISCOUNTED_CASES))
def test_discounted_gradient_matches_finite_differences_of_the_logged_loss(case):
    """No horizon, γ < 1: the step IRL takes is minus the gradient of the NLL it logs."""
    spec, raw = DISCOUNTED_CASES[case]
    mdp = build_environment(spec)
    assert not mdp.finite_horizon and 0 < mdp.discount < 1
    sets = [
        DemonstrationSet(f"p{i}", tuple(Trajectory(np.array(s), np.array(a)) for s, a in trajectories))
        for i, trajectories in enumerate(raw)
    ]
    n_participants = len(sets)
    tolerance = 1e-13
    demos = irl._demos_as_tensors(mdp, sets, torch.float64, propagation_tolerance=tolerance)
    solve = lambda r: soft_value_iteration(mdp=mdp, state_reward=r, tolerance=tolerance)  # noqa: E731
    loss = lambda r: irl._negative_log_likelihood(mdp, solve(r), r, demos, n_participants)  # noqa: E731
    reward = torch.as_tensor(np.random.default_rng(1).normal(size=(mdp.n_states, n_participants)))
    soft = solve(reward)
    gradient = -irl._likelihood_gradient(mdp, soft, demos, n_participants)  # of the NLL
    eps = 1e-5
    numeric = torch.zeros_like(reward)
    for s in range(mdp.n_states):  # central differences, state by state, all participants at once
        bump = torch.zeros_like(reward)
        bump[s] = eps
        numeric[s] = (loss(reward + bump) - loss(reward - bump)) / (2 * eps)
    assert torch.allclose(gradient, numeric, rtol=1e-6, atol=1e-6), (gradient - numeric).abs().max()
    assert numeric.abs().max() > 1e-2  # the check is not vacuous

    # The thesis' μ_D − E[μ] (E[μ] undiscounted over the demonstration length) is not it here.
    old = irl._visitation(mdp, soft.policies, demos, n_participants) - demos.visitation
    assert (old - numeric).abs().max() > 1e-2
    cosine = (old * numeric).sum() / (old.norm() * numeric.norm())
    assert cosine < 0.99, cosine


def test_discounted_training_logs_the_exact_gradient_as_the_gap():
    mdp = build_environment({"kind": "gridworld", "size": 4, "slip": 0.3, "seed": 3})
    demo = DemonstrationSet("p", (Trajectory(np.array([0, 1, 5, 6, 10]), np.array([3, 1, 3, 1])),))
    config = IRLConfig(iterations=30, tolerance=0.0, dtype="float64", soft_tolerance=1e-12)
    (result,) = learn_rewards(mdp=mdp, demonstrations=[demo], config=config)
    # Iteration 1 is at the seeded initial network: recompute its gradient from scratch.
    features = irl.standardize(mdp.features, torch.float64)
    network = irl.BatchedRewardNetwork(
        n_participants=1, n_features=mdp.n_features, hidden_sizes=config.hidden_sizes, seed=config.seed,
        dtype=torch.float64,
    )
    with torch.no_grad():
        reward = network(features)
    demos = irl._demos_as_tensors(mdp, [demo], torch.float64, propagation_tolerance=1e-12)
    soft = soft_value_iteration(mdp=mdp, state_reward=reward, tolerance=1e-12)
    gradient = irl._likelihood_gradient(mdp, soft, demos, 1)
    assert result.curve.visitation_gap[0] == pytest.approx(float(gradient.abs().sum()) / 4, rel=1e-9)
    assert result.curve.loss[0] == pytest.approx(float(irl._negative_log_likelihood(mdp, soft, reward, demos, 1)[0]))
    assert result.curve.loss[-1] < result.curve.loss[0]


def test_discounted_propagation_is_truncated_by_the_tolerance():
    mdp = build_environment({"kind": "gridworld", "size": 4, "slip": 0.0, "seed": 0})
    demo = DemonstrationSet("p", (Trajectory(np.array([0, 1, 2]), np.array([3, 3])),))
    coarse = irl._demos_as_tensors(mdp, [demo], torch.float64, propagation_tolerance=1e-3)
    fine = irl._demos_as_tensors(mdp, [demo], torch.float64, propagation_tolerance=1e-12)
    assert 1 < coarse.propagation_steps < fine.propagation_steps
    policy = torch.rand(mdp.n_states, mdp.n_actions, 1, dtype=torch.float64)
    policy /= policy.sum(1, keepdim=True)
    exact = irl._discounted_propagation(mdp, policy, fine.signed_start, 2000)
    for demos, tolerance in ((coarse, 1e-3), (fine, 1e-12)):
        truncated = irl._discounted_propagation(mdp, policy, demos.signed_start, demos.propagation_steps)
        assert float((truncated - exact).abs().sum()) / 2 <= tolerance  # per step, 2 steps
    assert torch.allclose(fine.arrival, torch.as_tensor(demo.arrival_visitation(mdp.n_states))[:, None])
    # ρ = γ μ_D − (departures): each step carries γ − 1 of mass.
    assert float(fine.signed_start.sum()) == pytest.approx(2 * (mdp.discount - 1))


def test_visitation_sums_to_the_steps_taken():
    # No terminal states: every step's mass is 1, so E[μ] sums to the number of steps.
    mdp = build_environment({"kind": "gridworld", "size": 6, "horizon": 7, "seed": 0})
    reward = torch.randn(mdp.n_states, 2, dtype=torch.float64)
    soft = soft_value_iteration(mdp=mdp, state_reward=reward)
    start = torch.as_tensor(mdp.start)[:, None].repeat(1, 2)
    visitation = expected_visitation(mdp=mdp, policies=soft.policies, start=start, n_steps=7)
    assert torch.allclose(visitation.sum(0), torch.full((2,), 7.0, dtype=torch.float64))
    # Stopping a column early removes exactly its later steps.
    short = expected_visitation(
        mdp=mdp, policies=soft.policies, start=start, n_steps=7, active_steps=torch.tensor([3, 7])
    )
    assert torch.allclose(short.sum(0), torch.tensor([3.0, 7.0], dtype=torch.float64))


def test_visitation_matches_sampling_the_soft_policy(thesis):
    mdp, _ = thesis
    reward = torch.as_tensor(np.random.default_rng(5).normal(size=mdp.n_states))[:, None]
    soft = soft_value_iteration(mdp=mdp, state_reward=reward)
    start = torch.as_tensor(mdp.start)[:, None]
    visitation = expected_visitation(mdp=mdp, policies=soft.policies, start=start, n_steps=mdp.horizon)
    rng = np.random.default_rng(0)
    n = 40000
    counts = np.zeros(mdp.n_states)
    state = np.zeros(n, dtype=np.int64)
    alive = np.ones(n, dtype=bool)
    for t in range(mdp.horizon):  # all episodes at once
        alive &= ~mdp.terminal[state]  # thesis Algorithm 3, line 3: the goal's mass leaves
        policy = soft.policies[t][state, :, 0].numpy()
        action = (rng.random(n)[:, None] > np.cumsum(policy, axis=1)).sum(axis=1).clip(max=mdp.n_actions - 1)
        nxt = mdp.successors[state, np.argmax(mdp.probabilities[state, action], axis=1)]
        state = np.where(alive, nxt, state)
        np.add.at(counts, state[alive], 1)
    assert np.allclose(visitation[:, 0].numpy(), counts / n, atol=0.02)
    # Terminal states are counted on arrival, at most once per episode.
    assert visitation[torch.as_tensor(mdp.terminal), 0].sum() <= 1.0 + 1e-9


def test_batched_participants_learn_what_each_learns_alone(thesis):
    mdp, sets = thesis
    config = IRLConfig(iterations=25, tolerance=0.0, dtype="float64")  # float64: exact, not just close
    batched = learn_rewards(mdp=mdp, demonstrations=sets, config=config)
    for demo, together in zip(sets, batched):
        (alone,) = learn_rewards(mdp=mdp, demonstrations=[demo], config=config)
        assert together.participant == alone.participant == demo.participant
        assert np.allclose(together.learned_reward, alone.learned_reward, rtol=1e-9, atol=1e-9)
        assert together.curve.loss == pytest.approx(alone.curve.loss, rel=1e-9, abs=1e-9)
    assert not np.allclose(batched[0].learned_reward, batched[1].learned_reward)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
# Batched products (a lone network as two views of itself), network by network, and by chunks.
@pytest.mark.parametrize("n_states", [31, 1_453, irl.EACH_NETWORK_STATES, 20_000])
def test_a_lone_reward_network_rounds_as_it_does_in_a_batch(dtype, n_states):
    """R̂ and ∂L/∂θ of one network are bitwise what the same network gives as column 0 of a
    batch of three, whose other columns get other gradients, on each path of the passes."""
    assert irl.CHUNK_STATES < 20_000
    generator = torch.Generator().manual_seed(n_states)
    features = torch.randn(n_states, 8, generator=generator, dtype=dtype)
    gradient = torch.randn(n_states, 3, generator=generator, dtype=dtype)
    lone, batch = (
        irl.BatchedRewardNetwork(n_participants=p, n_features=8, hidden_sizes=(32, 32), seed=0, dtype=dtype)
        for p in (1, 3)
    )
    assert torch.equal(lone.rewards(features)[:, 0], batch.rewards(features)[:, 0])
    lone.accumulate_gradient(features, gradient[:, :1].contiguous())
    batch.accumulate_gradient(features, gradient)
    for alone, together in zip(lone.parameters(), batch.parameters(), strict=True):
        assert alone.grad is not None and together.grad is not None
        assert torch.equal(alone.grad[0], together.grad[0])
        assert not torch.equal(together.grad[0], together.grad[1])  # the columns are learned apart


def test_participants_stop_on_the_tolerance_and_keep_their_reward(thesis):
    mdp, sets = thesis
    config = IRLConfig(iterations=200, tolerance=1e-2, dtype="float64")
    results = learn_rewards(mdp=mdp, demonstrations=sets, config=config)
    for r in results:
        assert r.converged and r.iterations < 200
        assert len(r.curve.loss) == len(r.curve.visitation_gap) == r.iterations
        assert r.curve.visitation_gap[-1] < 1e-2 <= r.curve.visitation_gap[0]
        assert r.curve.loss[-1] < r.curve.loss[0]
    # A participant that stopped early is not moved by the others' later iterations.
    first = min(results, key=lambda r: r.iterations)
    (alone,) = learn_rewards(mdp=mdp, demonstrations=[sets[results.index(first)]], config=config)
    assert alone.iterations == first.iterations
    assert np.allclose(alone.learned_reward, first.learned_reward, rtol=1e-9, atol=1e-9)


def test_linear_maxent_is_an_affine_function_of_the_features(thesis):
    mdp, sets = thesis
    (result,) = learn_rewards(mdp=mdp, demonstrations=sets[:1], config=IRLConfig(hidden_sizes=(), iterations=30))
    design = np.column_stack([mdp.features, np.ones(mdp.n_states)])
    _, residual, *_ = np.linalg.lstsq(design, result.learned_reward, rcond=None)
    assert residual.sum() < 1e-6
    (deep,) = learn_rewards(mdp=mdp, demonstrations=sets[:1], config=IRLConfig(iterations=30))
    _, deep_residual, *_ = np.linalg.lstsq(design, deep.learned_reward, rcond=None)
    assert deep_residual.sum() > 1e-3  # the ReLU network is not


@pytest.mark.parametrize("loss", ["svf_mse", "svf_mae"])
def test_svf_losses_reduce_the_visitation_error(thesis, loss):
    mdp, sets = thesis
    (result,) = learn_rewards(
        mdp=mdp, demonstrations=sets[:1], config=IRLConfig(loss=loss, iterations=60, tolerance=0.0, learning_rate=0.05)
    )
    assert result.curve.loss[-1] < 0.5 * result.curve.loss[0]
    assert result.curve.visitation_gap[-1] < result.curve.visitation_gap[0]


def test_training_is_seeded(thesis):
    mdp, sets = thesis
    a = learn_rewards(mdp=mdp, demonstrations=sets[:1], config=IRLConfig(iterations=5, seed=1))[0]
    b = learn_rewards(mdp=mdp, demonstrations=sets[:1], config=IRLConfig(iterations=5, seed=1))[0]
    c = learn_rewards(mdp=mdp, demonstrations=sets[:1], config=IRLConfig(iterations=5, seed=2))[0]
    assert np.array_equal(a.learned_reward, b.learned_reward)
    assert not np.allclose(a.learned_reward, c.learned_reward)


def test_infinite_horizon_demonstrations_of_different_lengths():
    mdp = build_environment({"kind": "gridworld", "size": 5, "seed": 0})
    demo = DemonstrationSet("p", (
        Trajectory(np.array([0, 1, 2]), np.array([3, 3])),
        Trajectory(np.array([12, 13, 14, 19, 24]), np.array([3, 3, 1, 1])),
    ))
    (result,) = learn_rewards(mdp=mdp, demonstrations=[demo], config=IRLConfig(iterations=40, tolerance=0.0))
    assert result.curve.loss[-1] < result.curve.loss[0]
    assert np.isfinite(result.learned_reward).all()


def test_divergence_is_reported_with_the_participant(thesis):
    mdp, sets = thesis
    with pytest.raises(DivergenceError, match="participant adaptable"):
        learn_rewards(mdp=mdp, demonstrations=sets[:1], config=IRLConfig(learning_rate=1e30, iterations=5, tolerance=0))


@pytest.mark.parametrize(
    "data, message",
    [({"loss": "hinge"}, "'loss'"), ({"hidden_sizes": [0]}, "hidden_sizes"), ({"epochs": 3}, "unknown key"),
     ({"iterations": "many"}, "'iterations'")],
)
def test_bad_irl_configuration_is_refused(data, message):
    with pytest.raises(ConfigError, match=message):
        IRLConfig.from_dict(data)


SLIP_MAP = {  # bench/verdict_recovery.py's slip-5x5
    "kind": "coinworld", "name": "slip-5x5", "grid": [".....", ".D#Q.", "..B..", ".Q#D.", "....."],
    "coins": {"Q": {"name": "quarter", "value": 25}, "D": {"name": "dime", "value": 10}},
    "n_coins": 2, "horizon": 10, "slip": 0.1,
}
# An optimal teacher's four episodes there, two of them slipped out of time (as the bench drew them).
SLIPPED_EPISODES = [
    ([0, 1, 7, 19, 41, 66, 100, 153, 223], ["Left", "Down", "Up", "Right", "Right", "Up", "Down", "Left"]),
    ([0, 0, 1, 7, 19, 41, 66, 41, 66, 100, 151],
     ["Left", "Left", "Down", "Up", "Right", "Right", "Up", "Right", "Up", "Right"]),
    ([0, 1, 7, 19, 41, 66, 100, 153, 223], ["Left", "Down", "Up", "Right", "Right", "Up", "Down", "Left"]),
    ([0, 0, 1, 7, 19, 41, 66, 100, 150, 100, 151],
     ["Left", "Left", "Down", "Up", "Right", "Right", "Up", "Down", "Down", "Right"]),
]


def slipped_demonstrations(mdp, participant="p", episodes=slice(None)):
    """SLIPPED_EPISODES (or a slice of them) as one participant's set on ``mdp``."""
    return DemonstrationSet(participant, tuple(
        Trajectory(np.array(states), np.array([mdp.action_names.index(a) for a in actions]))
        for states, actions in SLIPPED_EPISODES[episodes]
    ))


def test_training_on_slipped_episodes_lowers_the_loss_it_logs(monkeypatch):
    """With slip the step is the likelihood's gradient, so 100 iterations bring the logged loss
    down; the thesis's μ_D − E[μ] (the slips' correction left out) drove it back up."""
    mdp = build_environment(SLIP_MAP)
    demo = slipped_demonstrations(mdp)
    assert mdp.probabilities[demo.trajectories[1].states[0], demo.trajectories[1].actions[0]].max() < 1  # it slips
    config = IRLConfig(iterations=100, tolerance=0.0)
    (exact,) = learn_rewards(mdp=mdp, demonstrations=[demo], config=config)
    loss = exact.curve.loss
    assert loss[-1] < 0.1 * loss[19] and loss[-1] == pytest.approx(min(loss), rel=0.05)
    monkeypatch.setattr(irl, "_slip_injections", lambda *args, **kwargs: (None, None))
    (thesis,) = learn_rewards(mdp=mdp, demonstrations=[demo], config=config)
    assert thesis.curve.loss[0] == loss[0]  # the same start
    assert thesis.curve.loss[-1] > 3 * thesis.curve.loss[19]


def test_a_slipping_participant_learns_the_same_reward_alone_and_in_a_batch():
    """The slips' correction is built per participant: batching changes no bit of R̂ or its loss."""
    mdp = build_environment(SLIP_MAP)
    target = slipped_demonstrations(mdp)
    others = [slipped_demonstrations(mdp, "q", slice(1, 2)), slipped_demonstrations(mdp, "r", slice(None, 0, -1))]
    config = IRLConfig(iterations=30, tolerance=0.0)
    (alone,) = learn_rewards(mdp=mdp, demonstrations=[target], config=config)
    batched = learn_rewards(mdp=mdp, demonstrations=[others[0], target, others[1]], config=config)[1]
    assert np.array_equal(alone.learned_reward, batched.learned_reward)
    assert alone.curve.loss == batched.curve.loss
