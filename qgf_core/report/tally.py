"""Collect labelled evaluation episodes, group them by the session's condition, and count them.

Which episodes: every dataset under data/raw/ that has a `qgf_session.json` (or only the datasets
named), and in each one every episode the session recorded or the labels name. An episode without a
label is never dropped: it is listed by name in its condition's `unlabelled` and left out of the
rate's denominator, so the table says how many are still to be labelled.

Episode windows (`--episodes`): indices are each dataset's own LeRobotDataset episode indices
(0-based, as `qgf label` and lerobot show them); they are never renumbered across datasets. A plain
window such as `118-157` or `0-9,12` applies to every dataset, so when several datasets share a
condition each contributes its own episodes in that window. A window for one dataset is written
`NAME:77-116`; several are separated by `;` or spaces (`base:77-116;guided:0-39`), and a plain window
given beside them applies to the datasets not named.

Pairing (McNemar's test): simulator episodes carry their seed in `qgf_session.json`, and the same
seed gives the same scene and sampler noise in every condition. A condition's episode is paired
with the baseline's episode of the same seed (and the same distractor setting); a seed that occurs
more than once within one condition is ambiguous and left out of the pairing (and said so).
"""

from __future__ import annotations

import math
import os
import re
from dataclasses import dataclass, field
from pathlib import Path

from qgf_core.errors import QGFError
from qgf_core.paths import raw_dir
from qgf_core.report.stats import ONE_SIDED_ALTERNATIVE, PAIRED_ALTERNATIVE, fisher_comparison, mcnemar_comparison, paired_difference_interval, wilson_interval
from qgf_core.rollouts.labels import read_labels
from qgf_core.rollouts.layout import SESSION_FILE
from qgf_core.rollouts.session import read_session


@dataclass(frozen=True)
class EpisodeRef:
    dataset: str  # dataset directory name
    episode_index: int  # episode index inside that dataset

    def __str__(self) -> str:
        return f"{self.dataset}#{self.episode_index}"


@dataclass
class ConditionTally:
    condition: str  # the session's condition tag
    datasets: list[str] = field(default_factory=list)  # datasets recorded under this condition
    episodes: int = 0  # labelled episodes counted (the rate's denominator)
    successes: int = 0  # episodes labelled success
    timeouts: int = 0  # episodes labelled timeout (a subset of failures)
    unlabelled: list[EpisodeRef] = field(default_factory=list)  # in the window but without a label
    durations: list[float] = field(default_factory=list)  # duration_s of counted episodes that have one
    seeded: list[tuple[tuple[int, bool], str]] = field(default_factory=list)  # ((seed, distractor), outcome) of counted episodes with a seed

    @property
    def failures(self) -> int:
        """Every counted episode that did not succeed, timeouts included."""
        return self.episodes - self.successes

    @property
    def rate(self) -> float:
        return self.successes / self.episodes if self.episodes else math.nan

    @property
    def interval(self) -> tuple[float, float]:
        return wilson_interval(self.successes, self.episodes)

    @property
    def mean_duration_s(self) -> float:
        return sum(self.durations) / len(self.durations) if self.durations else math.nan


@dataclass
class Comparison:
    condition: str  # the condition compared
    baseline: str  # the reference condition
    difference: float  # success-rate difference, condition - baseline (fraction)
    odds_ratio: float  # sample odds ratio of the 2x2 table
    p_two_sided: float  # Fisher's exact test, two-sided
    p_one_sided: float  # Fisher's exact test, H1: condition rate > baseline rate
    pairs: int = 0  # episodes paired with the baseline by seed
    pairs_better: int = 0  # paired seeds where only this condition succeeded
    pairs_worse: int = 0  # paired seeds where only the baseline succeeded
    mcnemar_p_two_sided: float = math.nan  # McNemar's exact test on the discordant pairs, two-sided
    mcnemar_p_one_sided: float = math.nan  # McNemar's exact test, H1: this condition is better
    pairs_timeouts: int = 0  # timeouts of this condition among the paired episodes
    pairs_baseline_timeouts: int = 0  # the baseline's timeouts on the same seeds
    paired_difference: float = math.nan  # success-rate difference on the paired seeds only: (better - worse) / pairs
    paired_ci_low: float = math.nan  # 95% interval of paired_difference (Newcombe's paired score interval)
    paired_ci_high: float = math.nan


@dataclass
class Report:
    baseline: str  # reference condition for the comparisons
    conditions: list[ConditionTally]  # baseline first, then the others by name
    comparisons: list[Comparison]  # every non-baseline condition against the baseline
    datasets: list[str]  # datasets read
    episode_filter: str | None = None  # the --episodes window as given
    excluded_by_filter: int = 0  # episodes outside the window (asked for, so not "unlabelled")
    skipped: list[str] = field(default_factory=list)  # "dir: reason" for directories not read
    notes: list[str] = field(default_factory=list)  # anything the reader must know (missing baseline, ...)
    one_sided_alternative: str = ONE_SIDED_ALTERNATIVE
    paired_alternative: str = PAIRED_ALTERNATIVE

    @property
    def unlabelled(self) -> list[EpisodeRef]:
        return [ref for c in self.conditions for ref in c.unlabelled]


# --- episode windows ---------------------------------------------------------------------------


def _parse_indices(text: str, where: str) -> set[int]:
    indices: set[int] = set()
    for item in text.split(","):
        item = item.strip()
        if not item:
            continue
        m = re.fullmatch(r"(\d+)\s*-\s*(\d+)|(\d+)", item)
        if m is None:
            raise QGFError(f"--episodes {where!r}: {item!r} is not an episode index or range; write e.g. 118-157 or 3,5,10-12.")
        if m.group(3) is not None:
            indices.add(int(m.group(3)))
            continue
        lo, hi = int(m.group(1)), int(m.group(2))
        if lo > hi:
            raise QGFError(f"--episodes {where!r}: range {item!r} runs backwards; write the smaller index first.")
        indices.update(range(lo, hi + 1))
    if not indices:
        raise QGFError(f"--episodes {where!r} names no episodes; write e.g. 118-157.")
    return indices


def parse_episode_filter(spec: str | None) -> tuple[set[int] | None, dict[str, set[int]]]:
    """`"118-157"` -> ({118..157}, {}); `"a:1-3;b:5 7-9"` -> ({7, 8, 9}, {"a": {1, 2, 3}, "b": {5}})."""
    if spec is None or not spec.strip():
        return None, {}
    default: set[int] | None = None
    per_dataset: dict[str, set[int]] = {}
    for group in re.split(r"[;\s]+", spec.strip()):
        if not group:
            continue
        if ":" in group:
            name, _, rest = group.rpartition(":")
            per_dataset.setdefault(name, set()).update(_parse_indices(rest, group))
        else:
            default = (default or set()) | _parse_indices(group, group)
    return default, per_dataset


# --- collecting ----------------------------------------------------------------------------------


def _resolve_datasets(names: list[str] | None, data_dir: str | os.PathLike | None) -> tuple[list[Path], list[str]]:
    """Named datasets (paths or names under data/raw), or every session directory under data/raw."""
    base = raw_dir(data_dir)
    if names:
        paths = []
        for name in names:
            path = Path(name)
            if not path.is_dir() and (base / name).is_dir():
                path = base / name
            if not path.is_dir():
                raise QGFError(f"Dataset {name} not found (looked for {path} and {base / name}); name a directory written by `qgf record`.")
            if not (path / SESSION_FILE).exists():
                raise QGFError(f"{path} has no {SESSION_FILE}; name a dataset written by `qgf record`.")
            paths.append(path)
        return paths, []
    if not base.is_dir():
        raise QGFError(f"No datasets: {base}/ does not exist; record some with `qgf record` or pass dataset directories.")
    paths, skipped = [], []
    for child in sorted(p for p in base.iterdir() if p.is_dir() and not p.name.startswith(".")):
        if (child / SESSION_FILE).exists():
            paths.append(child)
        else:
            skipped.append(f"{child}: no {SESSION_FILE}")
    if not paths:
        raise QGFError(f"No datasets with a {SESSION_FILE} under {base}/; record some with `qgf record` or pass dataset directories.")
    return paths, skipped


def _by_seed(tally: ConditionTally) -> tuple[dict[tuple[int, bool], str], int]:
    """{(seed, distractor): outcome} of a condition's seeded episodes, and how many keys were ambiguous (dropped)."""
    seen: dict[tuple[int, bool], str] = {}
    dupes: set[tuple[int, bool]] = set()
    for key, outcome in tally.seeded:
        if key in seen:
            dupes.add(key)
        seen[key] = outcome
    return {k: v for k, v in seen.items() if k not in dupes}, len(dupes)


def collect_report(
    datasets: list[str] | None = None,
    *,
    data_dir: str | os.PathLike | None = None,
    baseline: str = "baseline",
    episodes: str | None = None,
) -> Report:
    """Tally every (named) dataset's episodes by condition and compare each condition with `baseline`."""
    paths, skipped = _resolve_datasets(datasets, data_dir)
    default_window, windows = parse_episode_filter(episodes)
    names = [p.name for p in paths]
    unknown = sorted(set(windows) - set(names))
    if unknown:
        raise QGFError(f"--episodes names dataset(s) {', '.join(unknown)} that are not being read; read datasets: {', '.join(names)}.")

    tallies: dict[str, ConditionTally] = {}
    excluded = 0
    for path in paths:
        session = read_session(path)
        labels = read_labels(path)
        tally = tallies.setdefault(session.condition, ConditionTally(session.condition))
        tally.datasets.append(path.name)
        durations = {e.episode_index: e.duration_s for e in session.episodes}
        seeds = {e.episode_index: e.seed for e in session.episodes}
        window = windows.get(path.name, default_window)
        for index in sorted(set(durations) | set(labels)):
            if window is not None and index not in window:
                excluded += 1
                continue
            label = labels.get(index)
            if label is None:
                tally.unlabelled.append(EpisodeRef(path.name, index))
                continue
            tally.episodes += 1
            tally.successes += label.outcome == "success"
            tally.timeouts += label.outcome == "timeout"
            if durations.get(index) is not None:
                tally.durations.append(float(durations[index]))
            if seeds.get(index) is not None:
                tally.seeded.append(((int(seeds[index]), bool(session.distractor)), label.outcome))

    notes = []
    if baseline not in tallies:
        # Reported as a zero-episode row, so a misspelled --baseline is visible rather than silently ignored.
        tallies[baseline] = ConditionTally(baseline)
        notes.append(f"No dataset has condition {baseline!r}; comparisons need --baseline set to one of: {', '.join(sorted(set(tallies) - {baseline}))}.")
    for t in tallies.values():
        if t.episodes == 0:
            why = f"{len(t.unlabelled)} unlabelled" if t.unlabelled else "none in the window" if t.datasets else "no dataset"
            notes.append(f"Condition {t.condition!r} has no labelled episodes ({why}).")
    if any(t.unlabelled for t in tallies.values()):
        n = sum(len(t.unlabelled) for t in tallies.values())
        notes.append(f"{n} episode(s) have no label and are not in any rate; label them with `qgf label`.")

    ordered = [tallies[baseline], *(tallies[k] for k in sorted(tallies) if k != baseline)]
    ref = tallies[baseline]
    comparisons = []
    ref_outcomes, ref_dupes = _by_seed(ref)
    if ref_dupes:
        notes.append(f"{ref_dupes} seed(s) occur more than once in {baseline!r}; their episodes are not paired.")
    for t in ordered[1:]:
        f = fisher_comparison(t.successes, t.episodes, ref.successes, ref.episodes)
        outcomes, dupes = _by_seed(t)
        if dupes:
            notes.append(f"{dupes} seed(s) occur more than once in {t.condition!r}; their episodes are not paired.")
        shared = sorted(set(outcomes) & set(ref_outcomes))
        better = sum(outcomes[k] == "success" and ref_outcomes[k] != "success" for k in shared)
        worse = sum(outcomes[k] != "success" and ref_outcomes[k] == "success" for k in shared)
        m = mcnemar_comparison(better, worse, len(shared))
        both = sum(outcomes[k] == "success" and ref_outcomes[k] == "success" for k in shared)
        ci_low, ci_high = paired_difference_interval(both, better, worse, len(shared) - both - better - worse)
        comparisons.append(Comparison(
            t.condition, baseline, f.difference, f.odds_ratio, f.p_two_sided, f.p_one_sided,
            pairs=m.pairs, pairs_better=m.better, pairs_worse=m.worse,
            mcnemar_p_two_sided=m.p_two_sided, mcnemar_p_one_sided=m.p_one_sided,
            pairs_timeouts=sum(outcomes[k] == "timeout" for k in shared),
            pairs_baseline_timeouts=sum(ref_outcomes[k] == "timeout" for k in shared),
            # "Diff." compares whole conditions; when a condition covers only part of the baseline's
            # seeds (a half run, a screen), this is the like-for-like difference.
            paired_difference=(better - worse) / len(shared) if shared else math.nan,
            paired_ci_low=ci_low, paired_ci_high=ci_high,
        ))
    return Report(
        baseline=baseline,
        conditions=ordered,
        comparisons=comparisons,
        datasets=names,
        episode_filter=episodes,
        excluded_by_filter=excluded,
        skipped=skipped,
        notes=notes,
    )


__all__ = ["ConditionTally", "Comparison", "EpisodeRef", "Report", "collect_report", "parse_episode_filter"]
