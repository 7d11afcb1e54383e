"""A slow, literal implementation of the docs/design.md coin-world rules, for brute-force tests.

It shares no code with prefeval's vectorised builder: states are tuples, rules are if/else.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass
from functools import cache

ACTIONS = ("Up", "Down", "Left", "Right", "Stay")
MOVES = {"Up": (-1, 0), "Down": (1, 0), "Left": (0, -1), "Right": (0, 1)}


@dataclass(frozen=True)
class ReferenceWorld:
    grid: tuple[str, ...]
    values: dict  # letter -> value
    n_coins: int
    horizon: int
    stay_penalty: float = -1.0
    terminal_reward: float = 100.0
    slip: float = 0.0

    def cell(self, r, c):
        if 0 <= r < len(self.grid) and 0 <= c < len(self.grid[r]):
            return self.grid[r][c]
        return "#"

    @property
    def base(self):
        return next((r, c) for r, row in enumerate(self.grid) for c, ch in enumerate(row) if ch == "B")

    def start(self):
        r, c = self.base
        return (r, c, frozenset(), False, False)  # row, col, collected cells, in hand, done

    def step(self, state, action):
        """(next state, reward) of an executed action."""
        r, c, collected, hand, done = state
        if done:
            return state, 0.0
        if action == "Stay":
            return state, self.stay_penalty
        dr, dc = MOVES[action]
        nr, nc = r + dr, c + dc
        ch = self.cell(nr, nc)
        if ch in "# ":
            return state, self.stay_penalty
        if ch == "B":
            if len(collected) >= self.n_coins:
                return (nr, nc, collected, False, True), self.terminal_reward
            return (nr, nc, collected, False, False), 0.0
        if ch in self.values and (nr, nc) not in collected and not hand:
            return (nr, nc, collected | {(nr, nc)}, True, False), float(self.values[ch])
        return (nr, nc, collected, hand, False), 0.0

    def outcomes(self, state, action):
        """[(probability, executed action)] with slip."""
        if action == "Stay" or self.slip == 0:
            return [(1.0, action)]
        others = [a for a in ACTIONS if a != action]
        return [(1.0 - self.slip, action)] + [(self.slip / 4, a) for a in others]

    # -- brute force over open-loop action sequences (deterministic worlds) ------------------
    def sequences(self):
        """Every action sequence of the horizon: (actions, return, completed, state path)."""
        for actions in itertools.product(ACTIONS, repeat=self.horizon):
            state, total, path = self.start(), 0.0, [self.start()]
            for a in actions:
                state, reward = self.step(state, a)
                total += reward
                path.append(state)
            yield actions, total, state[4], tuple(path)

    # -- exact expectimax over closed-loop policies (any slip) -------------------------------
    def optimal_value(self):
        @cache
        def value(state, t):
            if t == self.horizon or state[4]:
                return 0.0
            return max(self._q(value, state, t, a) for a in ACTIONS)

        return value(self.start(), 0)

    def least_ideal_value(self):
        """Lowest expected return among policies that complete with the highest probability."""

        @cache
        def success(state, t):
            if state[4]:
                return 1.0
            if t == self.horizon:
                return 0.0
            return max(self._expect(success, state, t, a, reward=False) for a in ACTIONS)

        @cache
        def worst(state, t):
            if t == self.horizon or state[4]:
                return 0.0
            best_success = success(state, t)
            allowed = [a for a in ACTIONS if self._expect(success, state, t, a, reward=False) >= best_success - 1e-12]
            return min(self._q(worst, state, t, a) for a in allowed)

        return worst(self.start(), 0), success(self.start(), 0)

    def _q(self, value, state, t, action):
        return self._expect(value, state, t, action, reward=True)

    def _expect(self, value, state, t, action, *, reward):
        total = 0.0
        for p, executed in self.outcomes(state, action):
            nxt, r = self.step(state, executed)
            total += p * ((r if reward else 0.0) + value(nxt, t + 1))
        return total
