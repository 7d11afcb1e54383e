"""Study statistics against closed forms, a published example and scipy, on fixed data."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import stats

from service.read.analysis import (
    analyse,
    bootstrap_mean_interval,
    holm,
    newcombe_interval,
    rank_biserial_interval,
    wilson_interval,
)
from tests.samples import ANALYSIS_STUDY, analysis_row

Z = stats.norm.ppf(0.975)


@pytest.mark.parametrize("k, n", [(0, 5), (3, 10), (7, 7), (56, 70)])
def test_wilson_interval_is_the_closed_form(k, n):
    p = k / n
    centre = (p + Z**2 / (2 * n)) / (1 + Z**2 / n)
    half = Z * math.sqrt(p * (1 - p) / n + Z**2 / (4 * n**2)) / (1 + Z**2 / n)
    assert wilson_interval(k, n) == pytest.approx((centre - half, centre + half), abs=1e-12)


def test_newcombe_interval_matches_the_published_example():
    # Newcombe (1998), Statistics in Medicine 17:873, example (a): 56/70 − 48/80, method 10.
    low, high = newcombe_interval(56, 70, 48, 80)
    assert (round(low, 4), round(high, 4)) == (0.0524, 0.3339)


def test_bootstrap_interval_is_seeded_and_brackets_the_mean():
    values = [0.1, 0.5, 0.9, 1.0, 0.3, 0.7]
    interval = bootstrap_mean_interval(values, seed=4)
    assert interval == bootstrap_mean_interval(values, seed=4)
    assert interval[0] < sum(values) / len(values) < interval[1]
    assert bootstrap_mean_interval([0.5], seed=0) is None
    assert bootstrap_mean_interval([0.5, 0.5], seed=0) == (0.5, 0.5)


def test_conditions_of_the_thesis_study():
    report = analyse(rows=ANALYSIS_STUDY, by=["condition"], seed=0)
    groups = {(g["by"], g["value"]): g for g in report["groups"]}
    a, b = groups[("condition", "A")], groups[("condition", "B")]
    assert (a["participants"], a["adaptable"], a["unadaptable"]) == (5, 5, 0)
    assert (b["participants"], b["adaptable"], b["unadaptable"]) == (5, 2, 3)
    assert b["preference_cases"] == {"new_ties": 3, "tie_breaking": 2}
    assert a["share_adaptable"] == 1.0 and b["share_adaptable"] == 0.4
    assert a["share_adaptable_ci"] == pytest.approx(list(wilson_interval(5, 5)))
    assert groups[("study", "all")]["participants"] == 10 and groups[("study", "all")]["adaptable"] == 7
    assert {g["value"] for g in report["groups"] if g["by"] == "batch"} == {"b1", "b2"}
    (comparison,) = report["comparisons"]
    assert (comparison["a"], comparison["b"]) == ("A", "B")
    assert comparison["share_difference"] == pytest.approx(0.6)
    assert comparison["share_difference_ci"] == pytest.approx(list(newcombe_interval(5, 5, 2, 5)))
    fisher = stats.fisher_exact([[5, 0], [2, 3]])
    assert comparison["fisher_p"] == pytest.approx(fisher.pvalue)
    assert comparison["fisher_p"] == pytest.approx(1 / 6)  # two tables as extreme, 10/120 each
    alphas_b = [8 / 150] * 3 + [1.0] * 2
    assert comparison["alpha_difference"] == pytest.approx(0.9 - sum(alphas_b) / 5)
    assert comparison["mannwhitney_p"] == pytest.approx(
        stats.mannwhitneyu([0.9] * 5, alphas_b, alternative="two-sided").pvalue
    )


def test_a_group_without_verdicts_has_no_share():
    rows = [analysis_row("undefined", 0.5, condition="C")]
    (study, _batch) = analyse(rows=rows)["groups"]
    assert study["undefined"] == 1 and study["share_adaptable"] is None and study["share_adaptable_ci"] is None
    assert study["alpha_ci"] is None  # one participant: no interval


def test_the_bootstrap_in_chunks_draws_what_one_batch_draws():
    """Chunked to bound its memory (BOOTSTRAP_CHUNK values at a time), the interval is scipy's
    with every resample drawn at once, to the last bit."""
    import numpy as np

    from service.read.analysis import BOOTSTRAP_CHUNK, BOOTSTRAP_RESAMPLES

    values = np.random.default_rng(5).random(301)
    assert BOOTSTRAP_CHUNK // len(values) < BOOTSTRAP_RESAMPLES  # it does draw in several chunks
    whole = stats.bootstrap((values,), np.mean, confidence_level=0.95, n_resamples=BOOTSTRAP_RESAMPLES,
                            method="percentile", rng=np.random.default_rng(7)).confidence_interval
    assert bootstrap_mean_interval(values, seed=7) == (whole.low, whole.high)


def holm_by_brute_force(p_values):
    """Holm's adjusted p of each test: the largest, over the first k sorted p's, of (m − j) p_(j)."""
    order = sorted(range(len(p_values)), key=lambda i: p_values[i])
    m = len(p_values)
    out = [0.0] * m
    for k, i in enumerate(order):
        out[i] = min(1.0, max((m - j) * p_values[order[j]] for j in range(k + 1)))
    return out


def test_holm_adjusts_each_keys_family_and_marks_small_groups():
    rows = (
        [analysis_row("adaptable", 1.0, condition="A") for _ in range(6)]
        + [analysis_row("unadaptable", 0.1, condition="B") for _ in range(6)]
        + [analysis_row("adaptable", 0.9, condition="C"), analysis_row("unadaptable", 0.2, condition="C")]
        + [analysis_row("adaptable", 0.95, condition="D") for _ in range(5)]
    )
    comparisons = analyse(rows=rows, by=["condition"])["comparisons"]
    assert len(comparisons) == 6  # every pair of A, B, C, D
    for test in ("fisher_p", "mannwhitney_p"):
        raw = [c[test] for c in comparisons]
        assert [c[f"{test}_holm"] for c in comparisons] == pytest.approx(holm_by_brute_force(raw))
        assert all(c[f"{test}_holm"] >= c[test] for c in comparisons)
    assert {(c["a"], c["b"]) for c in comparisons if c["small_n"]} == {("A", "C"), ("B", "C"), ("C", "D")}
    a_b = next(c for c in comparisons if (c["a"], c["b"]) == ("A", "B"))
    assert a_b["alpha_effect"] == 1.0  # every α of A above every α of B
    low, high = a_b["alpha_effect_ci"]
    assert 0 < low < 1 and high == 1.0  # complete separation: an interval, not the point 1
    assert holm([0.01, None, 0.04, 0.03]) == pytest.approx([0.03, None, 0.06, 0.06])


def test_the_rank_biserial_interval_covers_the_truth_about_95_percent_of_the_time():
    """Normal samples shifted by 1 (r = 2·Φ(1/√2) − 1 = 0.52), 10 against 10: the interval holds
    the true r in 94–97 % of 400 draws, and narrows with more participants."""
    rng = np.random.default_rng(3)
    truth = 2 * stats.norm.cdf(1 / np.sqrt(2)) - 1
    held = 0
    for _ in range(400):
        a, b = rng.normal(1, 1, 10), rng.normal(0, 1, 10)
        r = 2 * stats.mannwhitneyu(a, b).statistic / 100 - 1
        low, high = rank_biserial_interval(r, 10, 10)
        assert -1 <= low <= r <= high <= 1
        held += low <= truth <= high
    assert 0.92 <= held / 400 <= 0.98
    narrow, wide = rank_biserial_interval(0.5, 100, 100), rank_biserial_interval(0.5, 10, 10)
    assert narrow[1] - narrow[0] < (wide[1] - wide[0]) / 2
