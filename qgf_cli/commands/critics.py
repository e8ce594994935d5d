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
    data_dir: DataDirOpt = None,
) -> None:
    """List the critics side by side with their quality figures, newest first.

    Created, policy, selected epoch/step, validation TD loss, and every figure
    `qgf train` measured on the validation episodes (AUROC, calibration, action spread, ...); "–" where a critic
    has none. Unfinished ones (no weights, no config.json, or a run still training) are marked.

    Pick one by path for record and serve: [bold]qgf record --critic data/critics/<name>[/bold].

    Example: [bold]qgf critics[/bold]
    Example: [bold]qgf critics --format markdown > critics.md[/bold]
    Example: [bold]qgf critics --on data/heldout.h5[/bold]   (a store from `qgf align NEW_SESSIONS --val-episodes N-1` + `qgf extract`)
    """
    import sys

    from rich.console import Console

    from qgf_core.critic.listing import list_critics, score_on, table_renderable, to_json, to_markdown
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
    console = Console(width=None if sys.stdout.isatty() else 200)
    ready = sum(e.finished for e in entries)
    where = f", scored on the validation episodes of {on}" if on is not None else ""
    console.print(table_renderable(entries, f"Critics in {base} (newest first; {ready} ready, {len(entries) - ready} unfinished{where})"))
    console.print(f"Use one with --critic {base}/<name> (record, serve, probe); --critic latest picks the newest ready one.", style="dim")
