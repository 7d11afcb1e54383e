"""The compiled soft backup and propagation (prefeval.kernels) against the torch ops they
replace, and the device option of the IRL."""

from __future__ import annotations

import numba
import numpy as np
import pytest
import torch

from prefeval import irl, kernels, planning
from prefeval.environments import build_environment
from prefeval.errors import ConfigError
from prefeval.irl import IRLConfig, learn_rewards
from prefeval.planning import expected_visitation, soft_value_iteration

from .test_coinworld import THESIS

# Terminal states, slip (every executed action mixes), several columns.
COINS_WITH_SLIP = {
    "kind": "coinworld", "grid": ["Q.D", "NBQ", ".D."], "coins": {"Q": 25, "D": 10, "N": 5},
    "n_coins": 2, "horizon": 7, "slip": 0.2,
}


@pytest.fixture
def compiled(monkeypatch):
    """Use the kernels at any size (they start at KERNEL_MIN_WORK elements)."""
    monkeypatch.setattr(planning, "KERNEL_MIN_WORK", 0)


def torch_ops(monkeypatch):
    monkeypatch.setattr(planning, "KERNEL_MIN_WORK", 1 << 62)


@pytest.mark.parametrize("spec", [COINS_WITH_SLIP, {"kind": "gridworld", "size": 6, "horizon": 5, "seed": 1}])
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
@pytest.mark.parametrize("kept", [False, True], ids=["recomputed", "kept"])
def test_soft_value_iteration_and_visitation_match_the_torch_ops(monkeypatch, spec, dtype, kept):
    """Both forms of the kernels' policies: computed again by the propagation (ValuePolicies),
    or kept from the backups where they are small (StoredPolicies)."""
    if not kept:
        monkeypatch.setattr(planning, "KEPT_POLICY_BYTES", 0)
    mdp = build_environment(spec)
    assert mdp.executed is not None and (mdp.terminal.any() or spec["kind"] == "gridworld")
    reward = torch.as_tensor(np.random.default_rng(0).normal(scale=20, size=(mdp.n_states, 3)), dtype=dtype)
    start = torch.zeros(mdp.n_states, 3, dtype=dtype)
    start[0, 0] = 1.0
    start[:, 1] = 1.0 / mdp.n_states
    start[mdp.n_states // 2, 2] = 0.5

    def run():
        soft = soft_value_iteration(mdp=mdp, state_reward=reward)
        return soft, expected_visitation(mdp=mdp, policies=soft.policies, start=start, n_steps=mdp.horizon)

    torch_ops(monkeypatch)
    reference, reference_visitation = run()
    monkeypatch.setattr(planning, "KERNEL_MIN_WORK", 0)
    soft, visitation = run()
    # The kernels ran, and kept the policy arrays only where asked to.
    assert isinstance(soft.policies, planning.StoredPolicies if kept else planning.ValuePolicies)
    tolerance = 1e-13 if dtype == torch.float64 else 2e-5
    assert torch.allclose(soft.step_values, reference.step_values, rtol=tolerance, atol=tolerance)
    for p, q in zip(soft.policies, reference.policies, strict=True):
        assert torch.allclose(p, q, rtol=tolerance, atol=tolerance)
    assert torch.allclose(visitation, reference_visitation, rtol=tolerance, atol=tolerance)
    # The policies asked for are the very numbers the propagation recomputed in its kernel.
    given = expected_visitation(mdp=mdp, policies=list(soft.policies), start=start, n_steps=mdp.horizon)
    assert torch.equal(given, visitation)
    if not kept:  # several rows per column (trajectories of several lengths) read the same policies
        rows = soft.policies.columns(torch.tensor([2, 0]))
        assert torch.allclose(rows[1][..., 0], soft.policies[1][..., 2])
        assert torch.allclose(rows[-1][..., 1], soft.policies[-1][..., 0])
    lost = (start.sum(0) * mdp.horizon - visitation.sum(0)).abs().max()
    assert lost > 0.1 if mdp.terminal.any() else lost < 1e-4  # mass leaves at the goal, and only there


def random_walk_sets(mdp, rng, n_sets=2, n_trajectories=3):
    """Demonstration sets of uniformly random walks from state 0 (they may stop in a terminal state)."""
    from prefeval.demonstrations import DemonstrationSet, Trajectory

    def walk():
        states, actions = [0], []
        for _ in range(mdp.horizon):
            a = int(rng.integers(mdp.n_actions))
            row = mdp.probabilities[states[-1], a]
            if row.sum() == 0:
                break
            actions.append(a)
            states.append(int(mdp.successors[states[-1], rng.choice(len(row), p=row / row.sum())]))
        return Trajectory(np.array(states), np.array(actions))

    return [DemonstrationSet(f"p{i}", tuple(walk() for _ in range(n_trajectories))) for i in range(n_sets)]


def test_irl_by_chunks_of_states_learns_the_same_rewards(monkeypatch):
    mdp = build_environment(COINS_WITH_SLIP)
    sets = random_walk_sets(mdp, np.random.default_rng(4))
    config = IRLConfig(iterations=5, tolerance=0, dtype="float64")
    whole = learn_rewards(mdp=mdp, demonstrations=sets, config=config)
    monkeypatch.setattr(irl, "CHUNK_STATES", 7)  # the states split into many chunks, the last one short
    assert mdp.n_states % 7 and irl.BatchedRewardNetwork(
        n_participants=1, n_features=mdp.n_features, hidden_sizes=(4,), seed=0, dtype=torch.float64
    ).chunked(torch.zeros(mdp.n_states, mdp.n_features))
    chunks = learn_rewards(mdp=mdp, demonstrations=sets, config=config)
    for a, b in zip(chunks, whole, strict=True):
        np.testing.assert_allclose(a.learned_reward, b.learned_reward, rtol=1e-10, atol=1e-10)
        np.testing.assert_allclose(a.curve.loss, b.curve.loss, rtol=1e-10)
        assert a.learned_reward.std() > 0


def test_irl_learns_the_same_rewards_with_the_kernels(monkeypatch):
    mdp = build_environment(COINS_WITH_SLIP)
    sets = random_walk_sets(mdp, np.random.default_rng(2))
    config = IRLConfig(iterations=5, tolerance=0, dtype="float64")
    torch_ops(monkeypatch)
    reference = learn_rewards(mdp=mdp, demonstrations=sets, config=config)
    monkeypatch.setattr(planning, "KERNEL_MIN_WORK", 0)
    ours = learn_rewards(mdp=mdp, demonstrations=sets, config=config)
    for a, b in zip(ours, reference):
        np.testing.assert_allclose(a.learned_reward, b.learned_reward, rtol=1e-10, atol=1e-10)
        np.testing.assert_allclose(a.curve.loss, b.curve.loss, rtol=1e-10)


def test_kept_and_recomputed_soft_policies_learn_the_same_reward(monkeypatch):
    """Where the horizon's policies are small the kernels keep them (StoredPolicies), else the
    propagation computes each again (ValuePolicies): the same R̂ and losses, bit for bit, so
    which a batch takes (it depends on the batch's size) never changes a participant's answer."""
    mdp = build_environment({"kind": "gridworld", "size": 64, "horizon": 20, "seed": 0})  # slip 0.3
    assert mdp.n_states * mdp.n_actions >= planning.KERNEL_MIN_WORK
    sets = random_walk_sets(mdp, np.random.default_rng(0))
    reward = torch.zeros(mdp.n_states, 2, dtype=torch.float32)
    results = {}
    for budget, kind in ((0, planning.ValuePolicies), (planning.KEPT_POLICY_BYTES, planning.StoredPolicies)):
        monkeypatch.setattr(planning, "KEPT_POLICY_BYTES", budget)
        with torch.no_grad():
            assert isinstance(soft_value_iteration(mdp=mdp, state_reward=reward).policies, kind)
        results[kind] = learn_rewards(mdp=mdp, demonstrations=sets, config=IRLConfig(iterations=6, tolerance=0.0))
    for kept, recomputed in zip(results[planning.StoredPolicies], results[planning.ValuePolicies], strict=True):
        assert np.array_equal(kept.learned_reward, recomputed.learned_reward)
        assert kept.curve.loss == recomputed.curve.loss


def test_a_reused_values_array_gives_the_same_solution(compiled):
    mdp = build_environment(COINS_WITH_SLIP)
    reward = torch.as_tensor(np.random.default_rng(3).normal(size=(mdp.n_states, 1)))
    first = soft_value_iteration(mdp=mdp, state_reward=reward)
    kept = first.step_values.clone()
    second = soft_value_iteration(mdp=mdp, state_reward=reward * 2, reuse=first)
    assert second.step_values.data_ptr() == first.step_values.data_ptr()  # no new array
    fresh = soft_value_iteration(mdp=mdp, state_reward=reward * 2)
    assert torch.equal(second.step_values, fresh.step_values) and second.step_values[-1].abs().max() == 0
    assert not torch.equal(second.step_values, kept)
    for p, q in zip(second.policies, fresh.policies, strict=True):
        assert torch.equal(p, q)


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_exp_and_log_are_accurate_to_the_last_place(dtype):
    @numba.njit
    def evaluate(x, y):
        a, b = np.empty_like(x), np.empty_like(y)
        for i in range(x.size):
            a[i] = kernels.exp_nonpositive(x[i])
            b[i] = kernels.log_positive(y[i])
        return a, b

    eps = np.finfo(dtype).eps
    x = np.concatenate([np.linspace(-87 if dtype == np.float32 else -708, 0, 200_001), [0.0, -1e-30]]).astype(dtype)
    y = np.exp(np.linspace(-80, 80, 200_001)).astype(dtype)
    a, b = evaluate(x, y)
    exact_exp = np.exp(x.astype(np.longdouble))
    exact_log = np.log(y.astype(np.longdouble))
    assert float(np.max(np.abs(a - exact_exp) / exact_exp)) < 2 * eps
    assert float(np.max(np.abs(b - exact_log) / np.maximum(np.abs(exact_log), 1))) < 2 * eps
    assert a[-2] == 1.0 and evaluate(np.array([-1e4], dtype), np.array([1.0], dtype))[0][0] < 1e-30


def test_the_device_is_validated():
    assert IRLConfig(device="cpu").torch_device == torch.device("cpu")
    with pytest.raises(ConfigError, match="'device' must be one of auto, cpu, cuda"):
        IRLConfig.from_dict({"device": "tpu"})
    if not torch.cuda.is_available():
        with pytest.raises(ConfigError, match=r"cuda, but torch .* sees no CUDA device"):
            IRLConfig.from_dict({"device": "cuda"})
        assert IRLConfig().torch_device == torch.device("cpu")  # auto


def test_the_caller_says_what_auto_means():
    assert IRLConfig().with_auto_device("cpu").torch_device == torch.device("cpu")
    assert IRLConfig(device="cpu").with_auto_device("cuda").device == "cpu"  # an explicit device is kept
    assert IRLConfig().with_auto_device("auto") == IRLConfig()
    if not torch.cuda.is_available():
        with pytest.raises(ConfigError, match=r"auto stands for \(a worker's PREFEVAL_DEVICE\) is cuda, but"):
            IRLConfig().with_auto_device("cuda")
        with pytest.raises(ConfigError, match="PREFEVAL_DEVICE is cuda"):  # the worker's check at start
            irl.resolve_device("cuda", where="PREFEVAL_DEVICE")
    with pytest.raises(ConfigError, match=r"auto stands for .* must be one of auto, cpu, cuda, got 'gpu'"):
        IRLConfig().with_auto_device("gpu")


def test_prefeval_irl_keeps_no_device_state_of_its_own():
    """What auto means travels with the call: no global statement, no module-level mutable value."""
    import ast
    import inspect
    import types

    tree = ast.parse(inspect.getsource(irl))
    assert not [node for node in ast.walk(tree) if isinstance(node, (ast.Global, ast.Nonlocal))]
    mutable = {
        name for name, value in vars(irl).items()
        if not name.startswith("__") and isinstance(value, (list, dict, set, bytearray, types.SimpleNamespace))
    }
    assert not mutable, f"module-level mutable values in prefeval.irl: {sorted(mutable)}"
    assert not hasattr(irl, "set_auto_device") and not hasattr(irl, "_auto_device")
    IRLConfig().with_auto_device("cpu")  # says nothing about any other config
    assert IRLConfig().torch_device == irl.resolve_device("auto")


def test_irl_on_an_explicit_device_matches_the_default():
    mdp = build_environment(THESIS)
    from prefeval.demonstrations import parse_demonstration_sets, resolve_batch

    sets = resolve_batch(mdp=mdp, raw_sets=parse_demonstration_sets(
        [{"participant": "a", "trajectories": [{"actions": ["Down", "Up", "Right", "Left"]}]}]
    ))
    on_cpu = learn_rewards(mdp=mdp, demonstrations=sets, config=IRLConfig(device="cpu", iterations=3))
    default = learn_rewards(mdp=mdp, demonstrations=sets, config=IRLConfig(iterations=3))
    np.testing.assert_array_equal(on_cpu[0].learned_reward, default[0].learned_reward)


def test_an_evaluation_told_auto_means_cpu_is_the_default_one_on_a_cpu():
    if torch.cuda.is_available():
        pytest.skip("auto is cuda here")
    from prefeval.demonstrations import parse_demonstration_sets, resolve_batch
    from prefeval.evaluation import EvaluationConfig, evaluate

    mdp = build_environment(THESIS)
    sets = resolve_batch(mdp=mdp, raw_sets=parse_demonstration_sets(
        [{"participant": "a", "trajectories": [{"actions": ["Down", "Up", "Right", "Left"]}]}]
    ))
    config = EvaluationConfig(irl=IRLConfig(iterations=3), seed_ensemble=1)
    told, default = (
        evaluate(mdp=mdp, demonstrations=sets, config=config, **extra)[0] for extra in ({"auto_device": "cpu"}, {})
    )
    np.testing.assert_array_equal(told.learned_reward, default.learned_reward)
    assert (told.alpha, told.verdict) == (default.alpha, default.verdict)


@pytest.mark.parametrize(
    "spec",
    [
        COINS_WITH_SLIP,
        {**THESIS, "horizon": 6},  # ties, a deterministic world
        {"kind": "gridworld", "size": 5, "seed": 2},  # infinite horizon, discounted
    ],
)
def test_the_environment_solution_is_the_same_with_the_kernels(monkeypatch, spec):
    mdp = build_environment(spec)

    def solve():
        from prefeval.solution import solve_environment

        mdp._tensor_cache.clear()
        return solve_environment(mdp=mdp)

    torch_ops(monkeypatch)
    reference = solve()
    monkeypatch.setattr(planning, "KERNEL_MIN_WORK", 0)
    ours = solve()
    for a, b in ((ours.optimal, reference.optimal), (ours.least_ideal, reference.least_ideal)):
        assert torch.allclose(a.values, b.values, rtol=1e-12, atol=1e-12)
        assert torch.equal(a.actions, b.actions)
    assert torch.equal(ours.optimal.best, reference.optimal.best)
    for field in ("optimal_return", "least_ideal_return", "worst_return", "completion_probability"):
        assert getattr(ours, field) == pytest.approx(getattr(reference, field), rel=1e-12, abs=1e-12)
    np.testing.assert_array_equal(ours.ties.states, reference.ties.states)
    np.testing.assert_array_equal(ours.ties.steps, reference.ties.steps)
