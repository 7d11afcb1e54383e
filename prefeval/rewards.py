"""What a learned reward R̂ is a function of: the study setting ``reward_inputs``.

    state         r(s′), paid on arrival in s′         array [S]
    state_action  r(s, a), paid for acting a in s      array [S, A]
    transition    r(s, a, s′), paid for each outcome   array [S, A, U], aligned with
                                                       ``mdp.successors`` / ``mdp.probabilities``

A state reward cannot tell a move into a wall (Stay's −1 in the coin world) from a free move
that ends in the same state: only r(s, a) and r(s, a, s′) can (the thesis's R is on actions
and transitions; imitation's reward nets default to r(s, a), Christiano et al. learn r̂(o, a)).

The reward network sees the state features (state), the state features and a one-hot action
(state_action), or those and the next state's features (transition): one input row per
entry of the reward array, rows in the array's row-major order.

Planning reads every shape as one expected reward per step,

    Q_t(s, a) = r̄(s, a) + Σ_{s′} T(s′ | s, a) (r_arr(s′) + γ V_{t+1}(s′)),

with r̄ = 0 and r_arr = r for a state reward, r̄ = r(s, a) and no arrival term for an action
reward, and r̄(s, a) = Σ_u T(s, a, u) r(s, a, u) for a transition reward. Terminal states do
not act: an action reward there is never paid.

Arrays with a batch axis (B participants or ensemble members) put it last: [S, B], [S, A, B],
[S, A, U, B].
"""

from __future__ import annotations

import numpy as np
import torch

from prefeval.configuration import REWARD_INPUTS as REWARD_INPUTS  # named where the schema reads it
from prefeval.errors import ConfigError
from prefeval.mdp import TabularMDP


def check_reward_inputs(value: object) -> str:
    """``value`` if it names a reward input, else a ConfigError saying which do."""
    if value not in REWARD_INPUTS:
        raise ConfigError(f"'reward_inputs' must be one of {', '.join(REWARD_INPUTS)}, got {value!r}")
    return str(value)


def reward_shape(mdp: TabularMDP, reward_inputs: str) -> tuple[int, ...]:
    """The shape of one learned reward: (S,), (S, A) or (S, A, U)."""
    if reward_inputs == "state":
        return (mdp.n_states,)
    if reward_inputs == "state_action":
        return (mdp.n_states, mdp.n_actions)
    check_reward_inputs(reward_inputs)
    return (mdp.n_states, mdp.n_actions, mdp.successors.shape[1])


def inputs_of(mdp: TabularMDP, reward: np.ndarray | torch.Tensor, *, batched: bool) -> str:
    """Which reward inputs an array is, from its number of axes (``batched``: the last is a batch)."""
    kinds = {1: "state", 2: "state_action", 3: "transition"}
    n_axes = reward.ndim - (1 if batched else 0)
    if n_axes not in kinds or tuple(reward.shape[:n_axes]) != reward_shape(mdp, kinds[n_axes]):
        raise ValueError(
            f"a learned reward of shape {list(reward.shape)} fits none of [S], [S, A], [S, A, U]"
            f"{' (and a batch axis)' if batched else ''} for S, A, U = {mdp.n_states}, {mdp.n_actions}, "
            f"{mdp.successors.shape[1]}"
        )
    return kinds[n_axes]


def network_inputs(*, mdp: TabularMDP, state_features: torch.Tensor, reward_inputs: str) -> torch.Tensor:
    """The reward network's input, one row per entry of the reward array: [S, F] (state),
    [S·A, F + A] (state_action: features ⊕ one-hot action), [S·A·U, 2F + A] (transition:
    ⊕ the features of ``successors[s, u]``). ``state_features`` [S, F] as the learner prepared
    them (standardised or not); the one-hot action is 0/1 either way."""
    if reward_inputs == "state":
        return state_features
    n_states, n_actions = mdp.n_states, mdp.n_actions
    n_features = state_features.shape[1]
    actions = torch.eye(n_actions, dtype=state_features.dtype, device=state_features.device)
    here = state_features[:, None, :].expand(n_states, n_actions, n_features)
    if reward_inputs == "state_action":
        return torch.cat([here, actions[None].expand(n_states, -1, -1)], dim=2).reshape(n_states * n_actions, -1)
    check_reward_inputs(reward_inputs)
    n_slots = mdp.successors.shape[1]
    shape = (n_states, n_actions, n_slots)
    successors = torch.as_tensor(mdp.successors, device=state_features.device)
    there = state_features[successors][:, None].expand(*shape, n_features)  # [S, A, U, F]
    parts = [here[:, :, None].expand(*shape, n_features), actions[None, :, None].expand(*shape, n_actions), there]
    return torch.cat(parts, dim=3).reshape(n_states * n_actions * n_slots, -1)


def action_reward(*, mdp: TabularMDP, reward: torch.Tensor) -> torch.Tensor:
    """r̄(s, a) [S, A, B] of an action [S, A, B] or transition [S, A, U, B] reward: what is paid,
    in expectation, for acting a in s; zero in terminal states, which do not act."""
    tensors = mdp.tensors(reward.dtype, reward.device)
    if reward.dim() == 4:
        return (tensors.probabilities[..., None] * reward).sum(dim=2)
    if not tensors.any_terminal:
        return reward
    return reward * tensors.live[:, None, None]


def expected_reward(*, mdp: TabularMDP, reward: torch.Tensor) -> torch.Tensor:
    """The expected reward [S, A, B] of acting a in s, for planning, of a learned reward of any
    of the three shapes with a batch axis ([S, B], [S, A, B] or [S, A, U, B])."""
    if inputs_of(mdp, reward, batched=True) == "state":
        return mdp.tensors(reward.dtype, reward.device).expected_next(reward)
    return action_reward(mdp=mdp, reward=reward)


def slot_reward(*, mdp: TabularMDP, reward: np.ndarray) -> np.ndarray:
    """[S, A, U] float64: one learned reward ([S], [S, A] or [S, A, U], no batch axis) as paid
    for each (s, a, successor slot), the layout of ``mdp.rewards`` (for sampled returns)."""
    reward = np.asarray(reward, dtype=np.float64)
    shape = reward_shape(mdp, "transition")
    kind = inputs_of(mdp, reward, batched=False)
    if kind == "state":
        out = np.broadcast_to(reward[mdp.successors][:, None, :], shape)
    elif kind == "state_action":
        out = np.broadcast_to(reward[:, :, None], shape)
    else:
        out = reward
    paid: np.ndarray = np.where(mdp.terminal[:, None, None], 0.0, out)
    return paid


def step_entries(
    *, mdp: TabularMDP, states: np.ndarray, actions: np.ndarray, reward_inputs: str
) -> np.ndarray:
    """[L] the flat index, into a reward array of ``reward_inputs`` (row-major, no batch axis), of
    what each step s_t -a_t-> s_{t+1} of a trajectory is paid: s_{t+1}, (s_t, a_t) or
    (s_t, a_t, slot of s_{t+1}). ``states`` [L + 1], ``actions`` [L]."""
    here, there = np.asarray(states[:-1], dtype=np.int64), np.asarray(states[1:], dtype=np.int64)
    if reward_inputs == "state":
        return there
    pairs: np.ndarray = here * mdp.n_actions + np.asarray(actions, dtype=np.int64)
    if reward_inputs == "state_action":
        return pairs
    check_reward_inputs(reward_inputs)
    slot = np.argmax((mdp.successors[here] == there[:, None]) & (mdp.probabilities[here, actions] > 0), axis=1)
    entries: np.ndarray = pairs * mdp.successors.shape[1] + slot
    return entries
