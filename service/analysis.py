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
table, and the difference in α's mean with the Mann–Whitney U test (two-sided).
"""

from __future__ import annotations

import itertools
import math
import statistics
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

CONFIDENCE = 0.95
ROW_KEYS = (
    "verdict",
    "preference_case",
    "alpha",
    "beta",
    "optimal_return",
    "least_ideal_return",
    "learned_return",
    "evd",
)
"""What each participant's row must carry."""


@dataclass(frozen=True)
class Group:
    """The participants of one value of one grouping (``by``: study, batch or a metadata key)."""

    by: str
    value: str
    participants: int
    adaptable: int
    unadaptable: int
    undefined: int
    preference_cases: dict[str, int]
    share_adaptable: float | None
    """Among the participants with a verdict (adaptable or unadaptable); None when none has."""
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


def wilson_interval(successes: int, trials: int, *, confidence: float = CONFIDENCE) -> tuple[float, float]:
    from scipy import stats  # imported here: it takes seconds, and only the report needs it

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


def bootstrap_mean_interval(
    values: Sequence[float], *, seed: int, confidence: float = CONFIDENCE
) -> tuple[float, float] | None:
    """Percentile bootstrap interval of the mean (seeded); None below two values or when all are equal."""
    from scipy import stats

    data = np.asarray(values, dtype=np.float64)
    if len(data) < 2:
        return None
    if np.all(data == data[0]):
        return float(data[0]), float(data[0])
    result = stats.bootstrap(
        (data,),
        np.mean,
        confidence_level=confidence,
        n_resamples=9999,
        method="percentile",
        rng=np.random.default_rng(seed),
    )
    return float(result.confidence_interval.low), float(result.confidence_interval.high)


def _mean(values: Iterable[float | None]) -> float | None:
    present = [v for v in values if v is not None]
    return statistics.fmean(present) if present else None


def describe_group(*, by: str, value: str, rows: Sequence[Mapping[str, Any]], seed: int = 0) -> Group:
    """One group's figures from its participants' rows (one row per participant)."""
    verdicts = [r["verdict"] for r in rows]
    adaptable, unadaptable = verdicts.count("adaptable"), verdicts.count("unadaptable")
    decided = adaptable + unadaptable
    cases: dict[str, int] = {}
    for r in rows:
        cases[r["preference_case"]] = cases.get(r["preference_case"], 0) + 1
    alphas = [float(r["alpha"]) for r in rows]
    interval = bootstrap_mean_interval(alphas, seed=seed)
    betas = sorted({float(r["beta"]) for r in rows})
    return Group(
        by=by,
        value=value,
        participants=len(rows),
        adaptable=adaptable,
        unadaptable=unadaptable,
        undefined=len(rows) - decided,
        preference_cases=dict(sorted(cases.items())),
        share_adaptable=adaptable / decided if decided else None,
        share_adaptable_ci=list(wilson_interval(adaptable, decided)) if decided else None,
        alpha_mean=statistics.fmean(alphas) if alphas else None,
        alpha_median=statistics.median(alphas) if alphas else None,
        alpha_ci=list(interval) if interval else None,
        beta=betas[0] if len(betas) == 1 else _mean(betas),
        optimal_return_mean=_mean(r["optimal_return"] for r in rows),
        least_ideal_return_mean=_mean(r["least_ideal_return"] for r in rows),
        learned_return_mean=_mean(r["learned_return"] for r in rows),
        evd_mean=_mean(r["evd"] for r in rows),
    )


def compare_groups(
    *, by: str, a: Group, b: Group, alphas_a: Sequence[float], alphas_b: Sequence[float]
) -> GroupComparison:
    from scipy import stats

    decided_a, decided_b = a.adaptable + a.unadaptable, b.adaptable + b.unadaptable
    share_difference = ci = fisher_p = None
    if decided_a and decided_b:
        share_difference = a.adaptable / decided_a - b.adaptable / decided_b
        ci = list(newcombe_interval(a.adaptable, decided_a, b.adaptable, decided_b))
        table = np.array([[a.adaptable, a.unadaptable], [b.adaptable, b.unadaptable]])
        fisher_p = float(stats.fisher_exact(table).pvalue)
    mannwhitney_p = alpha_difference = None
    if alphas_a and alphas_b:
        alpha_difference = statistics.fmean(alphas_a) - statistics.fmean(alphas_b)
        mannwhitney_p = float(stats.mannwhitneyu(alphas_a, alphas_b, alternative="two-sided").pvalue)
    return GroupComparison(
        by=by, a=a.value, b=b.value, share_difference=share_difference, share_difference_ci=ci,
        fisher_p=fisher_p, alpha_difference=alpha_difference, mannwhitney_p=mannwhitney_p,
    )


def _label(value: Any) -> str:
    return "(none)" if value is None else value if isinstance(value, str) else str(value)


def analyse(*, rows: Sequence[Mapping[str, Any]], by: Sequence[str] = (), seed: int = 0) -> dict[str, Any]:
    """Groups and comparisons of a study's participants (one row each, with ``batch`` and
    ``metadata``): the whole study, each batch, and each value of every ``by`` metadata key;
    comparisons between every pair of values of each ``by`` key."""
    missing = [key for key in ROW_KEYS if rows and key not in rows[0]]
    if missing:
        raise ValueError(f"participant rows lack {', '.join(missing)}")
    groups: list[Group] = [describe_group(by="study", value="all", rows=rows, seed=seed)]
    batches: dict[str, list[Mapping[str, Any]]] = {}
    for r in rows:
        batches.setdefault(str(r.get("batch")), []).append(r)
    groups += [describe_group(by="batch", value=b, rows=members, seed=seed) for b, members in batches.items()]
    comparisons: list[GroupComparison] = []
    for key in by:
        values: dict[str, list[Mapping[str, Any]]] = {}
        for r in rows:
            values.setdefault(_label((r.get("metadata") or {}).get(key)), []).append(r)
        described = {
            v: describe_group(by=key, value=v, rows=members, seed=seed) for v, members in sorted(values.items())
        }
        groups += described.values()
        for a, b in itertools.combinations(sorted(described), 2):
            comparisons.append(compare_groups(
                by=key, a=described[a], b=described[b],
                alphas_a=[float(r["alpha"]) for r in values[a]], alphas_b=[float(r["alpha"]) for r in values[b]],
            ))
    return {"groups": [asdict(g) for g in groups], "comparisons": [asdict(c) for c in comparisons]}
