"""Deep Maximum Entropy IRL (thesis Algorithms 2 and 3; Wulfmeier et al. 2015).

The reward R̂(s) is a fully connected ReLU network over state features (thesis 4.3.1), paid on
arrival in s. Each iteration, for every participant at once:

    r^n      = nn_forward(f, θ^n)                          Algorithm 2, line 3
    π^n      = soft value iteration under r^n               line 4 (MaxEnt policy)
    E[μ^n]   = propagate_policy(π^n)                        line 5, Algorithm 3
    ∂L/∂r^n  = μ_D − E[μ^n]      (finite horizon)           line 7 (with slip: see below)
             = Σ_t w_t T(·|s_t, a_t) + D^n(ρ)   (discounted infinite horizon, see below)
    θ^{n+1}  = Adam step on nn_backprop(∂L/∂r^n)            lines 8-9

L = Σ_t w_t log π(a_t | s_t) is the log-likelihood of the demonstrated steps (w_t = 1 / the
participant's number of trajectories); what is logged is −L, and the step descends on it.

With a finite horizon the step is the thesis' μ_D − E[μ], E[μ] propagated over the horizon:
the exact ∂L/∂r when γ = 1 and every demonstrated step is deterministic (the tests check it by
finite differences). Where a step slips, μ_D − E[μ] equals ∂L/∂r only in expectation over the
outcomes, and following it raised the logged loss (bench/'s slip map, 10 optimal teachers: a
mean of 2.6 after 20 iterations, 104 after 100, 1,175 after 200) while π̂ drifted from π*.
From log π_t(a|s) = Q_t(s, a) − V_t(s), Q_t(s, a) = E_{s'}[r(s') + V_{t+1}(s')] and
∂V_t(s)/∂r = D_t(e_s), the arrival visitation of mass at s from step t on, the exact step is

    ∂L/∂r = Σ_t w_t T(·|s_t, a_t) − D_0(start) − Σ_{t≥1} D_t(ρ_t),
    ρ_t = Σ_{steps at t−1} w (T(·|s_{t−1}, a_{t−1}) − e_{s_t}),

one propagation of E[μ]'s start mass with −ρ_t added before step t (planning.Injections),
built once from the slipped steps; a deterministic step adds exactly nothing, so the coin
world without slip takes the thesis's step bit for bit. γ < 1 with a horizon is left out of it
(soft value iteration discounts, the step does not), as the thesis has it.

With no horizon and γ < 1, μ_D − E[μ] (E[μ] undiscounted over the demonstration length) is not
the gradient of L: its cosine with it is 0.5 to 0.96 on the small worlds of the tests. There,
from Q(s, a) = E_{s'}[r(s') + γ V(s')] and V = logsumexp_a Q, ∂V(s)/∂r is the discounted
arrival visitation d_s = Σ_{k≥1} γ^{k−1} P_π(s_k = · | s_0 = s), and the step is exact:

    ∂L/∂r = Σ_t w_t T(·|s_t, a_t) + D(ρ),    ρ = Σ_t w_t (γ T(·|s_t, a_t) − e_{s_t}),

with D(ρ) = Σ_{k≥1} γ^{k−1} ρ P_π^k one discounted propagation of the signed start mass ρ
(the "E[μ]" of line 5 in that case; terminal states absorb). The first term is μ_D in a
deterministic world and its expectation under T in a stochastic one. ρ and the first term
depend only on the demonstrations and T and are built once; the propagation runs each
iteration, truncated once the terms it leaves out are below the soft value tolerance. The
visitation gap (logged, and the stopping rule) is the L1 norm of the step per demonstrated
step in both cases: |μ_D − E[μ]| with a finite horizon, its discounted analogue without.

Rewards on actions and transitions (``reward_inputs``, prefeval.rewards): the network reads the
state features with a one-hot action (r(s, a)), and the next state's features (r(s, a, s′)),
and soft value iteration adds r̄(s, a) = Σ_u T(s, a, u) r(s, a, u) (r(s, a) itself) to Q. From
Q(s, a) = r̄(s, a) + E_{s'}[γ V(s')], ∂V(s)/∂r̄(x, b) is the discounted state-action visitation
from s counted from k = 0, so the same steps give

    ∂L/∂r̄(s, a) = μ_D(s, a) − E[μ(s, a)]                       (finite horizon; E over t < H)
                 = μ_D(s, a) + π(a | s) (ρ + γ D(ρ))(s)          (discounted, live s)

with μ_D(s, a) = Σ_t w_t e_{(s_t, a_t)}, ρ and D as above (ρ + γ D(ρ) = Σ_{k≥0} γ^k ρ P_π^k),
and ∂L/∂r(s, a, u) = T(s, a, u) ∂L/∂r̄(s, a). With slip, the finite-horizon E[μ(s, a)] takes
the same −ρ_t before each step (the paid action's own term is exact); the tests check every
case by finite differences.
These run as torch ops (the compiled kernels take state rewards only).

Linear MaxEnt (Ziebart et al. 2008) is the same code with no hidden layer. The SVF losses of
thesis 4.3.2 (mean squared or absolute error between E[μ] and μ_D) backpropagate through the
soft value iteration and the propagation instead of using the closed-form gradient.

Several participants on one environment are one batched computation: every tensor carries a
participant axis, and each participant has its own network, initialised identically from the
seed so that a participant's result does not depend on who else is in the batch.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
import torch

from prefeval.configuration import config_from_dict
from prefeval.demonstrations import DemonstrationSet
from prefeval.errors import ConfigError, DivergenceError
from prefeval.mdp import TabularMDP
from prefeval.planning import (
    Injections,
    SoftSolution,
    ValuePolicies,
    expected_action_visitation,
    expected_visitation,
    log_likelihood_terms,
    soft_value_iteration,
)
from prefeval.rewards import action_reward, check_reward_inputs, network_inputs, reward_shape
from prefeval.threads import threads_for

LOSSES = ("likelihood", "svf_mse", "svf_mae")
DEVICES = ("auto", "cpu", "cuda")
AUTO_MEANS = "the device auto stands for (a worker's PREFEVAL_DEVICE)"


def resolve_device(device: str, *, where: str = "irl: 'device'") -> torch.device:
    """auto | cpu | cuda -> the torch device; auto is cuda when torch sees one, else cpu; cuda
    without a CUDA device is an error, not a fallback. What auto means is no state of this
    module: a caller that means something else by it says so (``IRLConfig.with_auto_device``)."""
    if device not in DEVICES:
        raise ConfigError(f"{where} must be one of {', '.join(DEVICES)}, got {device!r}")
    if device == "auto":
        device = "cuda" if torch.cuda.is_available() else "cpu"
    if device == "cuda" and not torch.cuda.is_available():
        build = f"a CUDA {torch.version.cuda} build" if torch.version.cuda else "a CPU-only build"
        raise ConfigError(
            f"{where} is cuda, but torch ({torch.__version__}, {build}) sees no CUDA device; use cpu or auto"
        )
    return torch.device(device)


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
    """Stop a participant once its visitation gap (the L1 norm of the log-likelihood gradient
    ∂L/∂r per step: |μ_D − E[μ]| with a finite horizon, its discounted analogue without one;
    |μ_D − E[μ]| for the SVF losses) is below this."""
    loss: str = "likelihood"
    """likelihood (the exact gradient of the log-likelihood: μ_D − E[μ] with a finite horizon,
    the discounted form of the module docstring without) | svf_mse | svf_mae (thesis 4.3.2)."""
    seed: int = 0
    standardize_features: bool = True
    """Scale each feature to zero mean and unit variance over the states first."""
    soft_tolerance: float = 1e-6
    """Convergence tolerance of infinite-horizon soft value iteration."""
    dtype: str = "float32"
    device: str = "auto"
    """auto | cpu | cuda: where every tensor of planning and IRL lives. auto is cuda when torch
    sees a GPU, else cpu, unless the caller says what it means (``with_auto_device``: a worker's
    PREFEVAL_DEVICE); cuda without one is refused."""

    @classmethod
    def from_dict(cls, data: dict[str, Any] | None) -> IRLConfig:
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
        resolve_device(self.device)

    def with_auto_device(self, auto: str) -> IRLConfig:
        """This config with ``device: auto`` read as ``auto`` (cpu, cuda, or auto itself): what the
        caller says auto means where it runs. An explicit cpu or cuda is kept as it is."""
        if self.device != "auto":
            return self
        resolve_device(auto, where=AUTO_MEANS)  # refused here, naming where auto's meaning came from
        return replace(self, device=auto)

    @property
    def torch_device(self) -> torch.device:
        return resolve_device(self.device)

    @property
    def torch_dtype(self) -> torch.dtype:
        dtype: torch.dtype = getattr(torch, self.dtype)
        return dtype


@dataclass(frozen=True)
class TrainingCurve:
    """One participant's training history."""

    loss: list[float] = field(default_factory=list)
    """Per iteration: the negative log-likelihood per trajectory (or the SVF loss)."""
    visitation_gap: list[float] = field(default_factory=list)
    """Per iteration: Σ_s |∂L/∂r(s)| divided by the steps per trajectory, L the log-likelihood
    (Σ over the entries of r(s, a) or r(s, a, s′) for those rewards).
    With a finite horizon that is Σ_s |μ_D(s) − E[μ](s)|; with a discounted infinite horizon it
    is the L1 norm of Σ_t w_t T(·|s_t, a_t) + D(ρ) (module docstring), the discounted analogue.
    The SVF losses log Σ_s |μ_D(s) − E[μ](s)|, E[μ] undiscounted over the demonstration length."""
    comparison_loss: list[float] = field(default_factory=list)
    """Per iteration: the Bradley–Terry cross-entropy per answer (prefeval.comparisons); empty
    when R̂ was learned from demonstrations alone."""


@dataclass(frozen=True)
class IRLResult:
    """What Deep MaxEnt IRL learned from one participant's demonstrations."""

    participant: str
    learned_reward: np.ndarray
    """float64 R̂: [S] r(s) paid on arrival in s, [S, A] r(s, a) or [S, A, U] r(s, a, s′)
    (aligned with ``mdp.successors``), by ``reward_inputs`` (prefeval.rewards)."""
    curve: TrainingCurve
    iterations: int
    converged: bool
    """The visitation gap fell below the tolerance before the iteration cap."""


EACH_NETWORK_STATES = 4_096
"""States from which the reward networks run one by one on the CPU (``each_network``): the
first size measured where that is faster at every batch (at 1,024 states the batched
products still win for 3 networks, 1.15×; below, for every batch of more than one). The
world's size decides, never the batch: the two paths round differently."""
CHUNK_STATES = 16_384
"""States per chunk of the reward network's passes on the CPU (``BatchedRewardNetwork.chunked``):
at one participant its [S, 32] activations are 2 MB, within the L2 cache."""


class BatchedRewardNetwork(torch.nn.Module):
    """P independent MLPs f -> R̂(f), evaluated together with batched matrix products."""

    def __init__(
        self, *, n_participants: int, n_features: int, hidden_sizes: tuple[int, ...], seed: int, dtype: torch.dtype,
        members: int = 1,
    ) -> None:
        """``members`` > 1 makes an ensemble per participant: column p·members + k is member k of
        participant p, initialised from ``seed + k`` (every participant's member k alike)."""
        super().__init__()
        generators = [torch.Generator().manual_seed(seed + k) for k in range(members)]
        sizes = [n_features, *hidden_sizes, 1]
        self.weights = torch.nn.ParameterList()
        self.biases = torch.nn.ParameterList()
        for fan_in, fan_out in itertools.pairwise(sizes):
            bound = 1.0 / math.sqrt(fan_in)  # torch.nn.Linear's default initialisation
            w, b = [], []
            for generator in generators:
                w.append((torch.rand(1, fan_in, fan_out, generator=generator, dtype=dtype) * 2 - 1) * bound)
                b.append((torch.rand(1, 1, fan_out, generator=generator, dtype=dtype) * 2 - 1) * bound)
            self.weights.append(torch.nn.Parameter(torch.cat(w).repeat(n_participants, 1, 1)))
            self.biases.append(torch.nn.Parameter(torch.cat(b).repeat(n_participants, 1, 1)))

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        """features [S, F] -> rewards [S, P · members]: network by network (``each_network``) on
        the CPU from EACH_NETWORK_STATES states, else as batched matrix products."""
        if features.device.type == "cpu" and features.shape[0] >= EACH_NETWORK_STATES:
            return self.each_network(features)
        n_networks = self.weights[0].shape[0]
        # A lone network runs as a batch of two views of itself: torch's matrix products take
        # another path for a batch of one, which rounds differently, and a participant's R̂
        # must not depend on who else is in its batch (the second column's gradient is zero).
        rows = max(n_networks, 2)
        h = features[None].expand(rows, -1, -1)
        last = len(self.weights) - 1
        for i, (w, b) in enumerate(zip(self.weights, self.biases)):
            h = torch.baddbmm(b.expand(rows, -1, -1), h, w.expand(rows, -1, -1))
            if i < last:
                h = torch.relu_(h)  # in place: baddbmm keeps its inputs, not its output
        return h[:n_networks, :, 0].T.contiguous()  # [S, P] row-major: every later gather reads rows

    def each_network(self, features: torch.Tensor) -> torch.Tensor:
        """The networks one by one, each a chain of 2-D matrix products of its own (the chunked
        passes of a large world use it too). A network's numbers then depend on nothing but
        itself, so a lone network needs no second view of itself; from a few thousand states
        it is also faster than the batched products, whose broadcast features take a slow path
        (forward and backward at 16,384 states: 3.4× at one network, 1.7× at 3, 2.0× at 48)."""
        last = len(self.weights) - 1
        columns = []
        for k in range(self.weights[0].shape[0]):
            h = features
            for i, (w, b) in enumerate(zip(self.weights, self.biases)):
                h = torch.addmm(b[k, 0], h, w[k])
                if i < last:
                    h = torch.relu_(h)
            columns.append(h[:, 0])
        return torch.stack(columns, dim=1)  # [S, P] row-major, as forward's

    def chunked(self, features: torch.Tensor) -> bool:
        """Whether ``rewards`` and ``accumulate_gradient`` go by chunks of states, network by
        network (``each_network``): on the CPU beyond CHUNK_STATES, where the [P, S, width]
        activations of one pass no longer fit a cache and writing and reading them back costs
        more than computing them twice. The world's size alone decides, never the batch."""
        return features.device.type == "cpu" and features.shape[0] > CHUNK_STATES

    def rewards(self, features: torch.Tensor) -> torch.Tensor:
        """features [S, F] -> rewards [S, P], outside autograd (``accumulate_gradient`` recomputes what it needs)."""
        with torch.no_grad():
            if not self.chunked(features):
                return self.forward(features)
            return torch.cat([self.each_network(part) for part in features.split(CHUNK_STATES)])

    def accumulate_gradient(self, features: torch.Tensor, reward_gradient: torch.Tensor) -> None:
        """Adds ∂L/∂θ = Σ_s ∂L/∂r(s) ∂r(s)/∂θ to the parameters' gradients for ∂L/∂r
        ``reward_gradient`` [S, P], recomputing the forward pass one chunk of states at a time."""
        with torch.enable_grad():
            for part, gradient in zip(features.split(CHUNK_STATES), reward_gradient.split(CHUNK_STATES), strict=True):
                self.each_network(part).backward(gradient)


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
    # Discounted infinite horizon only (None with a finite horizon): the two parts of the exact
    # log-likelihood gradient that depend only on the demonstrations and T (module docstring).
    arrival: torch.Tensor | None = None  # [S, P] Σ_t w_t T(·|s_t, a_t)
    signed_start: torch.Tensor | None = None  # [S, P] ρ = Σ_t w_t (γ T(·|s_t, a_t) − e_{s_t})
    propagation_steps: int = 0  # terms of D(ρ) kept
    action_visitation: torch.Tensor | None = None  # [S, A, P] μ_D(s, a) = Σ_t w_t e_{(s_t, a_t)}; action rewards
    # Finite horizon in a world that slips (None where every demonstrated step is deterministic):
    # the signed mass added to E[μ]'s propagation before step t (``Injections``), and the
    # arrival term's correction Σ_t w_t (T(·|s_t, a_t) − e_{s_{t+1}}) [S, P] (module docstring).
    injections: Injections | None = None
    expected_arrival_correction: torch.Tensor | None = None


def _propagation_steps(discount: float, mass: float, tolerance: float) -> int:
    """The fewest terms K ≥ 1 of D(ρ) = Σ_{k≥1} γ^{k−1} ρ P_π^k such that the terms left out,
    each of L1 norm at most γ^{k−1} ``mass`` (mass = |ρ|_1), add up to at most ``tolerance``:
    γ^K mass / (1 − γ) ≤ tolerance."""
    if discount <= 0.0 or mass <= 0.0:
        return 1
    return max(1, math.ceil(math.log(tolerance * (1.0 - discount) / mass) / math.log(discount)))


def _demos_as_tensors(
    mdp: TabularMDP, sets: list[DemonstrationSet], dtype: torch.dtype, propagation_tolerance: float = 1e-6,
    device: torch.device | str = "cpu", reward_inputs: str = "state",
) -> _Demos:
    """``propagation_tolerance``: infinite horizon, the most that truncating D(ρ) may leave out
    of the gradient's L1 norm per step (the unit of the visitation gap). ``reward_inputs`` other
    than state also builds μ_D(s, a)."""
    n_states = mdp.n_states
    visitation = np.stack([d.arrival_visitation(n_states) for d in sets], axis=1)
    rows: dict[tuple[int, int], np.ndarray] = {}  # (participant, length) -> start mass [S]
    t_: list[np.ndarray] = []
    s_: list[np.ndarray] = []
    a_: list[np.ndarray] = []
    p_: list[np.ndarray] = []
    w_: list[np.ndarray] = []
    n_: list[np.ndarray] = []  # the state each step arrived in
    for participant, demo in enumerate(sets):
        weight = 1.0 / len(demo.trajectories)
        for traj in demo.trajectories:
            # Finite horizon: every trajectory spans the horizon (or ends in a terminal state).
            length = mdp.horizon if mdp.horizon is not None else len(traj)
            start = rows.setdefault((participant, length), np.zeros(n_states))
            start[traj.states[0]] += weight
            t_.append(np.arange(len(traj)))
            s_.append(traj.states[:-1])
            n_.append(traj.states[1:])
            a_.append(traj.actions)
            p_.append(np.full(len(traj), participant))
            w_.append(np.full(len(traj), weight))
    keys = sorted(rows)
    steps_per_trajectory = np.array([np.mean([len(t) for t in d.trajectories]) for d in sets])
    arrival: torch.Tensor | None = None
    signed_start: torch.Tensor | None = None
    propagation_steps = 0
    if not mdp.finite_horizon:
        n_participants = len(sets)
        s, a, p, w = (np.concatenate(x) for x in (s_, a_, p_, w_))
        successors = mdp.successors[s]  # [N, U]

        def flat(states: np.ndarray, columns: np.ndarray) -> np.ndarray:
            flat_index: np.ndarray = (states * n_participants + columns).reshape(-1)
            return flat_index

        arrival_mass = np.bincount(
            flat(successors, p[:, None]), weights=(w[:, None] * mdp.probabilities[s, a]).reshape(-1),
            minlength=n_states * n_participants,
        ).reshape(n_states, n_participants)
        departure = np.bincount(flat(s, p), weights=w, minlength=n_states * n_participants)
        signed_mass = mdp.discount * arrival_mass - departure.reshape(n_states, n_participants)
        mass = float((np.abs(signed_mass).sum(axis=0) / np.maximum(steps_per_trajectory, 1)).max())
        propagation_steps = _propagation_steps(mdp.discount, mass, propagation_tolerance)
        arrival = torch.as_tensor(arrival_mass, dtype=dtype, device=device)
        signed_start = torch.as_tensor(signed_mass, dtype=dtype, device=device)

    injections: Injections | None = None
    correction: torch.Tensor | None = None
    if mdp.finite_horizon:
        injections, correction = _slip_injections(
            mdp, tuple(np.concatenate(x) for x in (t_, s_, a_, n_, p_, w_)), len(sets), dtype, device
        )

    def as_long(parts: list[np.ndarray]) -> torch.Tensor:
        return torch.as_tensor(np.concatenate(parts), dtype=torch.long, device=device)

    action_visitation = None
    if reward_inputs != "state":
        s, a, p, w = (np.concatenate(x) for x in (s_, a_, p_, w_))
        flat_index = (s * mdp.n_actions + a) * len(sets) + p
        counts = np.bincount(flat_index, weights=w, minlength=mdp.n_states * mdp.n_actions * len(sets))
        action_visitation = torch.as_tensor(
            counts.reshape(mdp.n_states, mdp.n_actions, len(sets)), dtype=dtype, device=device
        )

    return _Demos(
        visitation=torch.as_tensor(visitation, dtype=dtype, device=device),
        starts=torch.as_tensor(np.stack([rows[k] for k in keys], axis=1), dtype=dtype, device=device),
        row_participant=torch.as_tensor([k[0] for k in keys], dtype=torch.long, device=device),
        row_steps=torch.as_tensor([k[1] for k in keys], dtype=torch.long, device=device),
        n_steps=max(k[1] for k in keys),
        steps_per_trajectory=torch.as_tensor(steps_per_trajectory, dtype=dtype, device=device),
        step_t=as_long(t_),
        step_s=as_long(s_),
        step_a=as_long(a_),
        step_p=as_long(p_),
        step_w=torch.as_tensor(np.concatenate(w_), dtype=dtype, device=device),
        arrival=arrival,
        signed_start=signed_start,
        propagation_steps=propagation_steps,
        action_visitation=action_visitation,
        injections=injections,
        expected_arrival_correction=correction,
    )


def _slip_injections(
    mdp: TabularMDP, steps: tuple[np.ndarray, ...], n_participants: int, dtype: torch.dtype,
    device: torch.device | str,
) -> tuple[Injections | None, torch.Tensor | None]:
    """Finite horizon: for every demonstrated step (t, s_t, a_t → s_{t+1}) with steps left after
    it, the mass w (e_{s_{t+1}} − T(·|s_t, a_t)) to add before step t + 1 of E[μ]'s propagation,
    summed per (step, state, participant); and the arrival term's correction Σ w (T − e) over
    every step. Both are 0 where every demonstrated step is deterministic (T(s_{t+1}|s_t, a_t) =
    1): then (None, None), and the step is the thesis's μ_D − E[μ] bit for bit."""
    t, s, a, nxt, p, w = steps
    assert mdp.horizon is not None  # finite horizon only
    n_states = mdp.n_states
    slipped = mdp.probabilities[s, a].max(axis=1) < 1.0  # a deterministic step adds nothing
    if not slipped.any():
        return None, None
    t, s, a, nxt, p, w = (x[slipped] for x in (t, s, a, nxt, p, w))
    # Each step's row: +w at s_{t+1}, −w T(u | s_t, a_t) at every successor u.
    states = np.concatenate([nxt[:, None], mdp.successors[s]], axis=1)  # [N, 1 + U]
    mass = np.concatenate([w[:, None], -w[:, None] * mdp.probabilities[s, a]], axis=1)
    flat = states * n_participants + p[:, None]
    total = np.bincount(flat.reshape(-1), weights=mass.reshape(-1), minlength=n_states * n_participants)
    correction = torch.as_tensor(-total.reshape(n_states, n_participants), dtype=dtype, device=device)
    later = t + 1 < mdp.horizon  # a step at the horizon leaves nothing to propagate
    keys = ((t[later, None] + 1) * (n_states * n_participants) + flat[later]).reshape(-1)
    unique, inverse = np.unique(keys, return_inverse=True)
    summed = np.bincount(inverse, weights=mass[later].reshape(-1), minlength=len(unique))
    kept = summed != 0.0
    unique, summed = unique[kept], summed[kept]
    at_step, index = np.divmod(unique, n_states * n_participants)
    bounds = np.searchsorted(at_step, np.arange(mdp.horizon + 1))
    injections = Injections(
        index=torch.as_tensor(index, dtype=torch.long, device=device),
        mass=torch.as_tensor(summed, dtype=dtype, device=device),
        bounds=tuple(int(b) for b in bounds),
    )
    return injections, correction


def standardize(features: np.ndarray, dtype: torch.dtype) -> torch.Tensor:
    """Each feature to zero mean and unit variance over the states (a constant one stays)."""
    x = torch.as_tensor(features, dtype=dtype)
    std = x.std(dim=0, unbiased=False)
    return (x - x.mean(dim=0)) / torch.where(std > 0, std, torch.ones_like(std))


def _visitation(
    mdp: TabularMDP, policies: Sequence[torch.Tensor], demos: _Demos, n_participants: int, actions: bool = False,
    injections: Injections | None = None,
) -> torch.Tensor:
    """E[μ] [S, P]: propagate each (participant, length) row, then sum rows per participant.
    ``actions``: the state-action visitation E[μ(s, a)] [S, A, P] instead. ``injections``
    (columns = participants; finite horizon, where rows are participants): signed mass added
    before the steps."""
    identity = len(demos.row_participant) == n_participants and bool(
        (demos.row_participant == torch.arange(n_participants, device=demos.row_participant.device)).all()
    )
    if identity:
        active = None if mdp.finite_horizon else demos.row_steps
    else:
        if isinstance(policies, ValuePolicies):
            policies = policies.columns(demos.row_participant)
        else:
            policies = [p.index_select(2, demos.row_participant) for p in policies]
        active = demos.row_steps
    assert injections is None or identity
    propagation = expected_action_visitation if actions else expected_visitation
    rows = propagation(
        mdp=mdp, policies=policies, start=demos.starts, n_steps=demos.n_steps, active_steps=active,
        injections=injections,
    )
    if identity:
        return rows
    out = torch.zeros(*rows.shape[:-1], n_participants, dtype=rows.dtype, device=rows.device)
    return out.index_add_(rows.dim() - 1, demos.row_participant, rows)


def _discounted_propagation(mdp: TabularMDP, policy: torch.Tensor, start: torch.Tensor, n_steps: int) -> torch.Tensor:
    """D(ρ) = Σ_{k=1}^{n_steps} γ^{k−1} ρ P_π^k [S, B] for a signed start mass ρ = ``start``
    [S, B] under a stationary policy [S, A, B]: the discounted arrival visitation. Linear in ρ,
    so a signed start is fine; terminal states have no successors, so their mass leaves.

    The same sums as ``MDPTensors.propagate``, with the policy folded into the transition
    weights once (P_π from s to each of its successors, [S·U, B]), so that each of the many
    steps is one product and one scatter.
    """
    tensors = mdp.tensors(start.dtype, start.device)
    n_states, n_batch = start.shape
    if tensors.mix is None:
        weights = torch.bmm(tensors.probabilities_to, policy)  # [S, U, B]; terminal rows are 0
        index = tensors.successors.reshape(-1)

        def spread(mass: torch.Tensor) -> torch.Tensor:
            return mass[:, None, :]
    else:  # executed actions: [E, S, B] = Σ_a π(a | s) mix[a, e], E-major like executed_index
        n_actions = policy.shape[1]
        weights = (tensors.mix.T @ policy.permute(1, 0, 2).reshape(n_actions, -1)).view(-1, n_states, n_batch)
        if tensors.any_terminal:
            weights = weights * tensors.live[None, :, None]
        assert tensors.executed_index is not None  # tensors() sets executed_index and mix together
        index = tensors.executed_index

        def spread(mass: torch.Tensor) -> torch.Tensor:
            return mass[None]

    def step(mass: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
        edges = weights * spread(mass)
        out = torch.zeros_like(mass)
        if n_batch == 1:  # a 1-D scatter is much faster than a row scatter
            return out.view(-1).index_add_(0, index, edges.reshape(-1)).view(n_states, 1)
        return out.index_add_(0, index, edges.reshape(-1, n_batch))

    mass = step(start, weights)  # k = 1, weight γ^0
    total = mass.clone()
    if n_steps > 1:
        scaled = weights * mdp.discount  # each later step carries one more factor γ
        for _ in range(n_steps - 1):
            mass = step(mass, scaled)
            total += mass
    return total


def _likelihood_gradient(mdp: TabularMDP, soft: SoftSolution, demos: _Demos, n_participants: int) -> torch.Tensor:
    """[S, P] ∂/∂r of Σ_t w_t log π(a_t | s_t), minus the gradient of the logged loss.

    Finite horizon: μ_D − E[μ] (thesis Algorithm 2, line 7). Discounted infinite horizon:
    Σ_t w_t T(·|s_t, a_t) + D(ρ) (module docstring).
    """
    if mdp.finite_horizon:
        expected = _visitation(mdp, soft.policies, demos, n_participants, injections=demos.injections)
        if demos.expected_arrival_correction is None:  # deterministic steps: the thesis's line 7
            return demos.visitation - expected
        return demos.visitation + demos.expected_arrival_correction - expected
    # _demos_as_tensors sets both for every infinite-horizon MDP.
    assert demos.arrival is not None and demos.signed_start is not None
    return demos.arrival + _discounted_propagation(mdp, soft.policies[0], demos.signed_start, demos.propagation_steps)


def _action_likelihood_gradient(
    mdp: TabularMDP, soft: SoftSolution, demos: _Demos, n_participants: int
) -> torch.Tensor:
    """[S, A, P] ∂/∂r̄(s, a) of Σ_t w_t log π(a_t | s_t) for an action reward r̄ (module docstring).

    Finite horizon: μ_D(s, a) − E[μ(s, a)]. Discounted infinite horizon: μ_D(s, a) +
    π(a | s) (ρ + γ D(ρ))(s) on live states, the same ρ and D as for a state reward.
    """
    assert demos.action_visitation is not None  # built for every reward_inputs but state
    if mdp.finite_horizon:
        return demos.action_visitation - _visitation(
            mdp, soft.policies, demos, n_participants, actions=True, injections=demos.injections
        )
    assert demos.signed_start is not None  # _demos_as_tensors sets it for every infinite-horizon MDP
    policy = soft.policies[0]
    propagated = _discounted_propagation(mdp, policy, demos.signed_start, demos.propagation_steps)
    discounted = torch.add(demos.signed_start, propagated, alpha=mdp.discount)  # Σ_{k≥0} γ^k ρ P_π^k
    tensors = mdp.tensors(policy.dtype, policy.device)
    if tensors.any_terminal:
        discounted = discounted * tensors.live[:, None]
    return demos.action_visitation + policy * discounted[:, None, :]


def _reward_gradient(
    mdp: TabularMDP, soft: SoftSolution, demos: _Demos, n_participants: int, reward_inputs: str
) -> torch.Tensor:
    """∂L/∂r of the log-likelihood for a reward of ``reward_inputs``, the reward's shape:
    [S, P], [S, A, P], or [S, A, U, P] = T(s, a, u) ∂L/∂r̄(s, a)."""
    if reward_inputs == "state":
        return _likelihood_gradient(mdp, soft, demos, n_participants)
    gradient = _action_likelihood_gradient(mdp, soft, demos, n_participants)
    if reward_inputs == "state_action":
        return gradient
    probabilities = mdp.tensors(gradient.dtype, gradient.device).probabilities
    return probabilities[..., None] * gradient[:, :, None, :]


def _planning_rewards(
    mdp: TabularMDP, reward: torch.Tensor, reward_inputs: str
) -> tuple[torch.Tensor | None, torch.Tensor | None]:
    """(state reward [S, P] or None, action reward r̄ [S, A, P] or None) of a learned reward
    array of ``reward_inputs``, as soft value iteration takes them."""
    if reward_inputs == "state":
        return reward, None
    return None, action_reward(mdp=mdp, reward=reward)


def _negative_log_likelihood(
    mdp: TabularMDP, soft: SoftSolution, reward: torch.Tensor | None, demos: _Demos, n_participants: int,
    acting: torch.Tensor | None = None,
) -> torch.Tensor:
    """[P] −Σ_t log π_t(a_t | s_t), averaged over each participant's trajectories (``reward``
    the state reward, ``acting`` the action reward r̄ [S, A, P], as the values were solved under)."""
    log_p = log_likelihood_terms(
        mdp=mdp, solution=soft, state_reward=reward, steps=demos.step_t,
        states=demos.step_s, actions=demos.step_a, columns=demos.step_p, action_reward=acting,
    )
    total = torch.zeros(n_participants, dtype=log_p.dtype, device=log_p.device)
    return total.index_add_(0, demos.step_p, -log_p * demos.step_w)


def learn_rewards(
    *,
    mdp: TabularMDP,
    demonstrations: list[DemonstrationSet],
    config: IRLConfig = IRLConfig(),
    progress: Callable[[int, int], None] | None = None,
    reward_inputs: str = "state",
    seeds: int = 1,
) -> list[IRLResult]:
    """Learn R̂ for every demonstration set at once; returns one result per set, in order.

    ``reward_inputs`` (prefeval.rewards): R̂ is r(s), r(s, a) or r(s, a, s′).
    ``seeds`` > 1: each set is learned from ``config.seed`` and the next seeds too, all in the
    one batch; results p·seeds + k (set p, seed k). A participant's result does not depend on
    its batch, so seed 0's columns are what ``seeds=1`` gives.
    ``progress(iteration, n_active)`` is called after every iteration.
    """
    config.check()
    check_reward_inputs(reward_inputs)
    if not demonstrations:
        return []
    with threads_for(mdp.n_states * mdp.n_actions):  # by the world, never the batch (KERNEL_MIN_WORK)
        return _learn_rewards(mdp, demonstrations, config, progress, reward_inputs, seeds)


def _learn_rewards(
    mdp: TabularMDP,
    demonstrations: list[DemonstrationSet],
    config: IRLConfig,
    progress: Callable[[int, int], None] | None,
    reward_inputs: str = "state",
    seeds: int = 1,
) -> list[IRLResult]:
    dtype = config.torch_dtype
    device = config.torch_device
    n_sets = len(demonstrations)
    demonstrations = [d for d in demonstrations for _ in range(seeds)]  # column p·seeds + k
    n_participants = len(demonstrations)
    features = standardize(mdp.features, dtype) if config.standardize_features else torch.as_tensor(
        mdp.features, dtype=dtype
    )
    features = network_inputs(mdp=mdp, state_features=features.to(device), reward_inputs=reward_inputs)
    shape = (*reward_shape(mdp, reward_inputs), n_participants)  # of the reward array, rows = features' rows
    # Truncate D(ρ) no finer than the soft values it differentiates are converged.
    demos = _demos_as_tensors(
        mdp, demonstrations, dtype, propagation_tolerance=max(config.soft_tolerance, torch.finfo(dtype).eps),
        device=device, reward_inputs=reward_inputs,
    )
    network = BatchedRewardNetwork(  # initialised on the CPU, so every device starts from the same weights
        n_participants=n_sets,
        n_features=features.shape[1],
        hidden_sizes=config.hidden_sizes,
        seed=config.seed,
        dtype=dtype,
        members=seeds,  # member k of each set starts from seed + k
    ).to(device)
    optimizer = torch.optim.Adam(network.parameters(), lr=config.learning_rate, weight_decay=config.weight_decay)
    active = torch.ones(n_participants, dtype=torch.bool, device=device)
    frozen = [p.detach().clone() for p in network.parameters()]
    curves = [TrainingCurve() for _ in demonstrations]
    iterations = [config.iterations] * n_participants
    converged = [False] * n_participants
    svf = config.loss != "likelihood"
    warm_values = None  # infinite horizon: start soft value iteration where the last one ended
    soft: SoftSolution | None = None  # the last iteration's, whose arrays the next may reuse

    for iteration in range(1, config.iterations + 1):
        with torch.no_grad():
            for snapshot, parameter in zip(frozen, network.parameters()):
                snapshot[active] = parameter[active]
        # line 3: r^n = nn_forward(f, θ^n); on large CPU worlds outside autograd, the backward
        # pass recomputing it by chunks (BatchedRewardNetwork.chunked)
        by_chunks = not svf and network.chunked(features)
        reward = network.rewards(features) if by_chunks else network(features)
        with torch.set_grad_enabled(svf):
            state_reward, paid_for_acting = _planning_rewards(
                mdp, (reward if svf else reward.detach()).view(shape), reward_inputs
            )
            soft = soft_value_iteration(  # line 4: the MaxEnt policy under r^n
                mdp=mdp,
                state_reward=state_reward,
                tolerance=config.soft_tolerance,
                initial_values=warm_values,
                reuse=None if svf else soft,
                action_reward=paid_for_acting,
            )
            if not (svf or mdp.finite_horizon):
                warm_values = soft.values
            if svf:
                visitation = _visitation(mdp, soft.policies, demos, n_participants)  # line 5, Algorithm 3
        optimizer.zero_grad(set_to_none=False)
        mask = active.to(dtype)
        if svf:  # thesis 4.3.2: SVF error as the loss, differentiated through the planner
            difference = visitation - demos.visitation
            per_participant = (difference**2).mean(0) if config.loss == "svf_mse" else difference.abs().mean(0)
            (per_participant * mask).sum().backward()
            loss = per_participant.detach()
            gap = difference.detach().abs().sum(0) / demos.steps_per_trajectory
        else:  # lines 5 and 7: ∂L/∂r of the log-likelihood L; we descend on the logged −L
            gradient = _reward_gradient(mdp, soft, demos, n_participants, reward_inputs)
            if reward_inputs != "state":
                gradient = gradient.reshape(reward.shape)  # one row per input row
            if by_chunks:
                network.accumulate_gradient(features, -gradient * mask)
            else:
                reward.backward(-gradient * mask)
            if reward_inputs == "state":
                loss = _negative_log_likelihood(mdp, soft, reward, demos, n_participants)
            else:
                loss = _negative_log_likelihood(mdp, soft, state_reward, demos, n_participants, acting=paid_for_acting)
            gap = gradient.abs().sum(0) / demos.steps_per_trajectory

        for p in torch.nonzero(active).flatten().tolist():
            curves[p].loss.append(float(loss[p]))
            curves[p].visitation_gap.append(float(gap[p]))
            if not math.isfinite(curves[p].loss[-1]):
                raise DivergenceError(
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

    learned = network.rewards(features).to(device="cpu", dtype=torch.float64).numpy().reshape(shape)
    return [
        IRLResult(
            participant=d.participant,
            learned_reward=learned[..., p].copy(),
            curve=curves[p],
            iterations=iterations[p],
            converged=converged[p],
        )
        for p, d in enumerate(demonstrations)
    ]


def demonstration_gradient(
    *, mdp: TabularMDP, demonstrations: list[DemonstrationSet], config: IRLConfig = IRLConfig(),
    reward_inputs: str = "state",
) -> Callable[[torch.Tensor], tuple[torch.Tensor, torch.Tensor]]:
    """For learners that add the MaxEnt demonstration likelihood to a loss of their own (learner
    ``both``, prefeval.comparisons: DemPref, Palan et al. 2019; Bıyık et al. 2022): a function
    from rewards r of ``reward_inputs`` ([S, P], [S, A, P] or [S, A, U, P]), column p for
    ``demonstrations[p]``, to (∂NLL/∂r, the same shape; NLL [P]), NLL the negative
    log-likelihood per trajectory that ``learn_rewards`` logs. The demonstrations' tensors are
    built once."""
    check_reward_inputs(reward_inputs)
    dtype = config.torch_dtype
    demos = _demos_as_tensors(
        mdp, demonstrations, dtype, propagation_tolerance=max(config.soft_tolerance, torch.finfo(dtype).eps),
        device=config.torch_device, reward_inputs=reward_inputs,
    )
    n_participants = len(demonstrations)

    def gradient(reward: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        reward = reward.detach()
        state_reward, paid_for_acting = _planning_rewards(mdp, reward, reward_inputs)
        soft = soft_value_iteration(
            mdp=mdp, state_reward=state_reward, tolerance=config.soft_tolerance, action_reward=paid_for_acting
        )
        nll = _negative_log_likelihood(mdp, soft, state_reward, demos, n_participants, acting=paid_for_acting)
        return -_reward_gradient(mdp, soft, demos, n_participants, reward_inputs), nll

    return gradient
