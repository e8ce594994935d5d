"""The two statistics the paper's tables need, straight from scipy.stats.

- `wilson_interval(k, n)`: the Wilson score interval for a success rate (good at 0/11 and 40/40,
  where the normal approximation gives impossible bounds).
- `fisher_comparison(k, n, k_ref, n_ref)`: Fisher's exact test on the 2x2 table
  [[k, n-k], [k_ref, n_ref-k_ref]]; two-sided, and one-sided with the alternative
  "this condition's success rate is higher than the reference's" (odds ratio > 1).
- `mcnemar_comparison(better, worse)`: McNemar's exact test for episodes paired by seed (the same
  scene and sampler noise in both conditions): a binomial test with p = 1/2 on the discordant pairs,
  `better` = pairs where only this condition succeeded, `worse` = pairs where only the reference did;
  two-sided, and one-sided with H1 "this condition is better" (better > worse in expectation).
  Concordant pairs carry no information about the difference and do not enter the test.
- `paired_difference_interval(both, better, worse, neither)`: a confidence interval for the success-rate
  difference on paired seeds, Newcombe's hybrid score interval for paired proportions (method 10 of
  Newcombe 1998, Stat. Med. 17:2635): Wilson intervals of both rates, combined with the pairs' correlation.
  Unlike the Wald interval it stays inside [-1, 1] and does not collapse when one discordant cell is 0
  (with both discordant cells 0 it is the point 0, a known property of method 10).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

ONE_SIDED_ALTERNATIVE = "condition success rate > baseline success rate"


def wilson_interval(successes: int, episodes: int, confidence: float = 0.95) -> tuple[float, float]:
    """Wilson score interval for successes/episodes; (nan, nan) when there are no episodes."""
    if episodes == 0:
        return (math.nan, math.nan)
    from scipy.stats import binomtest

    ci = binomtest(successes, episodes).proportion_ci(confidence_level=confidence, method="wilson")
    return (float(ci.low), float(ci.high))


@dataclass(frozen=True)
class FisherComparison:
    difference: float  # condition rate - reference rate (a fraction, not percentage points)
    odds_ratio: float  # sample odds ratio of the 2x2 table (inf when the reference has no successes)
    p_two_sided: float  # Fisher's exact test, two-sided
    p_one_sided: float  # Fisher's exact test, H1: the condition's rate is higher than the reference's


def fisher_comparison(successes: int, episodes: int, ref_successes: int, ref_episodes: int) -> FisherComparison:
    """Compare one condition with the reference condition; NaNs when either has no episodes."""
    if episodes == 0 or ref_episodes == 0:
        return FisherComparison(math.nan, math.nan, math.nan, math.nan)
    from scipy.stats import fisher_exact

    table = [[successes, episodes - successes], [ref_successes, ref_episodes - ref_successes]]
    two = fisher_exact(table, alternative="two-sided")
    one = fisher_exact(table, alternative="greater")
    return FisherComparison(
        difference=successes / episodes - ref_successes / ref_episodes,
        odds_ratio=float(two.statistic),
        p_two_sided=float(two.pvalue),
        p_one_sided=float(one.pvalue),
    )


PAIRED_ALTERNATIVE = "among seeds where exactly one condition succeeded, the condition succeeded more often than baseline"


@dataclass(frozen=True)
class McNemarComparison:
    pairs: int  # episodes paired by seed (both conditions labelled)
    better: int  # discordant pairs: the condition succeeded, the reference did not
    worse: int  # discordant pairs: the reference succeeded, the condition did not
    p_two_sided: float  # exact McNemar (binomial test on better of better + worse, p = 1/2), two-sided
    p_one_sided: float  # exact McNemar, H1: the condition is better (P(better) > 1/2)


def mcnemar_comparison(better: int, worse: int, pairs: int) -> McNemarComparison:
    """Exact McNemar from the discordant counts; NaNs without pairs, p = 1 when no pair is discordant."""
    if pairs == 0:
        return McNemarComparison(0, 0, 0, math.nan, math.nan)
    discordant = better + worse
    if discordant == 0:
        return McNemarComparison(pairs, 0, 0, 1.0, 1.0)
    from scipy.stats import binomtest

    two = binomtest(better, discordant, 0.5, alternative="two-sided").pvalue
    one = binomtest(better, discordant, 0.5, alternative="greater").pvalue
    return McNemarComparison(pairs, better, worse, float(two), float(one))


def paired_difference_interval(both: int, better: int, worse: int, neither: int, confidence: float = 0.95) -> tuple[float, float]:
    """Newcombe's (1998, method 10) interval for P(condition succeeds) - P(reference succeeds) on paired seeds.

    both / better / worse / neither: pairs where both succeeded, only the condition, only the reference, neither.
    (nan, nan) without pairs.
    """
    n = both + better + worse + neither
    if n == 0:
        return (math.nan, math.nan)
    p1, p2 = (both + better) / n, (both + worse) / n  # the condition's and the reference's rate on these seeds
    l1, u1 = wilson_interval(both + better, n, confidence)
    l2, u2 = wilson_interval(both + worse, n, confidence)
    denominator = (both + better) * (worse + neither) * (both + worse) * (better + neither)
    phi = (both * neither - better * worse) / math.sqrt(denominator) if denominator > 0 else 0.0
    d = p1 - p2
    lower = math.sqrt(max(0.0, (p1 - l1) ** 2 - 2 * phi * (p1 - l1) * (u2 - p2) + (u2 - p2) ** 2))
    upper = math.sqrt(max(0.0, (u1 - p1) ** 2 - 2 * phi * (u1 - p1) * (p2 - l2) + (p2 - l2) ** 2))
    return (max(-1.0, d - lower), min(1.0, d + upper))
