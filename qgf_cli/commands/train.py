"""`qgf train`: fit the IQL critic on the chunk store and deploy the best epoch to data/critics/<name>/."""

from __future__ import annotations

import os
from datetime import datetime
from pathlib import Path
from typing import Annotated, Optional

import typer

from qgf_cli.options import DataDirOpt, DeviceOpt, SeedOpt


def command(
    chunks: Annotated[
        Optional[Path],
        typer.Argument(help="Chunk store from `qgf align` + `qgf extract` (default: <data-dir>/chunks.h5).", show_default=False),
    ] = None,
    epochs: Annotated[int, typer.Option("--epochs", min=1, help="Passes over the training split; the epoch with the lowest validation TD loss is deployed.")] = 20,
    name: Annotated[
        Optional[str],
        typer.Option("--name", help="Critic name: writes <data-dir>/critics/NAME/ (default: critic-YYYYmmdd-HHMMSS).", show_default=False),
    ] = None,
    members: Annotated[int, typer.Option("--members", min=1, help="K independently seeded critics, deployed as one K-headed critic.")] = 1,
    device: DeviceOpt = "auto",
    seed: SeedOpt = 0,
    batch_size: Annotated[int, typer.Option("--batch-size", min=1, help="Chunk transitions per step (per process under accelerate).")] = 16,
    lr: Annotated[float, typer.Option("--lr", help="AdamW learning rate for the critic and the value model.")] = 3e-4,
    weight_decay: Annotated[float, typer.Option("--weight-decay", help="AdamW weight decay.")] = 0.01,
    expectile: Annotated[float, typer.Option("--expectile", min=0.0, max=1.0, help="Expectile of the value loss: weight on delta > 0 (1 - it on delta <= 0).")] = 0.7,
    discount: Annotated[float, typer.Option("--discount", min=0.0, max=1.0, help="Discount per chunk transition in y = r + discount (1 - d) V(s', z').")] = 0.99,
    polyak: Annotated[float, typer.Option("--polyak", min=0.0, max=1.0, help="Target-critic Polyak coefficient per step.")] = 0.005,
    grad_clip: Annotated[float, typer.Option("--grad-clip", min=0.0, help="Maximum gradient norm for the critic and the value model.")] = 10.0,
    dim_model: Annotated[int, typer.Option("--dim-model", min=8, help="Transformer width of the critic and the value model.")] = 256,
    layers: Annotated[int, typer.Option("--layers", min=1, help="Transformer encoder layers.")] = 3,
    heads: Annotated[int, typer.Option("--heads", min=1, help="Attention heads (must divide --dim-model).")] = 4,
    dropout: Annotated[float, typer.Option("--dropout", min=0.0, max=1.0, help="Dropout while training (always off in the deployed critic).")] = 0.1,
    num_workers: Annotated[int, typer.Option("--num-workers", min=0, help="DataLoader worker processes reading the chunk store.")] = 0,
    resume: Annotated[bool, typer.Option("--resume", help="Continue run NAME from its last finished epoch (its saved settings are kept; --epochs may be raised).")] = False,
    data_dir: DataDirOpt = None,
) -> None:
    """Train the chunk critic Q(s, z, a) with IQL and keep the epoch with the lowest validation TD loss.

    Writes <data-dir>/critics/NAME/ (model.safetensors, config.json, curves.csv, curves.png; no value
    model) and resumable state under <data-dir>/runs/NAME/. Several GPUs: `accelerate launch -m qgf_cli train ...`.

    Example: qgf train --epochs 20 --name bottle --members 3
    """
    from rich.console import Console

    from qgf_core import paths
    from qgf_core.critic.configuration_critic import CriticConfig, IQLConfig
    from qgf_core.errors import QGFError

    console = Console(stderr=True)
    if resume and name is None:
        raise QGFError("--resume needs --name NAME of the run to continue (see <data-dir>/runs/).")
    if dim_model % heads:
        raise QGFError(f"--heads {heads} does not divide --dim-model {dim_model}; pick a width that is a multiple of the heads.")
    if name is None and int(os.environ.get("WORLD_SIZE", "1")) > 1:
        # Each process would pick its own timestamp.
        raise QGFError("Under `accelerate launch` / torchrun pass --name NAME so every process writes the same run.")
    name = name or datetime.now().strftime("critic-%Y%m%d-%H%M%S")
    chunk_file = chunks if chunks is not None else paths.chunks_path(data_dir)
    critic_config = CriticConfig(dim_model=dim_model, n_layers=layers, n_heads=heads, dim_feedforward=4 * dim_model, dropout=dropout)
    iql = IQLConfig(
        expectile=expectile,
        discount=discount,
        polyak=polyak,
        lr=lr,
        weight_decay=weight_decay,
        batch_size=batch_size,
        grad_clip=grad_clip,
        epochs=epochs,
        members=members,
        seed=seed,
        num_workers=num_workers,
    )

    from qgf_core.critic.trainer import train_critic

    result = train_critic(
        chunk_file,
        paths.critics_dir(data_dir) / name,
        paths.runs_dir(data_dir) / name,
        critic_config,
        iql,
        device=device,
        resume=resume,
        console=console,
    )
    from accelerate import PartialState

    if PartialState().is_main_process:
        console.print(
            f"[green]Critic {result.critic_dir}[/green]: epoch {result.selected_epoch} selected, "
            f"validation TD loss {result.val_td_loss:.5f}, {result.examples_per_s:.0f} training examples/s."
        )
