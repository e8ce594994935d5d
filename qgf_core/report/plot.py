"""The report's figure: success rate per condition with its Wilson interval, timeouts beside it.

Every bar carries its own label ("19/40 (47.5%)", "13 timeouts"), so the figure reads without a
legend. Written to a temporary file beside the target and renamed into place.
"""

from __future__ import annotations

import math
import os
import tempfile
from pathlib import Path

from qgf_core.errors import QGFError
from qgf_core.report.tally import Report


def plot_report(report: Report, path: str | os.PathLike) -> Path:
    """Save the success-rate figure as PNG at `path` and return it."""
    path = Path(path)
    if path.suffix.lower() != ".png":
        raise QGFError(f"--plot {path}: the figure is written as PNG; give a file name ending in .png.")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    conditions = report.conditions
    x = list(range(len(conditions)))
    width = 0.38
    fig, ax = plt.subplots(figsize=(max(4.0, 1.9 * len(conditions) + 1.5), 4.2), dpi=120)
    for i, t in enumerate(conditions):
        rate = 0.0 if math.isnan(t.rate) else t.rate
        lo, hi = t.interval
        ax.bar(i - width / 2, 100 * rate, width, color="#2f7ed8" if t.condition != report.baseline else "#7f8c8d")
        if not math.isnan(lo):
            ax.errorbar(i - width / 2, 100 * rate, yerr=[[100 * (rate - lo)], [100 * (hi - rate)]], color="black", capsize=4, lw=1.2)
        label = f"{t.successes}/{t.episodes}\n({100 * rate:.1f}%)" if t.episodes else "no labelled\nepisodes"
        if t.unlabelled:
            label += f"\n+{len(t.unlabelled)} unlabelled"
        ax.text(i - width / 2, 100 * (hi if not math.isnan(hi) else rate) + 2, label, ha="center", va="bottom", fontsize=8)
        timeout_rate = t.timeouts / t.episodes if t.episodes else 0.0
        ax.bar(i + width / 2, 100 * timeout_rate, width, color="#e4a11b", hatch="//", edgecolor="#8a5d00")
        ax.text(i + width / 2, 100 * timeout_rate + 2, f"{t.timeouts}\ntimeout{'s' if t.timeouts != 1 else ''}", ha="center", va="bottom", fontsize=8, color="#8a5d00")
    ax.set_xticks(x, [t.condition + ("\n(ref)" if t.condition == report.baseline else "") for t in conditions])
    ax.set_ylim(0, 118)
    ax.set_ylabel("% of labelled episodes")
    ax.set_title("Success rate (95% Wilson interval, left) and timeouts (right, hatched)", fontsize=9)
    ax.spines[["top", "right"]].set_visible(False)
    fig.tight_layout()

    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=".png", dir=path.parent)
    os.close(fd)
    try:
        fig.savefig(tmp, format="png")
        from qgf_core.files import publish

        publish(tmp, path)
    finally:
        plt.close(fig)
        if os.path.exists(tmp):
            os.unlink(tmp)
    return path
