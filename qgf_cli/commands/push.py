"""`qgf push`: publish a critic or a `qgf export --copy` folder to the hub, checked first (or to a local folder)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer


def command(
    folder: Annotated[Path, typer.Argument(help="A critic directory (from `qgf train`) or a policy folder from `qgf export --copy`.")],
    repo_id: Annotated[Optional[str], typer.Argument(help="Hub repository USER/NAME (created when missing).", show_default=False)] = None,
    to_dir: Annotated[
        Optional[Path],
        typer.Option("--to-dir", help="Write exactly what would be uploaded to this new local directory instead (offline; what `hf download` gives back).", show_default=False),
    ] = None,
    private: Annotated[bool, typer.Option("--private", help="Create the hub repository private.")] = False,
    revision: Annotated[Optional[str], typer.Option("--revision", help="Branch to push to (default: main).", show_default=False)] = None,
) -> None:
    """Publish a critic or an exported policy folder: checked (strict JSON, a model card, no path of this machine), then
    uploaded with huggingface_hub. The folder itself is never changed; a critic is made publishable in a staged copy.

    Log in first with `hf auth login` (or set HF_TOKEN).

    Example: [bold]qgf push data/critics/c1 USER/qgf-critic[/bold]
    Example: [bold]qgf push data/policies/guided-hub USER/qgf-guided --private[/bold]
    Example: [bold]qgf push data/critics/c1 --to-dir /tmp/published-critic[/bold]   (then `qgf serve --critic /tmp/published-critic`)
    """
    from rich.console import Console
    from rich.markup import escape

    from qgf_core.hub import push

    console = Console(stderr=True, highlight=False, soft_wrap=True)
    where = push(folder, repo_id, to_dir=to_dir, private=private, revision=revision, say=lambda line: console.print(escape(line)))
    console.print(f"[green]Pushed {escape(str(folder))} to {escape(where)}[/green]")
