"""A study as a whole: groups of participants and the differences between them.

A study asks what share of participants showed a preference that is safe to adopt, how α is
spread, and whether either differs between conditions. Each participant counts once, with its
current evaluation. For the whole study, each batch and each value of a metadata key:

- verdict and preference-case counts, and the share adaptable with a Wilson 95% interval
  (scipy's ``binomtest(...).proportion_ci(method="wilson")``);
- α's mean, median and a seeded bootstrap 95% interval of the mean (``scipy.stats.bootstrap``);
- β, the returns and the EVD (means).

Between two groups of one key: the difference in share adaptable with Newcombe's interval
(method 10 of Newcombe 1998, from the two Wilson intervals), Fisher's exact test on the 2×2
table, and the difference in α's mean with the Mann–Whitney U test (two-sided) and its effect
size, the rank-biserial correlation, with Newcombe's (2006) score-type interval.
"""

from __future__ import annotations

import dataclasses
import functools
import itertools
import math
import statistics
from collections import Counter
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, fields
from typing import Any

import numpy as np

CONFIDENCE = 0.95
ANALYSED_KEYS = (
    "verdict",
    "preference_case",
    "alpha",
    "beta",
    "optimal_return",
    "least_ideal_return",
    "learned_return",
    "evd",
)
"""What each participant's row must carry to be analysed (a result row, service.read.queries.ROW_KEYS, has more)."""


@dataclass(frozen=True)
class Group:
    """The participants of one value of one grouping (``by``: study, batch or a metadata key)."""

    by: str
    value: str
    participants: int
    adaptable: int
    unadaptable: int
    depends: int
    """The data do not decide the verdict (α's interval over R̂'s optimal policies straddles β)."""
    undefined: int
    preference_cases: dict[str, int]
    share_adaptable: float | None
    """Among the participants with a verdict (adaptable or unadaptable, not depends or undefined);
    None when none has."""
    share_adaptable_ci: list[float] | None
    alpha_mean: float | None
    alpha_median: float | None
    alpha_ci: list[float] | None
    """Bootstrap 95% interval of α's mean; None below two participants."""
    beta: float | None
    optimal_return_mean: float | None
    least_ideal_return_mean: float | None
    learned_return_mean: float | None
    evd_mean: float | None


@dataclass(frozen=True)
class GroupComparison:
    """Group ``a`` against group ``b`` of one key."""

    by: str
    a: str
    b: str
    share_difference: float | None
    """share_adaptable(a) − share_adaptable(b)."""
    share_difference_ci: list[float] | None
    fisher_p: float | None
    alpha_difference: float | None
    """mean α(a) − mean α(b)."""
    mannwhitney_p: float | None
    alpha_effect: float | None = None
    """The rank-biserial correlation of α, 2·U/(n_a·n_b) − 1 in [−1, 1]: above 0 where a's α tend
    to be higher (Mann–Whitney's U of a)."""
    alpha_effect_ci: list[float] | None = None
    """95% interval of ``alpha_effect``: ``rank_biserial_interval``."""
    fisher_p_holm: float | None = None
    """``fisher_p`` adjusted by Holm's method over the comparisons of the same key."""
    mannwhitney_p_holm: float | None = None
    """``mannwhitney_p`` adjusted by Holm's method over the comparisons of the same key."""
    small_n: bool = False
    """A group of fewer than SMALL_GROUP participants: tests and intervals say little."""


SMALL_GROUP = 5
"""Below this many participants a group's comparisons carry the small-n note."""


def holm(p_values: Sequence[float | None]) -> list[float | None]:
    """Holm's step-down adjustment of a family of p-values (None: no test, left out of the
    family). By hand: scipy has only Benjamini-Hochberg, and statsmodels is a whole dependency
    for these lines."""
    tested = sorted((p, i) for i, p in enumerate(p_values) if p is not None)
    adjusted: list[float | None] = [None] * len(p_values)
    running = 0.0
    for rank, (p, i) in enumerate(tested):
        running = max(running, min(1.0, (len(tested) - rank) * p))
        adjusted[i] = running
    return adjusted


@functools.lru_cache(maxsize=4096)
def wilson_interval(successes: int, trials: int, *, confidence: float = CONFIDENCE) -> tuple[float, float]:
    """Cached: a study of one-participant batches asks for the same few (k, n) thousands of times."""
    from scipy import stats  # lazy: it takes a second to import, and only the report needs it

    interval = stats.binomtest(successes, trials).proportion_ci(confidence_level=confidence, method="wilson")
    return float(interval.low), float(interval.high)


def newcombe_interval(
    successes_a: int, trials_a: int, successes_b: int, trials_b: int, *, confidence: float = CONFIDENCE
) -> tuple[float, float]:
    """Newcombe's hybrid score interval of p_a − p_b; scipy has none for independent
    proportions, and it is the one built from the Wilson intervals reported beside it."""
    p_a, p_b = successes_a / trials_a, successes_b / trials_b
    low_a, high_a = wilson_interval(successes_a, trials_a, confidence=confidence)
    low_b, high_b = wilson_interval(successes_b, trials_b, confidence=confidence)
    difference = p_a - p_b
    return (
        difference - math.sqrt((p_a - low_a) ** 2 + (high_b - p_b) ** 2),
        difference + math.sqrt((high_a - p_a) ** 2 + (p_b - low_b) ** 2),
    )


def rank_biserial_interval(
    effect: float, n_a: int, n_b: int, *, confidence: float = CONFIDENCE
) -> tuple[float, float]:
    """Interval of the rank-biserial r = 2θ − 1, θ = U/(n_a·n_b) (the probability that a's α beats
    b's, ties half): Newcombe's (2006) score-type interval of θ (his method 5), the θ with
    (θ − θ̂)² = z²·V(θ), V Hanley and McNeil's variance with both sizes set to their mean.
    Analytic, not a bootstrap: cheap for every pair of a key, and not collapsed to a point
    where the groups do not overlap (r = ±1), as percentile bootstrap and Wald intervals are."""
    from scipy import optimize, stats  # lazy: as in wilson_interval

    z = float(stats.norm.ppf(0.5 + confidence / 2))
    observed = min(1.0, max(0.0, (effect + 1) / 2))
    size = (n_a + n_b) / 2

    def gap(theta: float) -> float:
        variance = theta * (1 - theta) / (n_a * n_b) * (
            1 + (size - 1) * ((1 - theta) / (2 - theta) + theta / (1 + theta))
        )
        return (theta - observed) ** 2 - z * z * variance

    # gap ≥ 0 at θ = 0 and 1, < 0 just inside θ̂: one root on each side.
    inside = min(max(observed, 1e-12), 1 - 1e-12)
    low = 0.0 if observed <= 0 else optimize.brentq(gap, 0.0, inside)
    high = 1.0 if observed >= 1 else optimize.brentq(gap, inside, 1.0)
    return 2 * low - 1, 2 * high - 1


BOOTSTRAP_RESAMPLES = 9999
BOOTSTRAP_CHUNK = 2**18
"""Resampled values per scipy batch: all 9,999 resamples of 10,000 values at once took 1.6 GiB
(indices and values) and longer than chunks that stay in the cache; the draws are the same."""


def bootstrap_mean_interval(
    values: Sequence[float] | np.ndarray, *, seed: int, confidence: float = CONFIDENCE
) -> tuple[float, float] | None:
    """Percentile bootstrap interval of the mean (seeded); None below two values or when all are equal."""
    from scipy import stats  # lazy: as in wilson_interval

    data = np.asarray(values, dtype=np.float64)
    if len(data) < 2:
        return None
    if np.all(data == data[0]):
        return float(data[0]), float(data[0])
    result = stats.bootstrap(
        (data,),
        np.mean,
        confidence_level=confidence,
        n_resamples=BOOTSTRAP_RESAMPLES,
        batch=max(1, BOOTSTRAP_CHUNK // len(data)),
        method="percentile",
        rng=np.random.default_rng(seed),
    )
    return float(result.confidence_interval.low), float(result.confidence_interval.high)


def _mean(values: Iterable[float | None]) -> float | None:
    present = [v for v in values if v is not None]
    return statistics.fmean(present) if present else None


@dataclass(frozen=True)
class GroupCounts:
    """What a group's figures need besides α's values: counts and means, as SQL aggregates them
    (``service.read.queries.group_counts``) or as ``count_rows`` counts a list of rows."""

    verdicts: Mapping[str, int]
    preference_cases: Mapping[str, int]
    betas: Sequence[float]
    """Its distinct β values."""
    optimal_return_mean: float | None
    least_ideal_return_mean: float | None
    learned_return_mean: float | None
    evd_mean: float | None


def count_rows(rows: Sequence[Mapping[str, Any]]) -> GroupCounts:
    return GroupCounts(
        verdicts=Counter(r["verdict"] for r in rows),
        preference_cases=Counter(r["preference_case"] for r in rows),
        betas=sorted({float(r["beta"]) for r in rows}),
        optimal_return_mean=_mean(r["optimal_return"] for r in rows),
        least_ideal_return_mean=_mean(r["least_ideal_return"] for r in rows),
        learned_return_mean=_mean(r["learned_return"] for r in rows),
        evd_mean=_mean(r["evd"] for r in rows),
    )


def median(values: np.ndarray) -> float:
    """``statistics.median`` of an array (the same value: the middle one, or the mean of two)."""
    ordered = np.sort(values)
    middle = len(ordered) // 2
    return float(ordered[middle]) if len(ordered) % 2 else (float(ordered[middle - 1]) + float(ordered[middle])) / 2


def group_of(*, by: str, value: str, counts: GroupCounts, alphas: np.ndarray, seed: int = 0) -> Group:
    """One group's figures from its counts and its participants' α (in submission order: the
    bootstrap resamples them in that order)."""
    adaptable, unadaptable = counts.verdicts.get("adaptable", 0), counts.verdicts.get("unadaptable", 0)
    decided = adaptable + unadaptable
    depends = counts.verdicts.get("depends", 0)
    participants = sum(counts.verdicts.values())
    interval = bootstrap_mean_interval(alphas, seed=seed)
    betas = sorted(counts.betas)
    return Group(
        by=by,
        value=value,
        participants=participants,
        adaptable=adaptable,
        unadaptable=unadaptable,
        depends=depends,
        undefined=participants - decided - depends,
        preference_cases=dict(sorted((k, v) for k, v in counts.preference_cases.items() if v)),
        share_adaptable=adaptable / decided if decided else None,
        share_adaptable_ci=list(wilson_interval(adaptable, decided)) if decided else None,
        alpha_mean=math.fsum(alphas.tolist()) / len(alphas) if len(alphas) else None,  # statistics.fmean's sum
        alpha_median=median(alphas) if len(alphas) else None,
        alpha_ci=list(interval) if interval else None,
        beta=betas[0] if len(betas) == 1 else _mean(betas),
        optimal_return_mean=counts.optimal_return_mean,
        least_ideal_return_mean=counts.least_ideal_return_mean,
        learned_return_mean=counts.learned_return_mean,
        evd_mean=counts.evd_mean,
    )


def describe_group(*, by: str, value: str, rows: Sequence[Mapping[str, Any]], seed: int = 0) -> Group:
    """One group's figures from its participants' rows (one row per participant)."""
    alphas = np.array([float(r["alpha"]) for r in rows], dtype=np.float64)
    return group_of(by=by, value=value, counts=count_rows(rows), alphas=alphas, seed=seed)


def compare_groups(
    *, by: str, a: Group, b: Group, alphas_a: Sequence[float] | np.ndarray, alphas_b: Sequence[float] | np.ndarray
) -> GroupComparison:
    from scipy import stats  # lazy: as in wilson_interval

    decided_a, decided_b = a.adaptable + a.unadaptable, b.adaptable + b.unadaptable
    share_difference = ci = fisher_p = None
    if decided_a and decided_b:
        share_difference = a.adaptable / decided_a - b.adaptable / decided_b
        ci = list(newcombe_interval(a.adaptable, decided_a, b.adaptable, decided_b))
        table = np.array([[a.adaptable, a.unadaptable], [b.adaptable, b.unadaptable]])
        fisher_p = float(stats.fisher_exact(table).pvalue)
    mannwhitney_p = alpha_difference = alpha_effect = effect_ci = None
    if len(alphas_a) and len(alphas_b):
        alpha_difference = statistics.fmean(alphas_a) - statistics.fmean(alphas_b)
        test = stats.mannwhitneyu(alphas_a, alphas_b, alternative="two-sided")
        mannwhitney_p = float(test.pvalue)
        alpha_effect = 2 * float(test.statistic) / (len(alphas_a) * len(alphas_b)) - 1
        effect_ci = list(rank_biserial_interval(alpha_effect, len(alphas_a), len(alphas_b)))
    return GroupComparison(
        by=by, a=a.value, b=b.value, share_difference=share_difference, share_difference_ci=ci,
        fisher_p=fisher_p, alpha_difference=alpha_difference, mannwhitney_p=mannwhitney_p, alpha_effect=alpha_effect,
        alpha_effect_ci=effect_ci,
        small_n=min(a.participants, b.participants) < SMALL_GROUP,
    )


def label(value: Any) -> str:
    """A metadata value as a group's name: text as itself, null or missing as "(none)"."""
    return "(none)" if value is None else value if isinstance(value, str) else str(value)


@dataclass(frozen=True)
class Grouping:
    """The groups of one grouping (``by``: "study", "batch" or a metadata key), in report order."""

    by: str
    counts: dict[str, GroupCounts]
    alphas: dict[str, np.ndarray]
    """Each group's α, in submission order."""


def analyse_groupings(groupings: Sequence[Grouping], *, seed: int = 0) -> dict[str, Any]:
    """The report's groups (every group of every grouping) and comparisons (between every pair
    of groups of each metadata key)."""
    groups: list[Group] = []
    comparisons: list[GroupComparison] = []
    for grouping in groupings:
        described = {
            value: group_of(by=grouping.by, value=value, counts=counts, alphas=grouping.alphas[value], seed=seed)
            for value, counts in grouping.counts.items()
        }
        groups += described.values()
        if grouping.by in ("study", "batch"):
            continue
        family = [
            compare_groups(
                by=grouping.by, a=described[a], b=described[b],
                alphas_a=grouping.alphas[a], alphas_b=grouping.alphas[b],
            )
            for a, b in itertools.combinations(sorted(described), 2)
        ]
        fisher = holm([c.fisher_p for c in family])
        ranks = holm([c.mannwhitney_p for c in family])
        comparisons += [
            dataclasses.replace(c, fisher_p_holm=f, mannwhitney_p_holm=m)
            for c, f, m in zip(family, fisher, ranks, strict=True)
        ]
    return {"groups": [_plain(g) for g in groups], "comparisons": [_plain(c) for c in comparisons]}


def _plain(figures: Group | GroupComparison) -> dict[str, Any]:
    """``dataclasses.asdict`` without its deep copy (a tenth of the report's time at 5,000
    groups): the lists and dicts in a group are its own already."""
    return {f.name: getattr(figures, f.name) for f in fields(figures)}


def _grouping(by: str, members: Mapping[str, Sequence[Mapping[str, Any]]]) -> Grouping:
    return Grouping(
        by=by,
        counts={value: count_rows(rows) for value, rows in members.items()},
        alphas={value: np.array([r["alpha"] for r in rows], dtype=np.float64) for value, rows in members.items()},
    )


def analyse(*, rows: Sequence[Mapping[str, Any]], by: Sequence[str] = (), seed: int = 0) -> dict[str, Any]:
    """Groups and comparisons of a study's participants (one row each, with ``batch`` and
    ``metadata``): the whole study, each batch, and each value of every ``by`` metadata key;
    comparisons between every pair of values of each ``by`` key. The report computes the same
    from SQL aggregates (``service.read.reports.study_analysis``); this is the computation from rows."""
    missing = [key for key in ANALYSED_KEYS if rows and key not in rows[0]]
    if missing:
        raise ValueError(f"participant rows lack {', '.join(missing)}")
    groupings = [_grouping("study", {"all": rows})]
    batches: dict[str, list[Mapping[str, Any]]] = {}
    for r in rows:
        batches.setdefault(str(r.get("batch")), []).append(r)
    groupings.append(_grouping("batch", batches))
    for key in by:
        values: dict[str, list[Mapping[str, Any]]] = {}
        for r in rows:
            values.setdefault(label((r.get("metadata") or {}).get(key)), []).append(r)
        groupings.append(_grouping(key, dict(sorted(values.items()))))
    return analyse_groupings(groupings, seed=seed)
