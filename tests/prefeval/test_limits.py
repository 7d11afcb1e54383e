"""Resource limits refuse an environment or a configuration before anything that size exists."""

from __future__ import annotations

import tracemalloc

import pytest

from prefeval.environments import build_environment
from prefeval.errors import ConfigError, LimitExceeded
from prefeval.evaluation import EvaluationConfig
from prefeval.limits import ResourceLimits, network_parameters

LIMITS = ResourceLimits(
    max_states=2_000_000, max_transitions=50_000_000, max_horizon=1000, max_features=1000,
    max_network_parameters=1_000_000, max_irl_iterations=5000, max_q_learning_episodes=1_000_000,
    setting_prefix="PREFEVAL_",
)


def refused(spec, *, limits=LIMITS) -> str:
    tracemalloc.start()
    try:
        with pytest.raises(LimitExceeded) as info:
            build_environment(spec, limits=limits)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert peak < 50_000_000, f"{peak:,} bytes allocated before the refusal"
    return str(info.value)


def test_tabular_states_refused_from_the_count_alone():
    message = refused({"kind": "tabular", "n_states": 10**12, "n_actions": 2, "transitions": [[0, 0, 0, 1, 0]]})
    assert message == "tabular: n_states 1000000000000 is over the limit of 2,000,000 states (PREFEVAL_MAX_STATES)"


def test_tabular_horizon_and_one_hot_features_refused():
    rows = [[0, 0, 0, 1, 0]]
    assert "horizon 1000000000 is over the limit of 1,000 steps (PREFEVAL_MAX_HORIZON)" in refused(
        {"kind": "tabular", "n_states": 1, "n_actions": 1, "transitions": rows, "horizon": 10**9}
    )
    # 450k states with default one-hot features would be a 450k × 450k matrix.
    message = refused({"kind": "tabular", "n_states": 450_000, "n_actions": 1, "transitions": rows})
    assert "features (columns) 450000 is over the limit of 1,000 features (PREFEVAL_MAX_FEATURES)" in message
    assert "one-hot" in message


def test_tabular_state_action_pairs_refused():
    message = refused({"kind": "tabular", "n_states": 1000, "n_actions": 10**9, "transitions": [[0, 0, 0, 1, 0]]})
    assert "S·A 1000000000000 is over the limit of 50,000,000 entries (PREFEVAL_MAX_TRANSITIONS)" in message


def test_grid_worlds_refused_by_size():
    assert refused(
        {"kind": "objectworld", "size": 2000}
    ) == "objectworld: size 2000 makes 4000000 is over the limit of 2,000,000 states (PREFEVAL_MAX_STATES)"
    assert "PREFEVAL_MAX_FEATURES" in refused({"kind": "gridworld", "size": 10, "n_features": 5000})
    assert "PREFEVAL_MAX_HORIZON" in refused({"kind": "gridworld", "size": 10, "horizon": 10**9})
    assert "PREFEVAL_MAX_STATES" in refused({"kind": "binaryworld", "size": 1500})


def coin_world(size: int, **extra):
    grid = ["B" + "." * (size - 2) + "g"] + ["." * size for _ in range(size - 1)]
    return {"kind": "coinworld", "name": "big", "grid": grid, "coins": {"g": 1}, **extra}


def test_coin_world_horizon_refused_before_the_search():
    message = refused(coin_world(200, horizon=10**9))
    assert message == "coinworld 'big': horizon 1000000000 is over the limit of 1,000 steps (PREFEVAL_MAX_HORIZON)"


def test_coin_world_map_and_search_bounded_by_max_states():
    assert "open cells on the map 40000 is over the limit of 1,000 states" in refused(
        coin_world(200), limits=ResourceLimits(max_states=1000)
    )
    # A map that fits, but whose reachable states do not: the search stops at the limit.
    message = refused(coin_world(20, horizon=200), limits=ResourceLimits(max_states=500))
    assert "reachable states by step" in message and "over the limit of 500 states (max_states)" in message


def test_no_limits_for_library_use():
    mdp = build_environment(coin_world(20, horizon=60))
    assert mdp.n_states > 500  # what the limit above refused builds without one


def test_network_parameters_counted_and_refused():
    assert network_parameters(n_features=4, hidden_sizes=[32, 32]) == 4 * 32 + 32 + 32 * 32 + 32 + 32 + 1
    config = EvaluationConfig.from_dict({"irl": {"hidden_sizes": [100000]}})
    LIMITS.check_config(config)  # on one input feature 300,001 parameters: under the limit
    with pytest.raises(LimitExceeded, match=r"hidden_sizes \[100000\] on 10 feature\(s\) make 1200001 is over the "
                       r"limit of 1,000,000 parameters \(PREFEVAL_MAX_NETWORK_PARAMETERS\)"):
        LIMITS.check_network(config.irl.hidden_sizes, n_features=10)
    with pytest.raises(LimitExceeded, match="PREFEVAL_MAX_NETWORK_PARAMETERS"):
        LIMITS.check_config(EvaluationConfig.from_dict({"irl": {"hidden_sizes": [100000, 100000]}}))


@pytest.mark.parametrize(
    "data, setting",
    [
        (
            {"irl": {"iterations": 10**9}},
            "irl: iterations 1000000000 is over the limit of 5,000 iterations (PREFEVAL_MAX_IRL_ITERATIONS)",
        ),
        (
            {"q_learning": {"episodes": 10**8}},
            "q_learning: episodes 100000000 is over the limit of 1,000,000 episodes (PREFEVAL_MAX_Q_LEARNING_EPISODES)",
        ),
    ],
)
def test_iterations_and_episodes_refused(data, setting):
    with pytest.raises(LimitExceeded) as info:
        LIMITS.check_config(EvaluationConfig.from_dict(data))
    assert str(info.value) == setting


@pytest.mark.parametrize(
    "irl, key",
    [
        ({"tolerance": -1}, "tolerance"),
        ({"tolerance": float("inf")}, "tolerance"),
        ({"learning_rate": 1e308}, "learning_rate"),
        ({"learning_rate": float("nan")}, "learning_rate"),
        ({"soft_tolerance": 0.0}, "soft_tolerance"),
        ({"weight_decay": float("inf")}, "weight_decay"),
    ],
)
def test_nonsensical_irl_numbers_refused(irl, key):
    with pytest.raises(ConfigError, match=f"irl: '{key}'"):
        ResourceLimits().check_config(EvaluationConfig.from_dict({"irl": irl}))


def test_defaults_pass():
    LIMITS.check_config(EvaluationConfig())
    build_environment({"kind": "objectworld", "size": 8}, limits=LIMITS)
