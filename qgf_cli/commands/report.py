"""`qgf report`: tally labelled evaluation episodes by condition (rates, Wilson intervals, Fisher and McNemar tests)."""

from __future__ import annotations

from typing import Annotated, Optional

import typer

from qgf_cli.options import DataDirOpt


def command(
    datasets: Annotated[
        Optional[list[str]],
        typer.Argument(help="Dataset directories or names under data/raw/ (default: every dataset there with a qgf_session.json).", show_default=False),
    ] = None,
    baseline: Annotated[str, typer.Option("--baseline", help="Reference condition every other condition is compared with.")] = "baseline",
    fmt: Annotated[str, typer.Option("--format", help="Output: table, markdown, csv, json or latex.")] = "table",
    wide: Annotated[bool, typer.Option("--wide", help="The table with every column (Fisher's tests, failures, durations, pairs, two-sided p) instead of the compact one that fits 80 columns.")] = False,
    plot: Annotated[
        Optional[str],
        typer.Option("--plot", help="Also write a PNG: success rate per condition with its 95% interval, timeouts beside it.", show_default=False),
    ] = None,
    episodes: Annotated[
        Optional[str],
        typer.Option(
            "--episodes",
            help="Only these episode indices, each dataset's own (0-based): 118-157, 0-9,12, or per dataset NAME:77-116;NAME2:0-39.",
            show_default=False,
        ),
    ] = None,
    data_dir: DataDirOpt = None,
) -> None:
    """Tally evaluation episodes by condition: success rates, Wilson intervals, Fisher and McNemar tests.

    Successes/episodes, 95% Wilson interval, timeouts and mean duration per condition, Fisher's exact test against the
    baseline, and McNemar's exact test on episodes paired with the baseline's by seed (same scene and sampler noise),
    with the success-rate difference on those paired seeds (the one to quote when a condition ran on part of the seeds).

    Unlabelled episodes are counted and named, never dropped; a condition with no episodes still gets a row.

    Example: [bold]qgf report --episodes 118-157 --plot report.png[/bold]
    Example: [bold]qgf report --wide[/bold]   (every column; wider than 80)
    Example: [bold]qgf report data/raw/base data/raw/qgf --baseline baseline --format latex > table.tex[/bold]
    Example: [bold]qgf report --baseline best-of-64-rerank[/bold]   (every condition against re-ranking instead of the frozen policy)
    """
    from qgf_core.errors import QGFError
    from qgf_core.report import FORMATS, collect_report, render

    if fmt not in FORMATS:
        raise QGFError(f"Unknown --format {fmt!r}; use one of: {', '.join(FORMATS)}.")
    report = collect_report(datasets or None, data_dir=data_dir, baseline=baseline, episodes=episodes)
    if fmt == "table":
        from qgf_cli.tables import print_fitted
        from qgf_core.report.format import table_renderables

        print_fitted(table_renderables(report, wide=wide), wide=wide)
    else:
        typer.echo(render(report, fmt), nl=False)
    if plot:
        from qgf_core.report.plot import plot_report

        written = plot_report(report, plot)
        typer.echo(f"Wrote {written}", err=True)
