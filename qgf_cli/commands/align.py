"""`qgf align`: labelled recordings -> the HDF5 chunk store (data/chunks.h5), then the paper's Table I for it."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from qgf_cli.options import DataDirOpt, RecordedPolicyOpt, SeedOpt


def command(
    datasets: Annotated[
        Optional[list[Path]],
        typer.Argument(help="Dataset directories, or folders of them (default: data/raw).", show_default=False),
    ] = None,
    out: Annotated[Optional[Path], typer.Option("--out", help="Chunk store to write (default: data/chunks.h5).", show_default=False)] = None,
    val_episodes: Annotated[
        Optional[int],
        typer.Option("--val-episodes", help="Episodes held out for validation (default: 10% of them, at least 1).", show_default=False),
    ] = None,
    seed: SeedOpt = 0,
    policy: RecordedPolicyOpt = None,
    skip_unlabelled: Annotated[bool, typer.Option("--skip-unlabelled", help="Leave unlabelled episodes out instead of refusing.")] = False,
    replan_every: Annotated[
        Optional[int],
        typer.Option("--replan-every", help="For datasets without stored chunks (plain lerobot-record): a chunk every K frames (default: the session's, else 50).", show_default=False),
    ] = None,
    data_dir: DataDirOpt = None,
) -> None:
    """Align every labelled episode into one chunk store: frames once, normalized 50-step chunks, reward and terminal flag, next observation, episode-level split.

    States and chunks are normalized with the statistics of the policy that recorded the data (named in qgf_session.json, or --policy), never with the rollouts' own. An existing store is replaced only once the new one is complete; the visual tokens `qgf extract` added to it are kept for every frame that is unchanged (same dataset, episode, frame, policy and state).

    Example: [bold]qgf align data/raw --out data/chunks.h5 --val-episodes 10 --seed 0[/bold]
    Example: [bold]qgf align data/raw/lerobot_run --policy path/to/smolvla --replan-every 25[/bold]
    """
    import logging

    from rich.console import Console

    from qgf_core import paths
    from qgf_core.chunks.align import align

    logging.getLogger("lerobot.utils.import_utils").setLevel(logging.ERROR)  # torchcodec fallback noise; we decode with PyAV
    console = Console(stderr=True)
    out = out or paths.chunks_path(data_dir)
    from qgf_core.files import check_replaceable

    check_replaceable(out)  # a device, directory or link there: refused before any dataset is read
    replaced = out.exists()
    summary = align(
        list(datasets or [paths.raw_dir(data_dir)]), out, policy=policy, val_episodes=val_episodes, seed=seed,
        skip_unlabelled=skip_unlabelled, replan_every=replan_every, console=console,
    )
    print_table(summary.table, title=f"Chunk store {out}")
    if summary.skipped_unlabelled:
        console.print(f"[yellow]Skipped {len(summary.skipped_unlabelled)} unlabelled episode(s):[/yellow] {', '.join(summary.skipped_unlabelled)}")
    if summary.forced_terminal:
        console.print(f"{summary.forced_terminal} chunk(s) are terminal because their episode produced no later chunk.")
    if summary.removed_temps:
        console.print(f"Removed {len(summary.removed_temps)} temporary file(s) left by an interrupted align: {', '.join(p.name for p in summary.removed_temps)}")
    verb = "Replaced" if replaced else "Wrote"
    console.print(f"{verb} {out}: {summary.frames:,} frames, {summary.frames_per_s:,.0f} frames/s ({summary.seconds:.1f} s with loading).")
    if summary.tokens_note:
        console.print(f"[yellow]The replaced store's visual tokens were dropped:[/yellow] {summary.tokens_note}.")
    elif summary.tokens_before:
        console.print(
            f"Kept the visual tokens of {summary.tokens_kept:,} unchanged frames (same dataset, episode, frame, policy and state) "
            f"of the {summary.tokens_before:,} the replaced store had."
        )
    todo = summary.frames - summary.tokens_kept
    if todo == 0:
        console.print("Every frame has its visual tokens; next: qgf train.")
    else:
        console.print(f"Next: qgf extract {out}" + (f" ({todo:,} frames still need tokens)" if summary.tokens_kept else ""))


def print_table(table, title: str) -> None:
    """The paper's Table I as a rich table on stdout."""
    from rich.console import Console
    from rich.table import Table

    t = Table(title=title, show_header=True, header_style="bold")
    t.add_column("Item")
    t.add_column("Value", justify="right")
    for item, value in table.table_rows():
        t.add_row(item, value)
    Console().print(t)
