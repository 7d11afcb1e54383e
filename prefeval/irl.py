"""Deep Maximum Entropy IRL (thesis Algorithms 2 and 3; Wulfmeier et al. 2015).

The reward R̂(s) is a fully connected ReLU network over state features (thesis 4.3.1), paid on
arrival in s. Each iteration, for every participant at once:

    r^n      = nn_forward(f, θ^n)                          Algorithm 2, line 3
    π^n      = soft value iteration under r^n               line 4 (MaxEnt policy)
    E[μ^n]   = propagate_policy(π^n)                        line 5, Algorithm 3
    ∂L/∂r^n  = μ_D − E[μ^n]                                 line 7
    θ^{n+1}  = Adam step on nn_backprop(∂L/∂r^n)            lines 8-9

Linear MaxEnt (Ziebart et al. 2008) is the same code with no hidden layer. The SVF losses of
thesis 4.3.2 (mean squared or absolute error between E[μ] and μ_D) backpropagate through the
soft value iteration and the propagation instead of using the closed-form gradient.

Several participants on one environment are one batched computation: every tensor carries a
participant axis, and each participant has its own network, initialised identically from the
seed so that a participant's result does not depend on who else is in the batch.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np
import torch

from prefeval.configuration import config_from_dict
from prefeval.demonstrations import DemonstrationSet
from prefeval.errors import ConfigError
from prefeval.mdp import TabularMDP
from prefeval.planning import expected_visitation, log_likelihood_terms, soft_value_iteration
from prefeval.threads import threads_for

LOSSES = ("likelihood", "svf_mse", "svf_mae")


@dataclass(frozen=True)
class IRLConfig:
    """Deep MaxEnt IRL settings. The defaults reproduce the thesis sample (see README)."""

    hidden_sizes: tuple[int, ...] = (32, 32)
    """Hidden layer widths; () is linear MaxEnt."""
    learning_rate: float = 0.01
    weight_decay: float = 1e-4
    iterations: int = 100
    """Iteration cap. Demonstrations that can never be matched exactly (sampled, stochastic)
    run to it; past about 100 iterations the reward network's output grows and π̂ gets worse
    (bench/objectworld_evd.py), so the cap doubles as early stopping."""
    tolerance: float = 1e-3
    """Stop a participant once its visitation gap (L1 of μ_D − E[μ], per step) is below this."""
    loss: str = "likelihood"
    """likelihood (the MaxEnt gradient μ_D − E[μ]) | svf_mse | svf_mae (thesis 4.3.2)."""
    seed: int = 0
    standardize_features: bool = True
    """Scale each feature to zero mean and unit variance over the states first."""
    soft_tolerance: float = 1e-6
    """Convergence tolerance of infinite-horizon soft value iteration."""
    dtype: str = "float32"

    @classmethod
    def from_dict(cls, data: dict[str, Any] | None) -> "IRLConfig":
        return config_from_dict(cls, data, section="irl")

    def check(self) -> None:
        if not all(isinstance(h, int) and not isinstance(h, bool) and h > 0 for h in self.hidden_sizes):
            raise ConfigError("irl: 'hidden_sizes' must be a list of positive integers ([] for linear MaxEnt)")
        if self.loss not in LOSSES:
            raise ConfigError(f"irl: 'loss' must be one of {', '.join(LOSSES)}, got {self.loss!r}")
        if not self.learning_rate > 0:
            raise ConfigError(f"irl: 'learning_rate' must be positive, got {self.learning_rate}")
        if self.weight_decay < 0:
            raise ConfigError(f"irl: 'weight_decay' must be >= 0, got {self.weight_decay}")
        if not (isinstance(self.iterations, int) and self.iterations >= 1):
            raise ConfigError(f"irl: 'iterations' must be a positive integer, got {self.iterations!r}")
        if self.dtype not in ("float32", "float64"):
            raise ConfigError(f"irl: 'dtype' must be float32 or float64, got {self.dtype!r}")

    @property
    def torch_dtype(self) -> torch.dtype:
        return getattr(torch, self.dtype)


@dataclass(frozen=True)
class TrainingCurve:
    """One participant's training history."""

    loss: list[float] = field(default_factory=list)
    """Per iteration: the negative log-likelihood per trajectory (or the SVF loss)."""
    visitation_gap: list[float] = field(default_factory=list)
    """Per iteration: Σ_s |μ_D(s) − E[μ](s)| divided by the steps per trajectory."""


@dataclass(frozen=True)
class IRLResult:
    """What Deep MaxEnt IRL learned from one participant's demonstrations."""

    participant: str
    learned_reward: np.ndarray
    """[S] float64: R̂(s), paid on arrival in s."""
    curve: TrainingCurve
    iterations: int
    converged: bool
    """The visitation gap fell below the tolerance before the iteration cap."""


class BatchedRewardNetwork(torch.nn.Module):
    """P independent MLPs f -> R̂(f), evaluated together with batched matrix products."""

    def __init__(self, *, n_participants: int, n_features: int, hidden_sizes: tuple[int, ...], seed: int, dtype):
        super().__init__()
        generator = torch.Generator().manual_seed(seed)
        sizes = [n_features, *hidden_sizes, 1]
        self.weights = torch.nn.ParameterList()
        self.biases = torch.nn.ParameterList()
        for fan_in, fan_out in zip(sizes[:-1], sizes[1:]):
            bound = 1.0 / math.sqrt(fan_in)  # torch.nn.Linear's default initialisation
            w = (torch.rand(1, fan_in, fan_out, generator=generator, dtype=dtype) * 2 - 1) * bound
            b = (torch.rand(1, 1, fan_out, generator=generator, dtype=dtype) * 2 - 1) * bound
            self.weights.append(torch.nn.Parameter(w.repeat(n_participants, 1, 1)))
            self.biases.append(torch.nn.Parameter(b.repeat(n_participants, 1, 1)))

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        """features [S, F] -> rewards [S, P]."""
        n_participants = self.weights[0].shape[0]
        h = features[None].expand(n_participants, -1, -1)
        last = len(self.weights) - 1
        for i, (w, b) in enumerate(zip(self.weights, self.biases)):
            h = torch.baddbmm(b, h, w)
            if i < last:
                h = torch.relu(h)
        return h[:, :, 0].T.contiguous()  # [S, P] row-major: every later gather reads rows


@dataclass(frozen=True)
class _Demos:
    """The demonstrations of a batch as tensors."""

    visitation: torch.Tensor  # [S, P] μ_D
    starts: torch.Tensor  # [S, R] start mass of each (participant, trajectory length) row
    row_participant: torch.Tensor  # [R]
    row_steps: torch.Tensor  # [R] trajectory length of each row
    n_steps: int
    steps_per_trajectory: torch.Tensor  # [P] mean length, to make the gap per step
    # Every demonstrated step, for the log-likelihood: time, state, action, participant, weight.
    step_t: torch.Tensor
    step_s: torch.Tensor
    step_a: torch.Tensor
    step_p: torch.Tensor
    step_w: torch.Tensor


def _demos_as_tensors(mdp: TabularMDP, sets: list[DemonstrationSet], dtype) -> _Demos:
    n_states = mdp.n_states
    visitation = np.stack([d.arrival_visitation(n_states) for d in sets], axis=1)
    rows = {}  # (participant, length) -> start mass [S]
    t_, s_, a_, p_, w_ = [], [], [], [], []
    for p, demo in enumerate(sets):
        weight = 1.0 / len(demo.trajectories)
        for traj in demo.trajectories:
            # Finite horizon: every trajectory spans the horizon (or ends in a terminal state).
            length = mdp.horizon if mdp.finite_horizon else len(traj)
            start = rows.setdefault((p, length), np.zeros(n_states))
            start[traj.states[0]] += weight
            t_.append(np.arange(len(traj)))
            s_.append(traj.states[:-1])
            a_.append(traj.actions)
            p_.append(np.full(len(traj), p))
            w_.append(np.full(len(traj), weight))
    keys = sorted(rows)
    as_long = lambda parts: torch.as_tensor(np.concatenate(parts), dtype=torch.long)
    return _Demos(
        visitation=torch.as_tensor(visitation, dtype=dtype),
        starts=torch.as_tensor(np.stack([rows[k] for k in keys], axis=1), dtype=dtype),
        row_participant=torch.as_tensor([k[0] for k in keys], dtype=torch.long),
        row_steps=torch.as_tensor([k[1] for k in keys], dtype=torch.long),
        n_steps=max(k[1] for k in keys),
        steps_per_trajectory=torch.as_tensor(
            [np.mean([len(t) for t in d.trajectories]) for d in sets], dtype=dtype
        ),
        step_t=as_long(t_),
        step_s=as_long(s_),
        step_a=as_long(a_),
        step_p=as_long(p_),
        step_w=torch.as_tensor(np.concatenate(w_), dtype=dtype),
    )


def _standardize(features: np.ndarray, dtype) -> torch.Tensor:
    x = torch.as_tensor(features, dtype=dtype)
    std = x.std(dim=0, unbiased=False)
    return (x - x.mean(dim=0)) / torch.where(std > 0, std, torch.ones_like(std))


def _visitation(mdp: TabularMDP, policies, demos: _Demos, n_participants: int) -> torch.Tensor:
    """E[μ] [S, P]: propagate each (participant, length) row, then sum rows per participant."""
    identity = len(demos.row_participant) == n_participants and bool(
        (demos.row_participant == torch.arange(n_participants)).all()
    )
    if identity:
        active = None if mdp.finite_horizon else demos.row_steps
    else:
        policies = [p.index_select(2, demos.row_participant) for p in policies]
        active = demos.row_steps
    rows = expected_visitation(
        mdp=mdp, policies=policies, start=demos.starts, n_steps=demos.n_steps, active_steps=active
    )
    if identity:
        return rows
    out = torch.zeros(rows.shape[0], n_participants, dtype=rows.dtype)
    return out.index_add_(1, demos.row_participant, rows)


def _negative_log_likelihood(mdp, soft, reward, demos: _Demos, n_participants: int) -> torch.Tensor:
    """[P] −Σ_t log π_t(a_t | s_t), averaged over each participant's trajectories."""
    log_p = log_likelihood_terms(
        mdp=mdp, solution=soft, state_reward=reward, steps=demos.step_t,
        states=demos.step_s, actions=demos.step_a, columns=demos.step_p,
    )
    total = torch.zeros(n_participants, dtype=log_p.dtype)
    return total.index_add_(0, demos.step_p, -log_p * demos.step_w)


def learn_rewards(
    *,
    mdp: TabularMDP,
    demonstrations: list[DemonstrationSet],
    config: IRLConfig = IRLConfig(),
    progress: Callable[[int, int], None] | None = None,
) -> list[IRLResult]:
    """Learn R̂ for every demonstration set at once; returns one result per set, in order.

    ``progress(iteration, n_active)`` is called after every iteration.
    """
    config.check()
    if not demonstrations:
        return []
    with threads_for(mdp.n_states * mdp.n_actions * len(demonstrations)):
        return _learn_rewards(mdp, demonstrations, config, progress)


def _learn_rewards(mdp, demonstrations, config, progress) -> list[IRLResult]:
    dtype = config.torch_dtype
    n_participants = len(demonstrations)
    features = _standardize(mdp.features, dtype) if config.standardize_features else torch.as_tensor(
        mdp.features, dtype=dtype
    )
    demos = _demos_as_tensors(mdp, demonstrations, dtype)
    network = BatchedRewardNetwork(
        n_participants=n_participants,
        n_features=mdp.n_features,
        hidden_sizes=config.hidden_sizes,
        seed=config.seed,
        dtype=dtype,
    )
    optimizer = torch.optim.Adam(network.parameters(), lr=config.learning_rate, weight_decay=config.weight_decay)
    active = torch.ones(n_participants, dtype=torch.bool)
    frozen = [p.detach().clone() for p in network.parameters()]
    curves = [TrainingCurve() for _ in demonstrations]
    iterations = [config.iterations] * n_participants
    converged = [False] * n_participants
    svf = config.loss != "likelihood"
    warm_values = None  # infinite horizon: start soft value iteration where the last one ended

    for iteration in range(1, config.iterations + 1):
        with torch.no_grad():
            for snapshot, parameter in zip(frozen, network.parameters()):
                snapshot[active] = parameter[active]
        reward = network(features)  # line 3: r^n = nn_forward(f, θ^n)
        with torch.set_grad_enabled(svf):
            soft = soft_value_iteration(  # line 4: the MaxEnt policy under r^n
                mdp=mdp,
                state_reward=reward if svf else reward.detach(),
                tolerance=config.soft_tolerance,
                initial_values=warm_values,
            )
            if not (svf or mdp.finite_horizon):
                warm_values = soft.values
            visitation = _visitation(mdp, soft.policies, demos, n_participants)  # line 5, Algorithm 3
        difference = visitation - demos.visitation
        optimizer.zero_grad(set_to_none=False)
        mask = active.to(dtype)
        if svf:  # thesis 4.3.2: SVF error as the loss, differentiated through the planner
            per_participant = (difference**2).mean(0) if config.loss == "svf_mse" else difference.abs().mean(0)
            (per_participant * mask).sum().backward()
            loss = per_participant.detach()
        else:  # line 7: ∂L/∂r = μ_D − E[μ]; we descend on −L, hence E[μ] − μ_D
            reward.backward(difference * mask)
            loss = _negative_log_likelihood(mdp, soft, reward, demos, n_participants)
        gap = difference.detach().abs().sum(0) / demos.steps_per_trajectory

        for p in torch.nonzero(active).flatten().tolist():
            curves[p].loss.append(float(loss[p]))
            curves[p].visitation_gap.append(float(gap[p]))
            if not math.isfinite(curves[p].loss[-1]):
                raise FloatingPointError(
                    f"participant {demonstrations[p].participant}: the IRL diverged at iteration {iteration} "
                    "(non-finite loss); lower irl.learning_rate"
                )
            if gap[p] < config.tolerance:
                active[p] = False
                converged[p] = True
                iterations[p] = iteration
        if progress is not None:
            progress(iteration, int(active.sum()))
        if not active.any():
            break
        optimizer.step()  # lines 8-9
        with torch.no_grad():  # participants that stopped keep the weights they stopped with
            for snapshot, parameter in zip(frozen, network.parameters()):
                parameter[~active] = snapshot[~active]

    with torch.no_grad():
        learned = network(features).to(torch.float64).numpy()
    return [
        IRLResult(
            participant=d.participant,
            learned_reward=learned[:, p].copy(),
            curve=curves[p],
            iterations=iterations[p],
            converged=converged[p],
        )
        for p, d in enumerate(demonstrations)
    ]
