"""Print rich tables at the terminal's width: compact tables fit it; `--wide` ones get the width they need.

On a terminal rich knows the width. On a pipe or a file it takes $COLUMNS or 80: right for the
compact tables (made to fit 80 columns), too narrow for the `--wide` ones, which get their natural
width there instead, so a wide table piped to a file or `less -S` is never wrapped cell by cell.
"""

from __future__ import annotations


def print_fitted(renderables: list, *, wide: bool) -> None:
    from rich.console import Console
    from rich.measure import Measurement
    from rich.table import Table

    console = Console()
    if wide and not console.is_terminal:
        needed = max((Measurement.get(console, console.options.update(width=10_000), r).maximum
                      for r in renderables if isinstance(r, Table)), default=console.width)
        console = Console(width=max(console.width, needed))
    for renderable in renderables:
        console.print(renderable)
