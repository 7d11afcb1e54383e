"""The study's rules for turning returns into α, β and a verdict (thesis 3.1, eq. 3.1 and 3.2).

    β = E[R(π̃)] / E[R(π*)]        α = E[R(π̂)] / E[R(π*)]       adaptable iff β ≤ α ≤ 1

A verdict is only given where it means something: never when the study says participants did
not know R (thesis 3.1.3), never when β > 1 or α > 1 beyond the study's tolerance, which can
only happen when π* is not optimal (a Q-learning π*), and never for a NaN α or β. Then it is
``undefined`` with the reason. Adaptable also needs π̂ to complete the task with the required
probability (thesis 6.3: β exists to make π̂ complete the task): a π̂ that does not is
``unadaptable`` whatever α says, in both score modes.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import Any

from prefeval.errors import ConfigError, EvaluationError

OBSERVABILITY = ("full", "partial", "unknown")
SCORES = ("ratio", "normalized")
VERDICTS = ("adaptable", "unadaptable", "depends", "undefined")
PREFERENCE_CASES = ("no_preference", "tie_breaking", "new_ties", "undefined")
"""Thesis 3.1: ``new_ties`` (case 2b) where the participant departs from R and π̂ keeps the
departure; else ``tie_breaking`` (case 2a) where its evidence passed through ties of R, or
``no_preference``; ``undefined`` where R was unknown to participants."""
DEFAULT_VERDICT_TOLERANCE = 1e-6
"""Slack of every comparison of the verdict: α = β counts as adaptable, α = 1 + 1e-9 as ≤ 1."""
PROBABILITY_TOLERANCE = 1e-9
"""Absolute tolerance of every comparison of probabilities of completing the task. Absolute, not
scaled by 1/(1 − γ) like the tie tolerance of returns: a probability lost into a trap is lost
whatever the discount."""
DEFAULT_MAX_OPTIMALITY_GAP = 0.01
"""Largest gap of a non-exact π*, relative to |E[R(π*)]| of the exact optimum, that is accepted."""


@dataclass(frozen=True)
class StudyOptions:
    """What the study says about its participants and its threshold (thesis 3.1, 6.3)."""

    reward_observability: str = "full"
    """full | partial | unknown: what participants were told of R."""
    known: dict[str, Any] | None = None
    """With ``partial``: per coin type or reward term, ``true``, ``{range: [lo, hi]}`` or
    ``false`` (thesis 3.1.4; read by prefeval.observability)."""
    beta: float | None = None
    """A fixed β instead of eq. 3.1."""
    score: str = "ratio"
    """ratio (eq. 3.1 / 3.2) | normalized: (x − worst) / (best − worst)."""
    pad_with_stay: bool = False
    """Accept trajectories that stop early by padding them with Stay."""
    verdict_tolerance: float = DEFAULT_VERDICT_TOLERANCE
    """Slack of β ≤ α ≤ 1 and of the checks β ≤ 1, α ≤ 1."""
    max_optimality_gap: float = DEFAULT_MAX_OPTIMALITY_GAP
    """A Q-learning π* further than this (relative) from the exact optimum is refused."""
    completion_probability: float | None = None
    """The probability of reaching a goal that counts as completing the task, for π̃'s class and
    for π̂'s verdict, in (0, 1]; None: π*'s own (the lowest of every optimal policy's), so π* is
    always in π̃'s class."""

    KEYS = (
        "reward_observability", "known", "beta", "score", "pad_with_stay", "verdict_tolerance", "max_optimality_gap",
        "completion_probability",
    )

    def check(self) -> None:
        if self.reward_observability not in OBSERVABILITY:
            raise ConfigError(
                f"'reward_observability' must be one of {', '.join(OBSERVABILITY)}, got {self.reward_observability!r}"
            )
        if self.score not in SCORES:
            raise ConfigError(f"'score' must be one of {', '.join(SCORES)}, got {self.score!r}")
        if self.beta is not None and (not _is_number(self.beta) or not math.isfinite(self.beta)):
            raise ConfigError(f"'beta' must be a finite number or null, got {self.beta!r}")
        for key in ("verdict_tolerance", "max_optimality_gap"):
            value = getattr(self, key)
            if not _is_number(value) or not 0 <= value < math.inf:
                raise ConfigError(f"{key!r} must be a finite number >= 0, got {value!r}")
        p = self.completion_probability
        if p is not None and (not _is_number(p) or not 0 < p <= 1):
            raise ConfigError(f"'completion_probability' must be a number in (0, 1] or null, got {p!r}")
        if self.known is not None and self.reward_observability != "partial":
            raise ConfigError("'known' describes partial observability: set 'reward_observability: partial' with it")
        if self.reward_observability == "partial" and not isinstance(self.known, dict):
            raise ConfigError(
                "'reward_observability: partial' needs 'known': for each coin type or reward term, "
                "true, false or {range: [low, high]}"
            )


def _is_number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


@dataclass(frozen=True)
class Scoring:
    """α's formula for a return, and β, in the study's score mode."""

    optimal_return: float
    floor: float
    """The return that scores 0: 0 for ``ratio``, the worst policy's for ``normalized``."""
    beta: float

    def score(self, value: float) -> float:
        return (value - self.floor) / (self.optimal_return - self.floor)  # eq. 3.1, 3.2 when floor = 0


ZERO_OPTIMUM = 1e-9
"""E[R(π*)] at most this times the scale of the returns counts as 0 for ratio scoring."""


def return_scale(*, optimal_return: float, least_ideal_return: float, worst_return: float) -> float:
    """The size of the returns a zero optimum is judged against: the largest |E[R]| of π*, π̃
    and the worst policy. It is in the task's own units (no floor of 1: a world whose rewards are
    all 1e-12 still scores), and of the order of the rewards summed over the episode, max
    |reward| × horizon (or × 1/(1 − γ)) where some policy collects the largest rewards all along.
    Rounding leaves a return that is 0 in exact arithmetic at about 1e-16 of that (0.1 + 0.2 −
    0.3 = 5.55e-17 next to returns of size 0.3), far below ZERO_OPTIMUM of it."""
    return max(abs(optimal_return), abs(least_ideal_return), abs(worst_return))


def scoring(
    *, optimal_return: float, least_ideal_return: float, worst_return: float, options: StudyOptions
) -> Scoring:
    """The scoring of one reward: refuses ratio scoring when E[R(π*)] ≤ 0 or is 0 up to
    rounding (within ZERO_OPTIMUM of ``return_scale``): α = E[R(π̂)] / E[R(π*)] then means
    nothing (5.55e-17 would give α = −1.26e16)."""
    best = optimal_return
    scale = return_scale(optimal_return=best, least_ideal_return=least_ideal_return, worst_return=worst_return)
    if options.score == "ratio":
        if not best > ZERO_OPTIMUM * scale:
            raise EvaluationError(
                f"optimal_return is {best:.10g} (≤ 0, or 0 up to rounding against returns of size {scale:.6g}), "
                "so α = E[R(π̂)] / E[R(π*)] means nothing; use 'score: normalized' for this environment"
            )
        floor = 0.0
    else:
        floor = worst_return
        if best - floor <= 1e-9 * max(1.0, abs(best)):
            raise EvaluationError(f"every policy has the same expected return ({best:g}); nothing can be scored")
    if options.beta is not None:
        return Scoring(optimal_return=best, floor=floor, beta=float(options.beta))
    beta = (least_ideal_return - floor) / (best - floor)  # eq. 3.1
    return Scoring(optimal_return=best, floor=floor, beta=float(beta))


def verdict_of(
    *,
    alpha: float,
    beta: float,
    options: StudyOptions,
    unknown: bool = False,
    completes: bool = True,
    completion: tuple[float, float] | None = None,
    demonstrations_completing: tuple[int, int] | None = None,
) -> tuple[str, str | None]:
    """(verdict, reason): the reason says why a verdict is ``undefined`` or why π̂ does not
    complete the task, else None.

    ``completes``: π̂ reaches a goal with the required probability; ``completion`` = (π̂'s
    probability, the required one), and ``demonstrations_completing`` = (how many of the
    participant's demonstrations reach a goal, how many there are), for the reason: a set none
    of whose demonstrations completes cannot show a preference that completes the task, whatever
    the participant meant. The undefined cases come first.
    """
    tolerance = options.verdict_tolerance
    if unknown or options.reward_observability == "unknown":
        return "undefined", "participants did not know the reward, so no preference can be read (thesis 3.1.3)"
    if not math.isfinite(beta):
        return "undefined", f"β = {beta} is not finite: the returns it is computed from are not"
    if not math.isfinite(alpha):
        return "undefined", f"α = {alpha} is not finite: π̂'s return, or the returns it is scored against, are not"
    if beta > 1 + tolerance:
        return "undefined", (
            f"β = {beta:.10g} > 1: the least ideal policy scores above π*, so π* is not optimal "
            "(a solver that is not exact, or a fixed beta above 1)"
        )
    if alpha > 1 + tolerance:
        return "undefined", f"α = {alpha:.10g} > 1: π̂ scores above π*, so π* is not optimal"
    if not completes:
        how = (
            "does not complete the task with the required probability" if completion is None
            else f"completes the task with probability {completion[0]:.6g} < the required {completion[1]:.6g}"
        )
        hint = ""
        if completion is not None and completion[1] < 1.0 and completion[0] > 0.0:  # a world that slips
            hint = "; completion_probability sets what completing means in a world that slips"
        shown = ""
        if demonstrations_completing is not None and demonstrations_completing[1] > 0:
            reached, total = demonstrations_completing
            shown = f"; {reached} of the participant's {total} demonstrations reach a goal" if total > 1 else (
                f"; the participant's one demonstration {'reaches' if reached else 'does not reach'} a goal"
            )
        return "unadaptable", f"π̂ {how} (thesis 6.3: β exists to make π̂ complete the task{hint}){shown}"
    return ("adaptable" if alpha >= beta - tolerance else "unadaptable"), None


def verdict_of_set(
    *,
    alpha_min: float,
    alpha_max: float,
    beta: float,
    options: StudyOptions,
    unknown: bool = False,
    completion_min: float = 1.0,
    completion_max: float = 1.0,
    required_completion: float = 1.0,
    seeds: int = 1,
    demonstrations_completing: tuple[int, int] | None = None,
) -> tuple[str, str | None]:
    """The verdict over a set of π̂ (every policy optimal under R̂, for every seed): ``adaptable``
    or ``unadaptable`` only where every one of them is, else ``depends`` with the reason.

    The bounds come from different policies, so the test is one-sided each way: where the
    lowest α clears β and the least completing one completes, every policy is adaptable; where
    the highest α or the most completing one fails, none is."""
    slack = PROBABILITY_TOLERANCE
    worst, _ = verdict_of(
        alpha=alpha_min, beta=beta, options=options, unknown=unknown,
        completes=completion_min >= required_completion - slack,
    )
    best, reason = verdict_of(
        alpha=alpha_max, beta=beta, options=options, unknown=unknown,
        completes=completion_max >= required_completion - slack, completion=(completion_max, required_completion),
        demonstrations_completing=demonstrations_completing,
    )
    if best != "adaptable":  # undefined, or no policy of the set is adaptable: the reason of the best
        return best, reason
    if worst == "adaptable":
        return "adaptable", None
    where = "R̂'s tied optimal actions" + (f" and its {seeds} seeds" if seeds > 1 else "")
    return "depends", (
        f"α ranges over [{alpha_min:.6g}, {alpha_max:.6g}] across {where}"
        + (f", completion over [{completion_min:.6g}, {completion_max:.6g}]" if completion_min < completion_max else "")
        + f": the demonstrations do not decide it against β = {beta:.6g}"
    )


def preference_case_of(*, preference_kept: bool, reached_ties: bool, unknown: bool = False) -> str:
    """Thesis 3.1: which case the participant's preference is (``PREFERENCE_CASES``).

    ``preference_kept``: the participant departs from R somewhere and R̂ learned the departure,
    so that π̂ departs from R too (``prefeval.evaluation`` decides it: at the place of a
    demonstrated non-optimal action, or for answers against R, anywhere π̂ goes). A departure
    that π̂ does not keep is execution noise of a participant acting on R, not a preference.
    ``reached_ties``: the participant's evidence passed through ties of R.
    """
    if unknown:
        return "undefined"
    if preference_kept:
        return "new_ties"  # case 2b: the participant's R̄ made ties (or an order) R does not have
    return "tie_breaking" if reached_ties else "no_preference"  # case 2a / definition 1


def verdict_agreement(evaluations: Iterable[Any]) -> tuple[int, int]:
    """(matched, total): how many verdicts equal their metadata's ``expected_verdict``, over the
    evaluations (objects with ``.verdict`` and ``.metadata``, or mappings with those keys) whose
    metadata has one."""
    matched = total = 0
    for e in evaluations:
        verdict, metadata = (e.get("verdict"), e.get("metadata")) if isinstance(e, Mapping) else (e.verdict, e.metadata)
        expected = (metadata or {}).get("expected_verdict")
        if expected is None:
            continue
        total += 1
        matched += verdict == expected
    return matched, total
