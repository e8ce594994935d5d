"""Evaluation tallies: successes per condition, Wilson intervals, Fisher's exact test, McNemar's paired test, tables and a plot.

    from qgf_core.report import collect_report, render
    report = collect_report(data_dir="data", baseline="baseline", episodes="118-157")
    print(render(report, "markdown"))

Reads only `qgf_session.json` and `qgf_labels.json` beside each dataset; scipy and matplotlib are
imported inside the functions that need them.
"""

from qgf_core.report.format import FORMATS, render
from qgf_core.report.tally import Comparison, ConditionTally, EpisodeRef, Report, collect_report, parse_episode_filter

__all__ = [
    "FORMATS",
    "Comparison",
    "ConditionTally",
    "EpisodeRef",
    "Report",
    "collect_report",
    "parse_episode_filter",
    "render",
]
