"""`qgf extract`: frozen SmolVLA visual tokens for every frame of the chunk store (resumable)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from qgf_cli.options import DataDirOpt, DeviceOpt, RecordedPolicyOpt


def command(
    store: Annotated[Optional[Path], typer.Argument(help="Chunk store from `qgf align` (default: data/chunks.h5).", show_default=False)] = None,
    policy: RecordedPolicyOpt = None,
    batch_size: Annotated[int, typer.Option("--batch-size", help="Frames encoded per forward pass.")] = 32,
    device: DeviceOpt = "auto",
    data_dir: DataDirOpt = None,
) -> None:
    """Compute the visual tokens z (float16) of every stored frame with the policy that aligned the store, exactly as guided sampling computes them.

    Resumable: finished batches are kept when interrupted and a second run computes only what is missing. The policy defaults to the one recorded in the store; another policy is refused.

    Example: [bold]qgf extract data/chunks.h5 --batch-size 64 --device cuda[/bold]
    """
    from rich.console import Console

    from qgf_core import paths
    from qgf_core.chunks.extract import extract

    console = Console(stderr=True)
    path = store or paths.chunks_path(data_dir)
    summary = extract(path, policy, batch_size=batch_size, device=device, console=console)
    n, d = summary.token_shape
    if summary.computed == 0:
        console.print(f"{path}: all {summary.frames:,} frames already have tokens ({n} x {d}); nothing to do.")
        return
    console.print(
        f"{path}: computed tokens ({n} x {d}, float16) for {summary.computed:,} frames in {summary.seconds:.1f} s "
        f"({summary.frames_per_s:,.1f} frames/s); {summary.already_done + summary.computed:,}/{summary.frames:,} done."
    )
