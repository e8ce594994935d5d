"""`qgf pair`: a picture of one paired episode, the frozen policy failing and guidance succeeding on the same scene."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from qgf_cli.options import DataDirOpt


def command(
    baseline: Annotated[Path, typer.Argument(help="The frozen policy's session (a dataset directory from `qgf record`).")],
    guided: Annotated[Path, typer.Argument(help="A guided session on the same seeds (`qgf record --critic ... --seed` as the baseline).")],
    out: Annotated[Path, typer.Option("--out", help="The PNG to write.")] = Path("pair.png"),
    seed: Annotated[Optional[int], typer.Option("--seed", help="The paired seed to show (default: the first where the frozen policy failed and the guided one succeeded).", show_default=False)] = None,
    data_dir: DataDirOpt = None,
) -> None:
    """Picture one paired episode: both cameras over time for the frozen and the guided policy on the same scene and
    sampler noise, and the critic's Q of every chunk each executed.

    The seed's two episodes are recorded again with every frame (under <data-dir>/pairs/), which takes seconds;
    the outcomes are the sessions' own because scene and noise come from the seed.

    Example: [bold]qgf pair data/raw/eval-baseline data/raw/eval-qgf --out pair.png[/bold]
    """
    from rich.console import Console

    from qgf_core.errors import QGFError
    from qgf_core.paths import data_dir as data_root
    from qgf_core.report.pair import find_pairs, pair_picture, replay_pair

    console = Console(stderr=True)
    pairs = find_pairs(baseline, guided)
    if seed is None:
        if not pairs:
            raise QGFError(f"No seed where {baseline.name} failed and {guided.name} succeeded; record more paired episodes or pass --seed.")
        seed = pairs[0]
    console.print(f"{len(pairs)} paired seed(s) where guidance turned a failure into a success; showing seed {seed}.")
    frozen_root, guided_root = replay_pair(baseline, guided, seed, data_root(data_dir) / "pairs", console=console)
    picture = pair_picture(frozen_root, guided_root, out, title=f"seed {seed}: {baseline.name} vs {guided.name}")
    console.print(f"[green]Wrote {picture}[/green]")
