"""Finite tabular MDPs with sparse successors.

Every open IRL toolkit we know stores a dense S×A×S transition array, which caps it at a few
thousand states. Here each state lists only the few states that any of its actions can reach
(its *successors*, U of them), so memory is O(S·A·U) and every backup is a gather plus a tiny
contraction. The coin world's successors are found by search from the start state (thesis 4.1:
"only populate our state space as we proceed").

Conventions used throughout prefeval:
- Terminal states are absorbing: they have no outgoing probability, so mass that reaches them
  leaves the propagation (thesis Algorithm 3, line 3) and earns no further reward.
- A finite ``horizon`` makes every policy and value time-indexed; ``horizon=None`` means the
  discounted infinite-horizon problem with ``discount`` < 1.
- Torch tensors put the state axis first and any batch axis (participants) last: ``[S, ..., B]``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property
from typing import Any

import numpy as np
import torch

from prefeval.errors import PrefevalError

MAX_RETURN = 1e300
"""Largest |return| an MDP may reach (|reward| times the horizon, or 1/(1 − γ)): returns are
summed, subtracted and divided (β, α, the normalized score), and float64 ends at 1.8e308."""


class MDPError(PrefevalError, ValueError):
    """An MDP definition that is inconsistent (bad probabilities, indices out of range, ...)."""


class ReturnOverflowError(MDPError):
    """Finite rewards whose returns would overflow (``stay_penalty: 1e308`` over 4 steps)."""


@dataclass(frozen=True)
class ExecutedActions:
    """A factored form of T that grid and coin worlds have, used for fast backups.

    Action a executes action e with probability ``mix[a, e]``, the same in every state (slip),
    and an executed action leads to one state. Then E[v(s') | s, a] = Σ_e mix[a, e] v(succ_e(s)):
    a gather and one small dense matrix product, instead of a per-state contraction.
    """

    successors: np.ndarray
    """[S, E] int64: where executed action e leads from s (s itself when blocked)."""
    mix: np.ndarray
    """[A, E] float64: probability that intending a executes e; rows sum to 1."""


@dataclass(frozen=True)
class TabularMDP:
    """A finite MDP M = {S, A, T, R} with per-state successor lists."""

    successors: np.ndarray
    """[S, U] int64: the states that some action of each state can reach."""
    probabilities: np.ndarray
    """[S, A, U] float64: T(s, a, successors[s, u]); rows of terminal states are all zero."""
    rewards: np.ndarray
    """[S, A, U] float64: the true reward R(s, a, successors[s, u])."""
    features: np.ndarray
    """[S, F] float32: state features, the input of the reward network."""
    start: np.ndarray
    """[S] float64: the start distribution."""
    terminal: np.ndarray
    """[S] bool: absorbing states (the episode is over once one is reached)."""
    goal: np.ndarray
    """[S] bool: terminal states that complete the task (docs/design.md: least ideal policy)."""
    horizon: int | None
    """Steps allowed (finite-horizon, time-indexed), or None for discounted infinite horizon."""
    discount: float
    """Discount γ: 1.0 for the finite-horizon coin world, < 1 for infinite horizon."""
    action_names: tuple[str, ...]
    """[A] the action names, in index order."""
    feature_names: tuple[str, ...] = ()
    """[F] a name for each feature column."""
    cells: np.ndarray | None = None
    """[S, 2] int64 (row, col) of each state in a grid world, else None."""
    grid_shape: tuple[int, int] | None = None
    """(rows, cols) of the grid for grid worlds, else None."""
    name: str = "mdp"
    executed: ExecutedActions | None = None
    """The factored form of the same transitions, when the world has one."""
    _tensor_cache: dict[tuple[torch.dtype, str], MDPTensors] = field(default_factory=dict, compare=False, repr=False)

    # -- shape --------------------------------------------------------------------------------
    @property
    def n_states(self) -> int:
        return int(self.successors.shape[0])

    @property
    def n_actions(self) -> int:
        return int(self.probabilities.shape[1])

    @property
    def n_features(self) -> int:
        return int(self.features.shape[1])

    @property
    def finite_horizon(self) -> bool:
        return self.horizon is not None

    @cached_property
    def deterministic(self) -> bool:
        """Every (live state, action) has exactly one successor (computed once: it reads every row)."""
        live = ~self.terminal
        return bool(np.all((self.probabilities[live] > 0).sum(axis=-1) == 1))

    def action_index(self, name: str) -> int:
        try:
            return self.action_names.index(name)
        except ValueError:
            raise MDPError(f"unknown action {name!r}; actions are {', '.join(self.action_names)}") from None

    # -- construction -------------------------------------------------------------------------
    @classmethod
    def from_outcomes(
        cls,
        *,
        next_states: np.ndarray,
        probabilities: np.ndarray,
        rewards: np.ndarray,
        **fields: Any,
    ) -> TabularMDP:
        """Build from outcome lists: ``probabilities`` [S, A, K] over ``next_states``.

        ``next_states`` is [S, K] when every action of a state draws from the same K outcomes
        (grid worlds: one outcome per executed move), or [S, A, K] for per-action lists.
        ``rewards`` is [S, A, K] (or broadcastable to it). Outcomes that reach the same state
        share one successor slot; the slot's reward is the probability-weighted mean.
        """
        next_states = np.asarray(next_states, dtype=np.int64)
        probabilities = np.asarray(probabilities, dtype=np.float64)
        rewards = np.broadcast_to(np.asarray(rewards, dtype=np.float64), probabilities.shape)
        n_states, n_actions, n_outcomes = probabilities.shape
        if next_states.ndim == 3:  # per-action lists side by side, each action's block its own
            block = np.eye(n_actions, dtype=np.float64)[None, :, :, None]
            next_states = next_states.reshape(n_states, n_actions * n_outcomes)
            probabilities = (probabilities[:, None, :, :] * block).reshape(n_states, n_actions, -1)
            rewards = np.broadcast_to(rewards[:, None, :, :], (n_states, n_actions, n_actions, n_outcomes))
            rewards = rewards.reshape(n_states, n_actions, -1)
            n_outcomes = next_states.shape[1]

        order = np.argsort(next_states, axis=1, kind="stable")
        ordered = np.take_along_axis(next_states, order, axis=1)
        new_slot = ordered[:, 1:] != ordered[:, :-1]
        slot_of_ordered = np.concatenate(
            [np.zeros((n_states, 1), dtype=np.int64), np.cumsum(new_slot, axis=1)], axis=1
        )
        slot = np.empty_like(slot_of_ordered)
        np.put_along_axis(slot, order, slot_of_ordered, axis=1)
        n_slots = int(slot_of_ordered[:, -1].max()) + 1

        rows = np.arange(n_states)
        # Unused slots name the state itself, with probability zero.
        successors = np.repeat(rows[:, None], n_slots, axis=1)
        successors[rows[:, None], slot] = next_states
        slot_prob = np.zeros((n_states, n_actions, n_slots))
        slot_mass = np.zeros((n_states, n_actions, n_slots))
        for k in range(n_outcomes):  # K outcomes, each over all states at once
            slot_prob[rows, :, slot[:, k]] += probabilities[:, :, k]
            slot_mass[rows, :, slot[:, k]] += probabilities[:, :, k] * rewards[:, :, k]
        slot_reward = np.divide(slot_mass, slot_prob, out=np.zeros_like(slot_mass), where=slot_prob > 0)
        return cls(successors=successors, probabilities=slot_prob, rewards=slot_reward, **fields)

    @classmethod
    def from_executed_actions(
        cls, *, successors: np.ndarray, rewards: np.ndarray, mix: np.ndarray, terminal: np.ndarray, **fields: Any
    ) -> TabularMDP:
        """Build from the factored form: executed action e of s leads to ``successors[s, e]``
        for reward ``rewards[s, e]``; ``mix`` [A, E] is the same in every state. Terminal
        states get no outgoing probability. The MDP keeps both forms.
        """
        mix = np.asarray(mix, dtype=np.float64)
        executed = np.asarray(successors, dtype=np.int64)
        rewards = np.asarray(rewards, dtype=np.float64)
        n_states, n_exec = executed.shape
        n_actions = mix.shape[0]
        if n_states * n_exec >= 1 << 18:  # large worlds: compiled, state by state, the same numbers
            from prefeval.kernels import executed_slots

            successors, probabilities, slot_rewards = executed_slots(executed, rewards, mix, terminal)
            return cls(
                successors=successors, probabilities=probabilities, rewards=slot_rewards, terminal=terminal,
                executed=ExecutedActions(successors=executed, mix=mix), **fields,
            )
        # What from_outcomes does for any outcome lists, for this form directly: the executed
        # actions that reach the same state share a slot, and T(s, a, slot) is the sum of
        # mix[a, e] over its executed actions. No [S, A, E] copy of the mix, one float64
        # [S, A, U] array for each of T and R (a million-state coin world is 250 MB apiece).
        order = np.argsort(executed, axis=1, kind="stable")
        ordered = np.take_along_axis(executed, order, axis=1)
        slot_of_ordered = np.zeros_like(ordered)
        np.cumsum(ordered[:, 1:] != ordered[:, :-1], axis=1, out=slot_of_ordered[:, 1:])
        slot = np.empty_like(slot_of_ordered)
        np.put_along_axis(slot, order, slot_of_ordered, axis=1)
        del order, ordered
        n_slots = int(slot_of_ordered[:, -1].max()) + 1
        del slot_of_ordered
        rows = np.arange(n_states)
        slot_successors = np.repeat(rows[:, None], n_slots, axis=1)  # unused slots: the state itself
        slot_successors[rows[:, None], slot] = executed
        probabilities = np.zeros((n_states, n_actions, n_slots))
        slot_rewards = np.zeros((n_states, n_actions, n_slots))
        for e in range(n_exec):  # E executed actions, each over all states at once
            probabilities[rows, :, slot[:, e]] += mix[:, e]
            slot_rewards[rows, :, slot[:, e]] += mix[:, e] * rewards[:, e, None]
        np.divide(slot_rewards, probabilities, out=slot_rewards, where=probabilities > 0)  # the mean reward
        probabilities[terminal] = 0.0
        slot_rewards[terminal] = 0.0
        return cls(
            successors=slot_successors,
            probabilities=probabilities,
            rewards=slot_rewards,
            terminal=terminal,
            executed=ExecutedActions(successors=executed, mix=mix),
            **fields,
        )

    def _check_returns_finite(self) -> None:
        steps = self.horizon if self.horizon is not None else 1.0 / (1.0 - self.discount)
        # Two reductions, no |R| temporary (240 MB at 10^6 states).
        largest = max(abs(float(self.rewards.max(initial=0.0))), abs(float(self.rewards.min(initial=0.0))))
        if largest * steps > MAX_RETURN:
            raise ReturnOverflowError(
                f"rewards up to {largest:g} over {steps:g} steps make returns past {MAX_RETURN:g}, "
                "which float64 cannot sum, subtract and divide in finite numbers"
            )

    def validate(self) -> TabularMDP:
        """Check shapes and probabilities; return self so calls can chain."""
        S, U = self.successors.shape
        if S == 0:
            raise MDPError("the MDP has no states")
        if self.probabilities.shape[0] != S or self.probabilities.shape[2] != U:
            raise MDPError(f"probabilities have shape {self.probabilities.shape}, expected [{S}, A, {U}]")
        if self.rewards.shape != self.probabilities.shape:
            raise MDPError(f"rewards have shape {self.rewards.shape}, expected {self.probabilities.shape}")
        if self.features.ndim != 2 or self.features.shape[0] != S:
            raise MDPError(f"features have shape {self.features.shape}, expected [{S}, F]")
        if len(self.action_names) != self.n_actions:
            raise MDPError(f"{len(self.action_names)} action names for {self.n_actions} actions")
        if self.successors.min() < 0 or self.successors.max() >= S:
            raise MDPError("a successor index is out of range")
        if (self.probabilities < 0).any():
            raise MDPError("a transition probability is negative")
        if not np.all(np.isfinite(self.rewards)):
            raise MDPError("a reward is not finite")
        self._check_returns_finite()
        totals = self.probabilities.sum(axis=-1)
        live = ~self.terminal
        bad = np.argwhere(np.abs(totals[live] - 1.0) > 1e-6)
        if len(bad):
            s = int(np.flatnonzero(live)[bad[0, 0]])
            raise MDPError(
                f"state {s}, action {self.action_names[bad[0, 1]]}: probabilities sum to "
                f"{totals[s, bad[0, 1]]:.6g}, not 1"
            )
        if np.any(totals[self.terminal] != 0):
            raise MDPError("a terminal state has outgoing transitions")
        if abs(self.start.sum() - 1.0) > 1e-6 or (self.start < 0).any():
            raise MDPError("the start distribution does not sum to 1")
        if np.any(self.goal & ~self.terminal):
            raise MDPError("a goal state is not terminal")
        if self.executed is not None:
            ex = self.executed
            if ex.successors.shape[0] != S or ex.mix.shape != (self.n_actions, ex.successors.shape[1]):
                raise MDPError("the executed-action form does not match the MDP's shape")
            if not np.allclose(ex.mix.sum(axis=1), 1.0):
                raise MDPError("the executed-action mix does not sum to 1 for every action")
        if self.horizon is None and not 0.0 <= self.discount < 1.0:
            raise MDPError(f"an infinite-horizon MDP needs a discount in [0, 1), got {self.discount}")
        if self.horizon is not None and self.horizon < 1:
            raise MDPError(f"the horizon must be at least 1, got {self.horizon}")
        return self

    # -- torch views --------------------------------------------------------------------------
    def tensors(self, dtype: torch.dtype = torch.float64, device: str | torch.device = "cpu") -> MDPTensors:
        """The arrays as torch tensors, cached per dtype and device."""
        key = (dtype, str(device))
        if key not in self._tensor_cache:
            probabilities = torch.as_tensor(self.probabilities, dtype=dtype, device=device)
            rewards = torch.as_tensor(self.rewards, dtype=dtype, device=device)
            executed_index = mix = None
            if self.executed is not None:
                # E-major order, so that a gather of [S, B] values is [E, S·B] for one matmul;
                # int32 (states fit), half the index traffic of every backup and propagation.
                executed_index = torch.as_tensor(
                    self.executed.successors.T.reshape(-1).astype(np.int32), device=device
                )
                mix = torch.as_tensor(self.executed.mix, dtype=dtype, device=device)
            self._tensor_cache[key] = MDPTensors(
                successors=torch.as_tensor(self.successors, device=device),
                probabilities=probabilities,
                expected_reward=(probabilities * rewards).sum(-1),
                start=torch.as_tensor(self.start, dtype=dtype, device=device),
                live=torch.as_tensor(~self.terminal, device=device),
                goal=torch.as_tensor(self.goal, dtype=dtype, device=device),
                executed_index=executed_index,
                mix=mix,
                any_terminal=bool(self.terminal.any()),
            )
        return self._tensor_cache[key]


@dataclass(frozen=True)
class MDPTensors:
    """Torch views of a TabularMDP, with the two sparse operators every algorithm uses."""

    successors: torch.Tensor
    """[S, U] int64."""
    probabilities: torch.Tensor
    """[S, A, U]."""
    expected_reward: torch.Tensor
    """[S, A]: Σ_s' T(s, a, s') R(s, a, s')."""
    start: torch.Tensor
    """[S]."""
    live: torch.Tensor
    """[S] bool: not terminal."""
    goal: torch.Tensor
    """[S] 0/1: arriving there completes the task."""

    executed_index: torch.Tensor | None = None
    """[E·S] int32: executed-action successors, E-major (when the MDP has that form)."""
    mix: torch.Tensor | None = None
    """[A, E]."""
    any_terminal: bool = True

    @cached_property
    def probabilities_to(self) -> torch.Tensor:
        """[S, U, A]: ``probabilities`` laid out for propagation; made on first use (the executed-
        action form never needs it: 240 MB at 10^6 states)."""
        return self.probabilities.transpose(1, 2).contiguous()

    @cached_property
    def goal_reward(self) -> torch.Tensor:
        """[S, A, 1]: the expected reward of 1 on reaching a goal, whose value under a policy is
        its probability of completing the task; made on first use, once per world and dtype."""
        return self.expected_next(self.goal[:, None])

    @property
    def executed_rows(self) -> torch.Tensor:
        """[E, S] int32: ``executed_index`` one row per executed action, as the compiled kernels read it."""
        assert self.executed_index is not None and self.mix is not None  # the executed-action form
        return self.executed_index.view(self.mix.shape[1], -1)

    @cached_property
    def executed_by_state(self) -> torch.Tensor:
        """[S, E] int32: ``executed_rows`` state-major, each state's successors side by side, as
        the optimality backups read them; made on first use (24 MB at 1.18·10^6 states, 5 actions)."""
        return self.executed_rows.T.contiguous()

    def expected_next(self, values: torch.Tensor) -> torch.Tensor:
        """E_{s' ~ T(s, a)}[values(s')]: [S, B] -> [S, A, B]; zero in terminal states."""
        # tensors() sets executed_index and mix together.
        if self.mix is None or self.executed_index is None:
            return torch.bmm(self.probabilities, values[self.successors])
        n_states, n_batch = values.shape
        # A 1-D gather is several times faster than a row gather when there is one column.
        source = values.reshape(-1) if n_batch == 1 else values
        gathered = source.index_select(0, self.executed_index).view(-1, n_states * n_batch)
        q = (self.mix @ gathered).view(-1, n_states, n_batch)  # [A, S, B]
        if self.any_terminal:
            q = q * self.live[None, :, None]
        return q.permute(1, 0, 2)

    def propagate(self, flow: torch.Tensor) -> torch.Tensor:
        """Next-step state mass from state-action mass: [S, A, B] -> [S, B].

        Σ_{s, a} flow(s, a) T(s, a, s'); mass in terminal states has no successors and is gone.
        """
        n_states, n_actions, n_batch = flow.shape
        out = torch.zeros(n_states, n_batch, dtype=flow.dtype, device=flow.device)
        if self.mix is None or self.executed_index is None:
            inflow = torch.bmm(self.probabilities_to, flow)  # [S, U, B]
            return out.index_add_(0, self.successors.reshape(-1), inflow.reshape(-1, n_batch))
        by_action = flow.permute(1, 0, 2).reshape(n_actions, n_states * n_batch)
        executed = (self.mix.T @ by_action).view(-1, n_states, n_batch)  # [E, S, B]
        if self.any_terminal:
            executed = executed * self.live[None, :, None]
        if n_batch == 1:
            return out.view(-1).index_add_(0, self.executed_index, executed.reshape(-1)).view(n_states, 1)
        return out.index_add_(0, self.executed_index, executed.reshape(-1, n_batch))
