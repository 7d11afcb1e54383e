"""Tabular Q-learning exactly as thesis Algorithm 1 (section 4.2), on the MDP as it is defined.

Episodes start from the start distribution and run until a terminal state, or for the horizon
(``max_steps`` for infinite-horizon MDPs). At step t of an episode:

    a ← random(A) with probability ε, else argmax_a Q_t[s, a]
    s' ← T(s, a)
    Q_t(s, a) ← (1 − α) Q_t(s, a) + α (r + γ max_a' Q_{t+1}(s', a'))       (eq. 4.1)

With a finite horizon H every optimal policy is time-indexed (the best action at a state can
depend on the steps left), so the values are too: Q_t for t = 0 … H−1, with Q_H = 0. Without a
horizon there is one stationary table (Q_{t+1} = Q_t = Q). Terminal states are worth 0. γ is the
MDP's own discount (1.0 on the finite-horizon coin world), so that π* is the optimum of the MDP
it is scored on; ``discount`` in the configuration overrides it, which optimises a different
objective.

The Q-table holds only the states that episodes act in (the thesis's reason for choosing
Q-learning over value iteration on the coin world). It is sequential by nature, so it loops over
steps; it is offered as a solver beside exact value iteration, not as the default.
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
    discount: float | None = None
    """γ of eq. 4.1; None (the default) means the MDP's own discount. Any other value optimises
    a different objective from the one π* is scored on (the exact return under the MDP's γ)."""
    max_steps: int = 200
    """Episode length for infinite-horizon MDPs (finite-horizon ones use the horizon)."""
    seed: int = 0

    @classmethod
    def from_dict(cls, data: dict[str, Any] | None) -> QLearningConfig:
        return config_from_dict(cls, data, section="q_learning")

    def check(self) -> None:
        # config_from_dict types the keys whose default is a number; 'discount' (default None)
        # is untyped there, so its type is checked here as well as its range.
        for key in ("episodes", "max_steps"):
            if getattr(self, key) < 1:
                raise ConfigError(f"q_learning: {key!r} must be at least 1, got {getattr(self, key)}")
        if self.seed < 0:
            raise ConfigError(f"q_learning: 'seed' must be non-negative, got {self.seed}")
        if not 0 <= self.epsilon <= 1:
            raise ConfigError(f"q_learning: 'epsilon' must lie in [0, 1], got {self.epsilon}")
        if not 0 < self.learning_rate <= 1:
            raise ConfigError(f"q_learning: 'learning_rate' must lie in (0, 1], got {self.learning_rate}")
        if self.discount is not None:
            if isinstance(self.discount, bool) or not isinstance(self.discount, (int, float)):
                raise ConfigError(
                    f"q_learning: 'discount' must be a number or null (the MDP's discount), got {self.discount!r}"
                )
            if not 0 <= self.discount <= 1:
                raise ConfigError(f"q_learning: 'discount' must lie in [0, 1], got {self.discount}")


@dataclass(frozen=True)
class QLearningResult:
    q_table: dict[int, np.ndarray]
    """Visited state s -> [T, A] float64 Q_t(s, ·), T = H (finite horizon) or 1 (stationary).
    Only states an episode acted in have a row; steps at which s was never visited stay 0."""
    actions: torch.Tensor
    """[T, S] int8: greedy per step, ties to the lowest action index; so a (t, s) never
    visited (all its Q-values 0) takes action 0."""


def q_learning(
    *, mdp: TabularMDP, config: QLearningConfig = QLearningConfig(), state_reward: np.ndarray | None = None,
    reward: np.ndarray | None = None,
) -> QLearningResult:
    """Algorithm 1 under the true reward R(s, a, s'), under a state reward [S] paid on arrival, or
    under ``reward`` [S, A, U] paid per (s, a, successor slot) as ``mdp.rewards`` is laid out (a
    learned reward of any shape through ``prefeval.rewards.slot_reward``)."""
    gamma = mdp.discount if config.discount is None else float(config.discount)
    if not mdp.finite_horizon and gamma >= 1.0:
        raise ConfigError("q_learning: 'discount' must be below 1 on an infinite-horizon MDP")
    if state_reward is not None:
        state_reward = np.asarray(state_reward, dtype=np.float64)
        if state_reward.shape != (mdp.n_states,):
            raise ValueError(f"state_reward has shape {list(state_reward.shape)}, expected [{mdp.n_states}]")
    if reward is not None:
        if state_reward is not None:
            raise ValueError("q_learning takes a state_reward or a reward, not both")
        reward = np.asarray(reward, dtype=np.float64)
        if reward.shape != mdp.rewards.shape:
            raise ValueError(f"reward has shape {list(reward.shape)}, expected {list(mdp.rewards.shape)}")
    paid = mdp.rewards if reward is None else reward
    n_actions = mdp.n_actions
    n_tables = mdp.horizon if mdp.horizon is not None else 1  # T: Q_0 … Q_{H−1}, or one stationary Q
    episode_length = mdp.horizon if mdp.horizon is not None else config.max_steps
    rng = np.random.default_rng(config.seed)
    starts = np.flatnonzero(mdp.start > 0)
    start_p = mdp.start[starts] / mdp.start[starts].sum()
    # Successor sampling by inverse CDF, [S, A, U] like the probabilities (terminal rows unused).
    cumulative = np.cumsum(mdp.probabilities, axis=-1)
    cumulative /= np.where(cumulative[..., -1:] > 0, cumulative[..., -1:], 1.0)
    last_slot = cumulative.shape[2] - 1
    terminal = mdp.terminal.tolist()

    # A row [T, A] per visited state: V·T·A floats for V visited states. A dense [H, S, A]
    # array would be H·S·A floats whatever the episodes reach (the coin world's S grows with the
    # coins collected), and rows per visited (t, s) would save the steps a state is not seen at
    # at the price of H times as many dict entries.
    q: dict[int, np.ndarray] = {}

    for _ in range(config.episodes):
        s = int(rng.choice(starts, p=start_p))
        # The episode's random draws at once (same stream for the same seed): explore or not,
        # the random action, and the uniform that picks the successor.
        explore = (rng.uniform(size=episode_length) < config.epsilon).tolist()
        random_action = rng.integers(n_actions, size=episode_length).tolist()
        pick = rng.uniform(size=episode_length).tolist()
        for step in range(episode_length):
            if terminal[s]:
                break
            t = step if mdp.finite_horizon else 0
            if s not in q:
                q[s] = np.zeros((n_tables, n_actions))
            values = q[s][t]
            # argmax picks the first maximum: ties to the lowest action index.
            a = random_action[step] if explore[step] else int(values.argmax())
            slot = min(int(cumulative[s, a].searchsorted(pick[step], side="right")), last_slot)
            s2 = int(mdp.successors[s, slot])
            r = paid[s, a, slot] if state_reward is None else state_reward[s2]
            t2 = t + 1 if mdp.finite_horizon else 0
            nxt = q.get(s2)  # an unvisited row is all 0, as Algorithm 1 initialises it
            future = 0.0 if terminal[s2] or t2 == n_tables or nxt is None else nxt[t2].max()
            values[a] = (1 - config.learning_rate) * values[a] + config.learning_rate * (r + gamma * future)
            s = s2

    actions = np.zeros((n_tables, mdp.n_states), dtype=np.int8)
    if q:
        visited = np.fromiter(q.keys(), dtype=np.int64, count=len(q))
        actions[:, visited] = np.argmax(np.stack(list(q.values())), axis=-1).T  # [V, T] -> [T, V]
    return QLearningResult(q_table=q, actions=torch.as_tensor(actions))
