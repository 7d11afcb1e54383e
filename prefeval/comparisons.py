"""Rewards learned from pairwise comparisons (Christiano et al. 2017), batched over participants.

A participant compares two trajectories σ¹ and σ² and says which one is better, or that they
are equal. The Bradley–Terry model reads that answer as

    P̂[σ¹ ≻ σ²] = exp Σ R̂(σ¹) / (exp Σ R̂(σ¹) + exp Σ R̂(σ²)) = σ(Σ R̂(σ¹) − Σ R̂(σ²)),

with Σ R̂(σ) the trajectory's return under R̂, discounted by γ^t as everywhere in prefeval: the
sum over its steps s_t -a_t-> s_{t+1} of r(s_{t+1}) (a state reward paid on arrival),
r(s_t, a_t) or r(s_t, a_t, s_{t+1}) (``reward_inputs``, prefeval.rewards). As Christiano et al.,
a fixed share of answers is assumed to be uniformly random (``random_answer_rate``, default
0.1), so P = (1 − ε) σ(Δ) + ε / 2 and a
single wrong answer cannot push R̂ to infinity. The loss is the cross-entropy against the
label: 1 for ``a``, 0 for ``b`` and 0.5 for ``equal`` (thesis 3.1: a tie is an answer too).

R̂ is the mean of an ensemble (default 5 members), each trained on a bootstrap resample of the
participant's answers and initialised from its own seed, each scaled to unit standard deviation
over its entries (Bradley–Terry fixes no scale) before the mean. A member is not centred: with
absorbing terminal states episodes have different lengths, and subtracting a constant from
every entry adds a constant per step, which changes the value of episodes of different lengths
and so the member's optimal policy (dividing by a positive number changes no policy). The spread
of the members' P̂ on a pair is the ensemble's disagreement, which ranks the pairs worth asking
next. The reward network is the one Deep MaxEnt IRL uses (``BatchedRewardNetwork``): every
participant's members are columns of one batched computation.
"""

from __future__ import annotations

import dataclasses
import hashlib
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np
import torch

from prefeval.configuration import config_from_dict
from prefeval.demonstrations import LABELS, Comparison, DemonstrationSet, Trajectory
from prefeval.errors import ConfigError, DivergenceError
from prefeval.irl import BatchedRewardNetwork, IRLConfig, demonstration_gradient, standardize
from prefeval.mdp import TabularMDP
from prefeval.rewards import check_reward_inputs, network_inputs, reward_shape, step_entries
from prefeval.threads import threads_for

__all__ = ["LABELS", "Comparison", "ComparisonConfig", "ComparisonResult", "ComparisonSet", "learn_from_comparisons"]


@dataclass(frozen=True)
class ComparisonConfig:
    """How R̂ is learned from comparisons; the defaults follow Christiano et al. 2017."""

    ensemble: int = 5
    """Reward models per participant, each on a bootstrap resample of its answers."""
    random_answer_rate: float = 0.1
    """Share of answers assumed uniformly random: P = (1 − ε) σ(Δ) + ε / 2."""
    learning_rate: float = 0.01
    """Adam's step size."""
    weight_decay: float = 1e-4
    iterations: int = 300
    """Full-batch Adam steps."""
    bootstrap: bool = True
    """Train each member on a resample (with replacement) of the answers; False: all of them."""
    seed: int = 0
    """Member k starts from seed + k; the resamples come from the same seed."""
    comparison_weight: float = 1.0
    """Learner ``both`` (one reward on both likelihoods, as DemPref, Palan et al. 2019, and Bıyık et
    al. 2022): loss = demonstration NLL + comparison_weight · cross-entropy."""
    query_ties_first: bool = False
    """Suggest pairs whose two trajectories tie under R first: where a preference shows (thesis 3.1)."""

    @classmethod
    def from_dict(cls, data: dict[str, Any] | None) -> ComparisonConfig:
        return config_from_dict(cls, data, section="comparisons")

    def check(self) -> None:
        if self.ensemble < 1:
            raise ConfigError(f"comparisons: 'ensemble' must be at least 1, got {self.ensemble}")
        if not 0.0 <= self.random_answer_rate < 1.0:
            raise ConfigError(f"comparisons: 'random_answer_rate' must lie in [0, 1), got {self.random_answer_rate}")
        if not (math.isfinite(self.learning_rate) and 0.0 < self.learning_rate <= 1.0):
            raise ConfigError(f"comparisons: 'learning_rate' must lie in (0, 1], got {self.learning_rate}")
        if not (math.isfinite(self.weight_decay) and self.weight_decay >= 0.0):
            raise ConfigError(f"comparisons: 'weight_decay' must be a finite number >= 0, got {self.weight_decay}")
        if self.iterations < 1:
            raise ConfigError(f"comparisons: 'iterations' must be at least 1, got {self.iterations}")
        if not (math.isfinite(self.comparison_weight) and self.comparison_weight >= 0.0):
            raise ConfigError(
                f"comparisons: 'comparison_weight' must be a finite number >= 0, got {self.comparison_weight}"
            )
        if self.seed < 0:
            raise ConfigError(f"comparisons: 'seed' must be >= 0, got {self.seed}")


@dataclass(frozen=True)
class ComparisonSet:
    """One participant's comparisons."""

    participant: str
    comparisons: tuple[Comparison, ...]
    metadata: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class ComparisonResult:
    """What the ensemble learned from one participant's answers."""

    participant: str
    learned_reward: np.ndarray
    """float64, the mean of the normalised members: [S], [S, A] or [S, A, U] by ``reward_inputs``."""
    member_rewards: np.ndarray
    """[K, ...] float64: each member, scaled to unit standard deviation (the shape of ``learned_reward``
    after the member axis); each has the optimal policy of the network it came from."""
    loss: list[float]
    """Per iteration: the cross-entropy per answer, averaged over the members."""
    accuracy: float | None
    """Share of the participant's strict answers (not ``equal``) that R̂ orders the same way."""
    disagreement: float
    """Mean over the participant's pairs of the variance of P̂[a ≻ b] across the members."""
    demonstration_loss: list[float] = field(default_factory=list)
    """Learner ``both``, per iteration: the demonstrations' MaxEnt NLL per trajectory (member mean)."""
    visitation_gap: list[float] = field(default_factory=list)
    """Learner ``both``, per iteration: |∂NLL/∂r|_1 (member mean), as IRL logs it but not per step."""


def arrival_weights(mdp: TabularMDP, trajectory: Trajectory) -> tuple[np.ndarray, np.ndarray]:
    """(states [L], weights [L]): the return under a state reward r is Σ weights · r[states]."""
    return return_weights(mdp, trajectory, "state")


def return_weights(mdp: TabularMDP, trajectory: Trajectory, reward_inputs: str) -> tuple[np.ndarray, np.ndarray]:
    """(entries [L], weights [L]): the return under a reward r of ``reward_inputs`` is
    Σ weights · r.flat[entries], one entry per step (prefeval.rewards.step_entries)."""
    entries = step_entries(mdp=mdp, states=trajectory.states, actions=trajectory.actions, reward_inputs=reward_inputs)
    return entries, mdp.discount ** np.arange(len(trajectory), dtype=np.float64)


def preference_probability(difference: torch.Tensor, *, random_answer_rate: float) -> torch.Tensor:
    """P̂[a ≻ b] from Σ R̂(a) − Σ R̂(b), with a share of uniformly random answers."""
    return (1.0 - random_answer_rate) * torch.sigmoid(difference) + random_answer_rate / 2.0


class _HasComparisons(Protocol):
    """A ComparisonSet, or a DemonstrationSet (which carries its comparisons too)."""

    @property
    def participant(self) -> str: ...
    @property
    def comparisons(self) -> tuple[Comparison, ...]: ...


@dataclass(frozen=True)
class _Answers:
    """A batch's answers as tensors: Δ[n] = Σ_e coefficient_e · r[entry_e, column of n], r's rows
    the entries of the reward array in row-major order (states, (s, a) or (s, a, u))."""

    entry_answer: torch.Tensor  # [E] which answer an entry of a or b belongs to
    entry_state: torch.Tensor  # [E] the reward row paid: arrival state, (s, a) or (s, a, u) flattened
    entry_coefficient: torch.Tensor  # [E] +γ^t for a, −γ^t for b
    participant: torch.Tensor  # [N] participant of each answer
    label: torch.Tensor  # [N]
    weight: torch.Tensor  # [N, K] bootstrap counts / answers of the participant
    strict: torch.Tensor  # [N] bool: not ``equal``


def _answers(
    mdp: TabularMDP, sets: Sequence[_HasComparisons], config: ComparisonConfig, dtype: torch.dtype,
    reward_inputs: str = "state",
) -> _Answers:
    answer, state, coefficient, participant, label = [], [], [], [], []
    weight = []
    n = 0
    for p, comparison_set in enumerate(sets):
        count = len(comparison_set.comparisons)
        for comparison in comparison_set.comparisons:
            for trajectory, sign in ((comparison.a, 1.0), (comparison.b, -1.0)):
                states, weights = return_weights(mdp, trajectory, reward_inputs)
                answer.append(np.full(len(states), n))
                state.append(states)
                coefficient.append(sign * weights)
            participant.append(p)
            label.append(comparison.label)
            n += 1
        if config.bootstrap:  # each member a resample of this participant's answers
            # Seeded by the participant, so a result never depends on who else is in the batch.
            key = int.from_bytes(hashlib.sha256(comparison_set.participant.encode()).digest()[:8], "little")
            rng = np.random.default_rng([config.seed, key])
            counts: np.ndarray = rng.multinomial(count, np.full(count, 1.0 / count), size=config.ensemble).T
        else:
            counts = np.ones((count, config.ensemble))
        weight.append(counts / count)

    def cat(parts: list[np.ndarray], kind: torch.dtype) -> torch.Tensor:
        return torch.as_tensor(np.concatenate(parts), dtype=kind)

    labels = torch.as_tensor(label, dtype=dtype)
    return _Answers(
        entry_answer=cat(answer, torch.long),
        entry_state=cat(state, torch.long),
        entry_coefficient=cat(coefficient, dtype),
        participant=torch.as_tensor(participant, dtype=torch.long),
        label=labels,
        weight=torch.as_tensor(np.concatenate(weight), dtype=dtype),
        strict=labels != 0.5,
    )


def return_differences(reward: torch.Tensor, answers: _Answers, n_members: int) -> torch.Tensor:
    """Σ r(a) − Σ r(b) for every answer and member: reward [R, P · K] -> [N, K], R the rows of
    the reward array (S, S·A or S·A·U, as ``_answers`` was built for)."""
    n_states = reward.shape[0]
    by_member = reward.view(n_states, -1, n_members)  # [S, P, K]
    entry_participant = answers.participant[answers.entry_answer]
    terms = by_member[answers.entry_state, entry_participant] * answers.entry_coefficient[:, None]
    out = torch.zeros(len(answers.label), n_members, dtype=reward.dtype, device=reward.device)
    return out.index_add_(0, answers.entry_answer, terms)


def cross_entropy(probability: torch.Tensor, label: torch.Tensor) -> torch.Tensor:
    """−[y log P + (1 − y) log(1 − P)] elementwise; ``label`` broadcasts over members."""
    label = label.reshape(-1, *([1] * (probability.dim() - 1)))
    return -(label * probability.log() + (1.0 - label) * (1.0 - probability).log())


def bradley_terry_loss(difference: torch.Tensor, label: torch.Tensor, random_answer_rate: float) -> torch.Tensor:
    """The cross-entropy of P̂[a ≻ b] against the labels, from Σ R̂(a) − Σ R̂(b) [N, K]; with no
    random answers through log σ, which stays finite where σ rounds to 0 or 1."""
    if random_answer_rate > 0:
        return cross_entropy(preference_probability(difference, random_answer_rate=random_answer_rate), label)
    y = label.reshape(-1, *([1] * (difference.dim() - 1)))
    logsigmoid = torch.nn.functional.logsigmoid
    return -(y * logsigmoid(difference) + (1.0 - y) * logsigmoid(-difference))


def learn_from_comparisons(
    *,
    mdp: TabularMDP,
    comparison_sets: Sequence[_HasComparisons],
    config: ComparisonConfig = ComparisonConfig(),
    hidden_sizes: tuple[int, ...] = (32, 32),
    standardize_features: bool = True,
    dtype: torch.dtype = torch.float32,
    progress: Callable[[int, int], None] | None = None,
    demonstrations: Sequence[DemonstrationSet] | None = None,
    irl: IRLConfig | None = None,
    device: torch.device | str | None = None,
    reward_inputs: str = "state",
) -> list[ComparisonResult]:
    """Learn R̂ for every participant's comparisons at once; one result per set, in order.

    ``hidden_sizes`` and the feature handling are those of the study's IRL settings, so a reward
    learned from comparisons is the same kind of function as one learned from demonstrations.

    With ``demonstrations`` (one set per comparison set, in the same order; learner ``both``),
    every member descends on NLL + ``comparison_weight`` · cross-entropy on one reward, NLL the
    MaxEnt negative log-likelihood of the participant's demonstrations per trajectory (``irl``
    gives its soft value tolerance), through ``irl.demonstration_gradient``: demonstrations and
    preferences in one likelihood, as DemPref (Palan et al. 2019) and Bıyık et al. 2022 (Ibarz
    et al. 2018 instead pretrain a policy on demonstrations and learn the reward from
    preferences alone). ``device`` (the study's ``irl.device``, resolved) holds every tensor of
    the training. ``reward_inputs`` (prefeval.rewards): R̂ is r(s), r(s, a) or r(s, a, s′).
    """
    config.check()
    check_reward_inputs(reward_inputs)
    if not comparison_sets:
        return []
    empty = [s.participant for s in comparison_sets if not s.comparisons]
    if empty:
        raise ConfigError(f"participant {empty[0]}: no comparisons to learn from")
    if demonstrations is not None and len(demonstrations) != len(comparison_sets):
        raise ValueError("demonstrations: one set per comparison set")
    n_sets, n_members = len(comparison_sets), config.ensemble
    target = torch.device(device) if device is not None else torch.device("cpu")
    demonstration_term = None
    if demonstrations is not None:  # member k of participant p is column p·K + k
        irl_config = dataclasses.replace(
            irl or IRLConfig(), dtype=str(dtype).removeprefix("torch."), device=target.type
        )
        demonstration_term = demonstration_gradient(
            mdp=mdp, demonstrations=[d for d in demonstrations for _ in range(n_members)], config=irl_config,
            reward_inputs=reward_inputs,
        )
    shape = reward_shape(mdp, reward_inputs)
    with threads_for(mdp.n_states * n_members * (mdp.n_actions if demonstrations is not None else 1)):
        features = network_inputs(
            mdp=mdp, state_features=state_inputs(mdp, dtype, standardize_features).to(target),
            reward_inputs=reward_inputs,
        )
        answers = _on(_answers(mdp, comparison_sets, config, dtype, reward_inputs), target)
        network = BatchedRewardNetwork(
            n_participants=n_sets, n_features=features.shape[1], hidden_sizes=hidden_sizes, seed=config.seed,
            dtype=dtype, members=n_members,
        ).to(target)
        optimizer = torch.optim.Adam(network.parameters(), lr=config.learning_rate, weight_decay=config.weight_decay)
        losses: list[list[float]] = [[] for _ in comparison_sets]
        nlls: list[list[float]] = [[] for _ in comparison_sets]
        gaps: list[list[float]] = [[] for _ in comparison_sets]
        for iteration in range(1, config.iterations + 1):
            optimizer.zero_grad(set_to_none=False)
            reward = network(features)
            difference = return_differences(reward, answers, n_members)
            loss = bradley_terry_loss(difference, answers.label, config.random_answer_rate) * answers.weight  # [N, K]
            per_set = torch.zeros(n_sets, n_members, dtype=dtype, device=target)
            per_set = per_set.index_add_(0, answers.participant, loss)
            total = per_set.sum()
            if not torch.isfinite(total):
                raise DivergenceError(
                    f"the comparison loss is not finite at iteration {iteration}; lower comparisons.learning_rate"
                )
            if demonstration_term is None:
                total.backward()
            else:
                gradient, nll = demonstration_term(reward.detach().view(*shape, -1))
                gradient = gradient.reshape(reward.shape)
                torch.autograd.backward(
                    [config.comparison_weight * total, reward], [None, gradient.to(target, dtype)]
                )
                for p, (value, gap) in enumerate(zip(
                    nll.view(n_sets, n_members).mean(dim=1).tolist(),
                    gradient.abs().sum(dim=0).view(n_sets, n_members).mean(dim=1).tolist(),
                )):
                    nlls[p].append(value)
                    gaps[p].append(gap)
                    if not math.isfinite(value):
                        raise DivergenceError(
                            f"participant {comparison_sets[p].participant}: the demonstration likelihood is not "
                            f"finite at iteration {iteration}; lower comparisons.learning_rate"
                        )
            optimizer.step()
            for p, value in enumerate(per_set.detach().mean(dim=1).tolist()):
                losses[p].append(value)
            if progress is not None:
                progress(iteration, n_sets)
        with torch.no_grad():
            raw = network(features).to(torch.float64).cpu()  # [S, P · K]
            cpu_answers = _on(answers, torch.device("cpu"))
            difference = return_differences(raw, _as_float64(cpu_answers), n_members)
            probability = preference_probability(difference, random_answer_rate=config.random_answer_rate)
            normalised = normalised_members(raw.view(raw.shape[0], n_sets, n_members))
            learned = normalised.mean(dim=2)  # [R, P]
            agree = _mean_agreement(learned, cpu_answers)
    out = []
    for p, comparison_set in enumerate(comparison_sets):
        mine = cpu_answers.participant == p
        variance = probability[mine].var(dim=1, unbiased=False) if n_members > 1 else torch.zeros(int(mine.sum()))
        out.append(
            ComparisonResult(
                participant=comparison_set.participant,
                learned_reward=learned[:, p].numpy().reshape(shape).copy(),
                member_rewards=normalised[:, p, :].T.numpy().reshape(n_members, *shape).copy(),
                loss=losses[p],
                accuracy=agree[p],
                disagreement=float(variance.mean()),
                demonstration_loss=nlls[p],
                visitation_gap=gaps[p],
            )
        )
    return out


def normalised_members(members: torch.Tensor) -> torch.Tensor:
    """Each member ([R, P, K]: rows of the reward, participant, member) divided by its standard
    deviation over the rows (1 where that is 0). Not centred: a constant per entry is a constant
    per step, which changes the optimal policy where episodes have different lengths; a positive
    scale changes no policy."""
    std = members.std(dim=0, unbiased=False, keepdim=True)
    return members / torch.where(std > 0, std, torch.ones_like(std))


def state_inputs(mdp: TabularMDP, dtype: torch.dtype, standardize_features: bool) -> torch.Tensor:
    """The network's state input [S, F (+1)]: the state features, and whether the state is terminal
    (``prefeval.rewards.network_inputs`` adds the action and the next state for the other
    reward inputs).

    A state reward paid on arrival is paid once in a terminal state and on every arrival
    elsewhere, so a return compared by Bradley–Terry depends on which states end the episode.
    The task's features need not say so (coin world: collecting a coin and standing on its cell
    afterwards are the same state; only the finished state is paid once), and without the flag
    R̂ credits the coins as a per-step bonus that π̂ collects by standing still. The flag is part
    of the MDP the learner plans in, not of the reward.
    """
    x = standardize(mdp.features, dtype) if standardize_features else torch.as_tensor(mdp.features, dtype=dtype)
    if not mdp.terminal.any() or mdp.terminal.all():
        return x
    flag = torch.as_tensor(mdp.terminal[:, None], dtype=dtype)
    if standardize_features:
        flag = standardize(mdp.terminal[:, None].astype(np.float64), dtype)
    return torch.cat([x, flag], dim=1)


def _on(answers: _Answers, device: torch.device) -> _Answers:
    if answers.label.device == device:
        return answers
    return _Answers(**{f.name: getattr(answers, f.name).to(device) for f in dataclasses.fields(answers)})


def _as_float64(answers: _Answers) -> _Answers:
    return _Answers(
        entry_answer=answers.entry_answer, entry_state=answers.entry_state,
        entry_coefficient=answers.entry_coefficient.to(torch.float64), participant=answers.participant,
        label=answers.label.to(torch.float64), weight=answers.weight.to(torch.float64), strict=answers.strict,
    )


def _mean_agreement(learned: torch.Tensor, answers: _Answers) -> list[float | None]:
    """Per participant: the share of its strict answers that the mean reward orders alike."""
    difference = return_differences(learned.contiguous(), _as_float64(answers), 1)[:, 0]
    right = ((difference > 0) == (answers.label > 0.5)) & answers.strict
    out: list[float | None] = []
    for p in range(learned.shape[1]):
        strict = answers.strict & (answers.participant == p)
        n = int(strict.sum())
        out.append(float(right[answers.participant == p].sum()) / n if n else None)
    return out
