"""`qgf critics`: the critics under data/critics side by side, newest first, with their quality figures."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from qgf_cli.options import DataDirOpt

FORMATS = ("table", "markdown", "json")


def command(
    directory: Annotated[
        Optional[Path],
        typer.Argument(help="Folder holding critic directories (default: data/critics).", show_default=False),
    ] = None,
    fmt: Annotated[str, typer.Option("--format", help="Output: table, markdown or json.")] = "table",
    on: Annotated[
        Optional[Path],
        typer.Option("--on", help="Measure every critic's figures afresh on this chunk store's validation episodes "
                     "(the same held-out episodes for all; nothing is written).", show_default=False),
    ] = None,
    wide: Annotated[bool, typer.Option("--wide", help="Every column (every quality figure, the policy, epoch and TD loss) instead of the compact table that fits 80 columns.")] = False,
    data_dir: DataDirOpt = None,
) -> None:
    """List the critics side by side with their quality figures, newest first.

    Created, policy, selected epoch/step, validation TD loss, and every figure
    `qgf train` measured on the validation episodes (AUROC, calibration, action spread, ...); "–" where a critic
    has none. Unfinished ones (no weights, no config.json, or a run still training) are marked.

    Pick one by path for record and serve: [bold]qgf record --critic data/critics/<name>[/bold].

    Example: [bold]qgf critics[/bold]
    Example: [bold]qgf critics --wide[/bold]   (every quality figure; wider than 80)
    Example: [bold]qgf critics --format markdown > critics.md[/bold]
    Example: [bold]qgf critics --on data/heldout.h5[/bold]   (a store from `qgf align NEW_SESSIONS --val-episodes N-1` + `qgf extract`)
    """
    from rich.console import Console
    from rich.text import Text

    from qgf_core.critic_training.listing import list_critics, score_on, table_renderable, to_json, to_markdown
    from qgf_core.errors import QGFError
    from qgf_core.paths import critics_dir

    if fmt not in FORMATS:
        raise QGFError(f"Unknown --format {fmt!r}; use one of: {', '.join(FORMATS)}.")
    base = directory if directory is not None else critics_dir(data_dir)
    if directory is not None and not Path(directory).is_dir():
        raise QGFError(f"{directory} is not a directory; pass the folder that holds critic directories (default: data/critics).")
    entries = list_critics(directory=base)
    if on is not None and entries:
        err = Console(stderr=True)
        entries = score_on(entries, on, say=lambda line: err.print(line, style="dim"))
    if fmt == "json":
        typer.echo(to_json(entries), nl=False)
        return
    if not entries:
        Console(stderr=True).print(f"[yellow]No critics under {base}/; train one with `qgf train`.[/yellow]")
        return
    if fmt == "markdown":
        typer.echo(to_markdown(entries), nl=False)
        return
    from qgf_cli.tables import print_fitted

    ready = sum(e.finished for e in entries)
    where = f", scored on the validation episodes of {on}" if on is not None else ""
    title = f"Critics in {base} (newest first; {ready} ready, {len(entries) - ready} unfinished{where})"
    table = table_renderable(entries, title) if wide else compact_table(entries, title)
    hint = f"Use one with --critic {base}/<name> (record, serve, probe); --critic latest picks the newest ready one."
    notes = [] if wide else [Text(f"{e.name}: {e.status}.", style="dim") for e in entries if not e.finished]
    print_fitted([table, *notes, Text(hint if wide else f"{hint} --wide: every figure.", style="dim")], wide=wide)


# The compact table's figures: (quality key, header); the legend under the table says what they are.
COMPACT_FIGURES = [("auroc", "AUROC"), ("q_terminal_failure", "Q fail"), ("q_reward", "Q reward"),
                   ("same_obs_rank_accuracy", "Rank acc.")]


def compact_table(entries, title: str):
    """critic, created, (policy when they differ), (K when any is an ensemble), step and four quality figures."""
    from rich import box
    from rich.table import Table

    from qgf_core.critic_training.listing import MISSING, format_number

    policies = {e.policy for e in entries if e.policy}
    if len(policies) == 1:
        title = f"{title}; policy {next(iter(policies))}"
    show_policy, show_k = len(policies) > 1, any((e.members or 1) > 1 for e in entries)
    table = Table(title=title, title_justify="left", box=box.SIMPLE_HEAD, show_edge=False, padding=(0, 1, 0, 0),
                  caption="AUROC: Q for eventual success at matched phase; Q fail / Q reward: mean Q on terminal-failure "
                  "/ reward chunks; Rank acc.: same-observation pair accuracy (validation episodes).", caption_justify="left")
    table.add_column("Critic", overflow="fold", ratio=None)
    table.add_column("Created", no_wrap=True)
    if show_policy:
        table.add_column("Policy", overflow="fold")
    if show_k:
        table.add_column("K", justify="right", no_wrap=True)
    table.add_column("Step", justify="right", no_wrap=True)
    for _, header in COMPACT_FIGURES:
        table.add_column(header, justify="right", no_wrap=True)
    for e in entries:
        created = e.created_at.replace("T", " ")[:16] if e.created_at else MISSING
        step = e.selected_step if e.selected_step is not None else e.selected_epoch
        cells = [e.name if e.finished else f"{e.name} ({e.status.split(':')[0]})", created]  # the reason: under the table
        cells += [e.policy or MISSING] if show_policy else []
        cells += [format_number(e.members)] if show_k else []
        cells += [format_number(step), *(_short(e.quality.get(k)) for k, _ in COMPACT_FIGURES)]
        table.add_row(*cells, style=None if e.finished else "dim")
    return table


def _short(value) -> str:
    from qgf_core.critic_training.listing import format_number

    return format_number(value) if not isinstance(value, float) else f"{value:.3f}"
