"""The study's rules for turning returns into α, β and a verdict (thesis 3.1, eq. 3.1 and 3.2).

    β = E[R(π̃)] / E[R(π*)]        α = E[R(π̂)] / E[R(π*)]       adaptable iff β ≤ α ≤ 1

A verdict is only given where it means something: never when the study says participants did
not know R (thesis 3.1.3), and never when β > 1 or α > 1 beyond the study's tolerance, which
can only happen when π* is not optimal (a Q-learning π*). Then it is ``undefined`` with the
reason.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import Any

from prefeval.errors import ConfigError, EvaluationError

OBSERVABILITY = ("full", "partial", "unknown")
SCORES = ("ratio", "normalized")
VERDICTS = ("adaptable", "unadaptable", "undefined")
PREFERENCE_CASES = ("no_preference", "tie_breaking", "new_ties", "undefined")
"""Thesis 3.1: ``new_ties`` (case 2b) where the participant departs from R and π̂ keeps the
departure; else ``tie_breaking`` (case 2a) where its evidence passed through ties of R, or
``no_preference``; ``undefined`` where R was unknown to participants."""
DEFAULT_VERDICT_TOLERANCE = 1e-6
"""Slack of every comparison of the verdict: α = β counts as adaptable, α = 1 + 1e-9 as ≤ 1."""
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

    KEYS = (
        "reward_observability", "known", "beta", "score", "pad_with_stay", "verdict_tolerance", "max_optimality_gap"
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


def scoring(
    *, optimal_return: float, least_ideal_return: float, worst_return: float, options: StudyOptions
) -> Scoring:
    """The scoring of one reward: refuses ratio scoring when E[R(π*)] ≤ 0 (it means nothing)."""
    best = optimal_return
    if options.score == "ratio":
        if best <= 0:
            raise EvaluationError(
                f"optimal_return is {best:g} (≤ 0), so α = E[R(π̂)] / E[R(π*)] means nothing; "
                "use 'score: normalized' for this environment"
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


def verdict_of(*, alpha: float, beta: float, options: StudyOptions, unknown: bool = False) -> tuple[str, str | None]:
    """(verdict, reason): the reason says why a verdict is ``undefined``, else None."""
    tolerance = options.verdict_tolerance
    if unknown or options.reward_observability == "unknown":
        return "undefined", "participants did not know the reward, so no preference can be read (thesis 3.1.3)"
    if beta > 1 + tolerance:
        return "undefined", (
            f"β = {beta:.6g} > 1: the least ideal policy scores above π*, so π* is not optimal "
            "(a solver that is not exact, or a fixed beta above 1)"
        )
    if alpha > 1 + tolerance:
        return "undefined", f"α = {alpha:.6g} > 1: π̂ scores above π*, so π* is not optimal"
    return ("adaptable" if alpha >= beta - tolerance else "unadaptable"), None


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
