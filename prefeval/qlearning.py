"""Tabular Q-learning exactly as thesis Algorithm 1 (section 4.2).

The Q-table holds only the states that episodes visit (the thesis's reason for choosing
Q-learning over value iteration on the coin world). Episodes run from the start distribution
until a terminal state, or for the horizon (``max_steps`` for infinite-horizon MDPs):

    a ← random(A) with probability ε, else argmax Q[s]
    s' ← T(s, a)
    Q(s, a) ← (1 − α) Q(s, a) + α (r + γ max_a Q(s', a))       (eq. 4.1)

It is sequential by nature, so it loops over steps; it is offered as a solver beside exact
value iteration, not as the default.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from prefeval.configuration import config_from_dict
from prefeval.errors import ConfigError
from prefeval.mdp import TabularMDP


@dataclass(frozen=True)
class QLearningConfig:
    episodes: int = 2000
    epsilon: float = 0.2
    learning_rate: float = 0.5
    discount: float = 0.95
    max_steps: int = 200
    """Episode length for infinite-horizon MDPs (finite-horizon ones use the horizon)."""
    seed: int = 0

    @classmethod
    def from_dict(cls, data: dict[str, Any] | None) -> "QLearningConfig":
        return config_from_dict(cls, data, section="q_learning")

    def check(self) -> None:
        if self.episodes < 1 or self.max_steps < 1:
            raise ConfigError("q_learning: 'episodes' and 'max_steps' must be at least 1")
        if not 0 <= self.epsilon <= 1:
            raise ConfigError(f"q_learning: 'epsilon' must lie in [0, 1], got {self.epsilon}")
        if not 0 < self.learning_rate <= 1:
            raise ConfigError(f"q_learning: 'learning_rate' must lie in (0, 1], got {self.learning_rate}")
        if not 0 <= self.discount <= 1:
            raise ConfigError(f"q_learning: 'discount' must lie in [0, 1], got {self.discount}")


@dataclass(frozen=True)
class QLearningResult:
    q_table: dict[int, np.ndarray]
    """Visited state -> [A] Q-values."""
    actions: torch.Tensor
    """[1, S] int8: the greedy stationary policy; unvisited states take action 0."""


def q_learning(
    *, mdp: TabularMDP, config: QLearningConfig = QLearningConfig(), state_reward: np.ndarray | None = None
) -> QLearningResult:
    """Algorithm 1 under the true reward R(s, a, s'), or under a state reward paid on arrival."""
    rng = np.random.default_rng(config.seed)
    n_actions = mdp.n_actions
    q: dict[int, np.ndarray] = {}
    max_steps = mdp.horizon if mdp.finite_horizon else config.max_steps
    starts = np.flatnonzero(mdp.start > 0)
    start_p = mdp.start[starts] / mdp.start[starts].sum()

    def row(state: int) -> np.ndarray:
        if state not in q:
            q[state] = np.zeros(n_actions)
        return q[state]

    for _ in range(config.episodes):
        s = int(rng.choice(starts, p=start_p))
        for _ in range(max_steps):
            if mdp.terminal[s]:
                break
            values = row(s)
            a = int(rng.integers(n_actions)) if rng.uniform() < config.epsilon else int(np.argmax(values))
            slot = int(rng.choice(mdp.successors.shape[1], p=mdp.probabilities[s, a]))
            s2 = int(mdp.successors[s, slot])
            r = mdp.rewards[s, a, slot] if state_reward is None else state_reward[s2]
            future = 0.0 if mdp.terminal[s2] else row(s2).max()
            values[a] = (1 - config.learning_rate) * values[a] + config.learning_rate * (r + config.discount * future)
            s = s2

    actions = np.zeros(mdp.n_states, dtype=np.int8)
    visited = np.fromiter(q.keys(), dtype=np.int64, count=len(q))
    if len(visited):
        actions[visited] = np.argmax(np.stack([q[s] for s in visited.tolist()]), axis=1)
    return QLearningResult(q_table=q, actions=torch.as_tensor(actions)[None])
