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
