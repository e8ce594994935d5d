"""One report, five renderings (table, markdown, csv, json, latex) built from the same rows.

Every format goes through `report_rows`, so the numbers in the terminal table, the JSON and the
LaTeX agree by construction; the tests check that too.
"""

from __future__ import annotations

import csv
import io
import json
import math

from qgf_core.errors import QGFError
from qgf_core.report.tally import EpisodeRef, Report

FORMATS = ("table", "markdown", "csv", "json", "latex")

COLUMNS = [  # (row key, header); the notes under each table spell out what the short headers mean
    ("condition", "Condition"),
    ("success", "Success (rate)"),
    ("ci", "95% CI (Wilson)"),
    ("timeouts", "Timeouts"),
    ("failures", "Failures"),
    ("duration", "Dur. (s)"),
    ("unlabelled", "Unlabelled"),
    ("difference", "Diff."),
    ("p_one", "p one-sided"),
    ("p_two", "p two-sided"),
    ("pairs", "Pairs +/- (diff.)"),
    ("mc_one", "McNemar 1-sided"),
    ("mc_two", "McNemar 2-sided"),
]


def _num(x: float) -> float | None:
    """JSON has no NaN or inf: undefined numbers (no episodes) and an infinite odds ratio become null."""
    return None if x is None or (isinstance(x, float) and not math.isfinite(x)) else x


def _pct(x: float) -> str:
    return "n/a" if math.isnan(x) else f"{100 * x:.1f}%"


def _p(x: float) -> str:
    return "n/a" if math.isnan(x) else f"{x:.3g}"


def compact_episodes(refs: list[EpisodeRef]) -> str:
    """[a#3, a#4, a#5, b#9] -> "a: 3-5; b: 9" (the unlabelled episodes, named compactly)."""
    by_ds: dict[str, list[int]] = {}
    for r in refs:
        by_ds.setdefault(r.dataset, []).append(r.episode_index)
    parts = []
    for ds, idx in by_ds.items():
        idx = sorted(idx)
        runs, start = [], idx[0]
        for a, b in zip(idx, idx[1:] + [None]):
            if b != a + 1:
                runs.append(str(start) if start == a else f"{start}-{a}")
                start = b
        parts.append(f"{ds}: {','.join(runs)}")
    return "; ".join(parts)


def report_rows(report: Report) -> list[dict]:
    """One dict per condition with the raw numbers and their printed form (key `text`)."""
    comparisons = {c.condition: c for c in report.comparisons}
    rows = []
    for t in report.conditions:
        lo, hi = t.interval
        comp = comparisons.get(t.condition)
        diff = comp.difference if comp else math.nan
        p_one = comp.p_one_sided if comp else math.nan
        p_two = comp.p_two_sided if comp else math.nan
        is_baseline = t.condition == report.baseline
        raw = {
            "condition": t.condition,
            "datasets": t.datasets,
            "episodes": t.episodes,
            "successes": t.successes,
            "failures": t.failures,
            "timeouts": t.timeouts,
            "success_rate": _num(t.rate),
            "ci_low": _num(lo),
            "ci_high": _num(hi),
            "mean_duration_s": _num(t.mean_duration_s),
            "episodes_with_duration": len(t.durations),
            "unlabelled": len(t.unlabelled),
            "unlabelled_episodes": [str(r) for r in t.unlabelled],
            "is_baseline": is_baseline,
            "difference": _num(diff),
            "odds_ratio": _num(comp.odds_ratio) if comp else None,
            "p_one_sided": _num(p_one),
            "p_two_sided": _num(p_two),
            "paired_episodes": comp.pairs if comp else None,
            "paired_better": comp.pairs_better if comp else None,
            "paired_worse": comp.pairs_worse if comp else None,
            "paired_difference": _num(comp.paired_difference) if comp else None,
            "paired_ci_low": _num(comp.paired_ci_low) if comp else None,
            "paired_ci_high": _num(comp.paired_ci_high) if comp else None,
            "paired_timeouts": comp.pairs_timeouts if comp else None,
            "paired_baseline_timeouts": comp.pairs_baseline_timeouts if comp else None,
            "mcnemar_p_one_sided": _num(comp.mcnemar_p_one_sided) if comp else None,
            "mcnemar_p_two_sided": _num(comp.mcnemar_p_two_sided) if comp else None,
        }
        text = {
            "condition": t.condition + (" (ref)" if is_baseline else ""),
            "success": f"{t.successes}/{t.episodes} ({_pct(t.rate)})",
            "ci": "n/a" if math.isnan(lo) else f"[{_pct(lo)}, {_pct(hi)}]",
            "timeouts": f"{t.timeouts}/{t.episodes}",
            "failures": f"{t.failures}/{t.episodes}",
            "duration": "n/a" if math.isnan(t.mean_duration_s) else f"{t.mean_duration_s:.1f}",
            "unlabelled": str(len(t.unlabelled)),
            "difference": "" if is_baseline else ("n/a" if math.isnan(diff) else f"{100 * diff:+.1f} pp"),
            "p_one": "" if is_baseline else _p(p_one),
            "p_two": "" if is_baseline else _p(p_two),
            "pairs": "" if is_baseline or comp is None else f"{comp.pairs} (+{comp.pairs_better}/-{comp.pairs_worse})"
            + ("" if math.isnan(comp.paired_difference) else f" {100 * comp.paired_difference:+.1f} pp"),
            "mc_one": "" if is_baseline or comp is None else _p(comp.mcnemar_p_one_sided),
            "mc_two": "" if is_baseline or comp is None else _p(comp.mcnemar_p_two_sided),
        }
        rows.append({**raw, "text": text})
    return rows


def report_notes(report: Report) -> list[str]:
    """The lines under every table: the test's direction, the window, unlabelled and skipped data."""
    notes = [
        f"Fisher's exact test against {report.baseline!r}: two-sided, and one-sided with H1: {report.one_sided_alternative}. "
        "Success (rate) = successes/labelled episodes; timeouts are a subset of failures; Dur. = mean episode duration over labelled episodes.",
        f"McNemar's exact test on episodes paired by seed with {report.baseline!r} (binomial test on the discordant pairs): "
        f"Pairs +/- (diff.) = paired seeds (+ where only the condition succeeded, - where only the baseline did) and the success-rate difference on those seeds, (+ minus -) / pairs; one-sided H1: {report.paired_alternative}. "
        "Diff. compares each condition's rate over all its episodes with the baseline's over all of its own, paired or not.",
    ]
    for c in report.comparisons:
        if c.pairs:
            notes.append(f"Timeouts on the {c.pairs} paired seeds: {c.condition!r} {c.pairs_timeouts}, {report.baseline!r} {c.pairs_baseline_timeouts}.")
    if report.episode_filter:
        notes.append(f"Episodes restricted to {report.episode_filter} (each dataset's own indices); {report.excluded_by_filter} outside it not counted.")
    for t in report.conditions:
        if t.unlabelled:
            notes.append(f"Unlabelled in {t.condition!r} ({len(t.unlabelled)}): {compact_episodes(t.unlabelled)}.")
    notes += report.notes
    notes += [f"Skipped {s}." for s in report.skipped]
    return notes


def to_json(report: Report) -> str:
    rows = report_rows(report)
    payload = {
        "format": "qgf-report",
        "version": 1,
        "baseline": report.baseline,
        "one_sided_alternative": report.one_sided_alternative,
        "paired_test": "mcnemar-exact",
        "paired_alternative": report.paired_alternative,
        "confidence": 0.95,
        "interval_method": "wilson",
        "episode_filter": report.episode_filter,
        "excluded_by_filter": report.excluded_by_filter,
        "datasets": report.datasets,
        "conditions": [{k: v for k, v in r.items() if k != "text"} for r in rows],
        "unlabelled_episodes": [str(r) for r in report.unlabelled],
        "skipped": report.skipped,
        "notes": report_notes(report),
    }
    return json.dumps(payload, indent=2, allow_nan=False)


def to_csv(report: Report) -> str:
    rows = report_rows(report)
    fields = ["condition", "episodes", "successes", "success_rate", "ci_low", "ci_high", "timeouts", "failures",
              "mean_duration_s", "unlabelled", "difference", "p_one_sided", "p_two_sided", "paired_episodes", "paired_better",
              "paired_worse", "paired_difference", "paired_ci_low", "paired_ci_high", "paired_timeouts", "paired_baseline_timeouts", "mcnemar_p_one_sided", "mcnemar_p_two_sided",
              "datasets", "unlabelled_episodes"]
    out = io.StringIO()
    writer = csv.DictWriter(out, fieldnames=fields, lineterminator="\n")
    writer.writeheader()
    for r in rows:
        writer.writerow({k: (" ".join(r[k]) if isinstance(r[k], list) else "" if r[k] is None else r[k]) for k in fields})
    return out.getvalue()


def to_markdown(report: Report) -> str:
    rows = report_rows(report)
    lines = ["| " + " | ".join(h for _, h in COLUMNS) + " |", "|" + "|".join("---" for _ in COLUMNS) + "|"]
    lines += ["| " + " | ".join(r["text"][k] for k, _ in COLUMNS) + " |" for r in rows]
    lines.append("")
    lines += [f"- {n}" for n in report_notes(report)]
    return "\n".join(lines) + "\n"


_TEX_ESCAPES = {"\\": r"\textbackslash{}", "&": r"\&", "%": r"\%", "#": r"\#", "_": r"\_", "$": r"\$", "{": r"\{", "}": r"\}"}


def _tex(s: str) -> str:
    """Escape LaTeX specials in one pass (so the braces of \\textbackslash{} are not escaped again)."""
    return "".join(_TEX_ESCAPES.get(ch, ch) for ch in s)


def to_latex(report: Report) -> str:
    rows = report_rows(report)
    lines = [
        r"\begin{table}[t]",
        r"\caption{Successes/episodes (success rate) per condition, 95\% Wilson intervals; Fisher's exact test against "
        + _tex(report.baseline) + r" (one-sided: " + _tex(report.one_sided_alternative) + r"); McNemar's exact test on episodes "
        r"paired by seed (one-sided: " + _tex(report.paired_alternative) + r"). Timeouts are a subset of failures.}",
        r"\centering",
        r"\begin{tabular}{l" + "c" * (len(COLUMNS) - 1) + "}",
        r"\toprule",
        " & ".join(_tex(h) for _, h in COLUMNS) + r" \\",
        r"\midrule",
    ]
    lines += [" & ".join(_tex(r["text"][k]) for k, _ in COLUMNS) + r" \\" for r in rows]
    lines += [r"\bottomrule", r"\end{tabular}", r"\end{table}"]
    lines += [f"% {n}" for n in report_notes(report)]
    return "\n".join(lines) + "\n"


# The compact terminal table (`qgf report` without --wide): what to quote, in 80 columns. Every other
# figure is in --wide, markdown, csv, json and latex.
COMPACT_COLUMNS = [
    ("condition", "Condition"),
    ("success", "Success"),
    ("ci", "95% CI"),
    ("timeouts", "Timeouts"),
    ("paired", "Paired"),
    ("mc_one", "McNemar p"),
]


def compact_cells(row: dict) -> dict[str, str]:
    """The compact table's cells of one `report_rows` row: blank where a figure does not apply."""
    pct = lambda x: "n/a" if x is None else f"{100 * x:.1f}"  # noqa: E731
    paired = row["paired_episodes"]
    blank = row["is_baseline"] or not paired
    return {
        "condition": row["text"]["condition"],
        "success": f"{row['successes']}/{row['episodes']} " + ("n/a" if row["success_rate"] is None else f"{pct(row['success_rate'])}%"),
        "ci": "n/a" if row["ci_low"] is None else f"{pct(row['ci_low'])}-{pct(row['ci_high'])}",
        "timeouts": str(row["timeouts"]),
        "paired": "" if blank or row["paired_difference"] is None else f"{100 * row['paired_difference']:+.1f} pp",
        "mc_one": "" if blank or row["mcnemar_p_one_sided"] is None else f"{row['mcnemar_p_one_sided']:.2g}",
    }


def compact_notes(report: Report) -> list[str]:
    """The compact table's legend, the pairs behind each paired difference, then the notes that are not a legend."""
    base = report.baseline
    notes = [
        f"Success: successes/labelled episodes (timeouts are failures); 95% CI: Wilson, in %. Paired: success-rate "
        f"difference on the seeds shared with {base!r} (same scene and noise); McNemar p: exact, one-sided. --wide: "
        "every column (Fisher's tests, failures, durations, two-sided p)."
    ]
    for c in report.comparisons:
        if c.pairs:
            interval = "" if math.isnan(c.paired_ci_low) else (
                f", paired difference {100 * c.paired_difference:+.1f} pp (95% CI {100 * c.paired_ci_low:+.1f} to {100 * c.paired_ci_high:+.1f})")
            notes.append(f"{c.condition!r} on {c.pairs} seeds paired with {base!r}: +{c.pairs_better}/-{c.pairs_worse} "
                         f"(only it / only {base!r} succeeded){interval}, timeouts {c.pairs_timeouts} vs {c.pairs_baseline_timeouts}.")
    return notes + [n for n in report_notes(report)[2:] if not n.startswith("Timeouts on the ")]


def table_renderables(report: Report, wide: bool = True) -> list:
    """Rich renderables for the terminal: the table, then the notes (`wide=False`: the compact table for 80 columns)."""
    from rich import box
    from rich.table import Table
    from rich.text import Text

    rows = report_rows(report)
    if wide:
        table = Table(title="Evaluation episodes by condition", title_justify="left")
        columns, cells, notes = COLUMNS, [r["text"] for r in rows], report_notes(report)
    else:
        table = Table(title="Evaluation episodes by condition", title_justify="left", box=box.SIMPLE_HEAD, show_edge=False, padding=(0, 1, 0, 0))
        columns, cells, notes = COMPACT_COLUMNS, [compact_cells(r) for r in rows], compact_notes(report)
    widest = max((len(c["condition"]) for c in cells), default=9)
    for key, header in columns:
        # The condition never shrinks (rich squeezed it to nothing on narrow consoles); the figures wrap instead.
        table.add_column(header, justify="left" if key == "condition" else "right", no_wrap=key == "condition" or not wide,
                         min_width=min(widest, 32) if key == "condition" else None, overflow="fold")
    for r, c in zip(rows, cells):
        table.add_row(*(c[k] for k, _ in columns), style="bold" if r["is_baseline"] else None)
    return [table, *([] if wide else [Text("")]), *(Text(n, style="yellow" if n.startswith(("Unlabelled", "No ", "Condition")) else "dim") for n in notes)]


def to_table(report: Report, width: int = 200, wide: bool = True) -> str:
    from rich.console import Console

    console = Console(file=io.StringIO(), width=width, color_system=None, highlight=False)
    for r in table_renderables(report, wide=wide):
        console.print(r)
    return console.file.getvalue()


def render(report: Report, fmt: str) -> str:
    renderers = {"table": to_table, "markdown": to_markdown, "csv": to_csv, "json": to_json, "latex": to_latex}
    if fmt not in renderers:
        raise QGFError(f"Unknown report format {fmt!r}; use one of: {', '.join(FORMATS)}.")
    return renderers[fmt](report)
