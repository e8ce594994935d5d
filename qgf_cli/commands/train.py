"""`qgf train`: fit the chunk critic on the chunk store and deploy the best checkpoint to data/critics/<name>/."""

from __future__ import annotations

import os
from datetime import datetime
from pathlib import Path
from typing import Annotated, Optional

import typer

from qgf_cli.options import DataDirOpt, DeviceOpt

# Every tunable defaults to None = "the preset's value": the defaults live in the configuration
# dataclasses (qgf_core/critic/configuration_critic.py), never here.
_FROM_PRESET = "(default: the preset's)"


def command(
    chunks: Annotated[
        Optional[Path],
        typer.Argument(help="Chunk store from `qgf align` + `qgf extract` (default: <data-dir>/chunks.h5).", show_default=False),
    ] = None,
    preset: Annotated[str, typer.Option("--preset", help="Named configuration: sim (default; chosen by measurement on the simulator) or paper (the paper's exactly).")] = "sim",
    name: Annotated[
        Optional[str],
        typer.Option("--name", help="Critic name: writes <data-dir>/critics/NAME/ (default: critic-YYYYmmdd-HHMMSS).", show_default=False),
    ] = None,
    steps: Annotated[Optional[int], typer.Option("--steps", min=1, help=f"Training budget in optimizer steps per member (overrides --epochs) {_FROM_PRESET}.", show_default=False)] = None,
    epochs: Annotated[Optional[int], typer.Option("--epochs", min=1, help=f"Passes over the training split, when no step budget is set {_FROM_PRESET}.", show_default=False)] = None,
    eval_every: Annotated[Optional[int], typer.Option("--eval-every", min=1, help="With --steps: validate (and maybe keep) every N steps (default: steps / 20).", show_default=False)] = None,
    target: Annotated[Optional[str], typer.Option("--target", help=f"Q's regression target: iql (bootstrapped, the paper) or mc (the episode's Monte-Carlo return) {_FROM_PRESET}.", show_default=False)] = None,
    select_by: Annotated[Optional[str], typer.Option("--select-by", help=f"Keep the checkpoint with the lowest validation td loss (paper) or return loss (cannot keep an offset critic), or the last one {_FROM_PRESET}.", show_default=False)] = None,
    contrast_weight: Annotated[Optional[float], typer.Option("--contrast-weight", min=0.0, help=f"With --target mc: weight of the loss on Q differences between chunks drawn from one observation (needs --scene-repeats data) {_FROM_PRESET}.", show_default=False)] = None,
    contrast_pairs: Annotated[Optional[int], typer.Option("--contrast-pairs", min=1, help="Same-observation chunk pairs per step for --contrast-weight.", show_default=False)] = None,
    members: Annotated[Optional[int], typer.Option("--members", min=1, help="K independently seeded critics, deployed as one K-headed critic.", show_default=False)] = None,
    device: DeviceOpt = "auto",
    seed: Annotated[Optional[int], typer.Option("--seed", help="Random seed; the same seed gives the same critic.", show_default=False)] = None,
    batch_size: Annotated[Optional[int], typer.Option("--batch-size", min=1, help=f"Chunk transitions per step (per process under accelerate) {_FROM_PRESET}.", show_default=False)] = None,
    lr: Annotated[Optional[float], typer.Option("--lr", help="AdamW learning rate for the critic and the value model.", show_default=False)] = None,
    weight_decay: Annotated[Optional[float], typer.Option("--weight-decay", help="AdamW weight decay.", show_default=False)] = None,
    lr_schedule: Annotated[Optional[str], typer.Option("--lr-schedule", help=f"Learning rate over the step budget: constant (the paper) or cosine (annealed to 0, so the last checkpoint has settled) {_FROM_PRESET}.", show_default=False)] = None,
    expectile: Annotated[Optional[float], typer.Option("--expectile", min=0.0, max=1.0, help="Expectile of the value loss: weight on delta > 0 (1 - it on delta <= 0).", show_default=False)] = None,
    discount: Annotated[Optional[float], typer.Option("--discount", min=0.0, max=1.0, help="Discount per chunk transition.", show_default=False)] = None,
    polyak: Annotated[Optional[float], typer.Option("--polyak", min=0.0, max=1.0, help="Target-critic Polyak coefficient per step.", show_default=False)] = None,
    grad_clip: Annotated[Optional[float], typer.Option("--grad-clip", min=0.0, help="Maximum gradient norm for the critic and the value model.", show_default=False)] = None,
    arch: Annotated[Optional[str], typer.Option("--arch", help=f"Critic architecture: transformer (the paper's) or mlp {_FROM_PRESET}.", show_default=False)] = None,
    dim_model: Annotated[Optional[int], typer.Option("--dim-model", min=8, help=f"Width of the critic and the value model {_FROM_PRESET}.", show_default=False)] = None,
    layers: Annotated[Optional[int], typer.Option("--layers", min=1, help=f"Transformer encoder layers / MLP hidden layers {_FROM_PRESET}.", show_default=False)] = None,
    heads: Annotated[Optional[int], typer.Option("--heads", min=1, help="Attention heads (must divide --dim-model).", show_default=False)] = None,
    dropout: Annotated[Optional[float], typer.Option("--dropout", min=0.0, max=1.0, help="Dropout while training (always off in the deployed critic).", show_default=False)] = None,
    zero_init_head: Annotated[Optional[bool], typer.Option("--zero-init-head/--random-init-head", help=f"Start Q at exactly 0 for every input (no inherited offset) {_FROM_PRESET}.", show_default=False)] = None,
    num_workers: Annotated[Optional[int], typer.Option("--num-workers", min=0, help="DataLoader worker processes reading the chunk store.", show_default=False)] = None,
    quality: Annotated[bool, typer.Option("--quality/--no-quality", help="After training, measure the critic on the validation episodes (AUROC, calibration, action spread) and save quality.json/png.")] = True,
    init_from: Annotated[Optional[str], typer.Option("--init-from", help="Start from a deployed critic's weights (a directory, latest or shipped): the loop's round k+1 continues round k's critic on the new data. The architecture is the starting critic's.", show_default=False)] = None,
    resume: Annotated[bool, typer.Option("--resume", help="Continue run NAME from its last checkpoint (its saved settings are kept; --epochs/--steps may be raised).")] = False,
    data_dir: DataDirOpt = None,
) -> None:
    """Train the chunk critic Q(s, z, a) (IQL, or Monte-Carlo returns) and keep its best validation checkpoint.

    Writes <data-dir>/critics/NAME/ (model.safetensors, config.json, curves.csv/png, quality.json/png; no
    value model) and resumable state under <data-dir>/runs/NAME/. `--critic latest` only picks a critic
    once its training has finished. Several GPUs: `accelerate launch -m qgf_cli train ...`.

    Example: qgf train --name bottle                      (the sim preset: MLP critic, MC target, 3000 steps)

    Example: qgf train --preset paper --name paper-critic  (the paper's Transformer, 20 epochs, TD selection)

    Example: qgf train --target iql --steps 6000 --members 3 --name iql3

    Example: qgf train data/chunks-r1.h5 --init-from shipped --contrast-weight 1 --select-by last --name r1   (a round of the loop)
    """
    from dataclasses import replace

    from rich.console import Console

    from qgf_core import paths
    from qgf_core.critic.configuration_critic import preset as named_preset
    from qgf_core.errors import QGFError

    console = Console(stderr=True)
    if resume and name is None:
        raise QGFError("--resume needs --name NAME of the run to continue (see <data-dir>/runs/).")
    if name is None and int(os.environ.get("WORLD_SIZE", "1")) > 1:
        # Each process would pick its own timestamp.
        raise QGFError("Under `accelerate launch` / torchrun pass --name NAME so every process writes the same run.")
    name = name or datetime.now().strftime("critic-%Y%m%d-%H%M%S")
    chunk_file = chunks if chunks is not None else paths.chunks_path(data_dir)
    base_critic, base_train = named_preset(preset)

    def given(**values):
        return {k: v for k, v in values.items() if v is not None}

    architecture = given(arch=arch, dim_model=dim_model, n_layers=layers, n_heads=heads, dropout=dropout, zero_init_head=zero_init_head)
    if dim_model is not None and arch in (None, "transformer") and base_critic.arch == "transformer":
        architecture["dim_feedforward"] = 4 * dim_model  # the paper's ratio, kept when the width changes
    start = paths.resolve_critic(init_from, data_dir) if init_from is not None else None
    if start is not None:
        from qgf_core.critic.artifact import read_critic_config
        from qgf_core.critic.configuration_critic import CriticConfig

        if architecture:
            raise QGFError("--init-from takes the starting critic's architecture; leave out --arch/--dim-model/--layers/--heads/--dropout/--zero-init-head.")
        base_critic = CriticConfig.from_dict(read_critic_config(start)["architecture"])
    critic_config = replace(base_critic, **architecture)
    iql = replace(base_train, **given(
        expectile=expectile, discount=discount, polyak=polyak, lr=lr, lr_schedule=lr_schedule, weight_decay=weight_decay, batch_size=batch_size,
        grad_clip=grad_clip, epochs=epochs, steps=steps, eval_every=eval_every, target=target, select_by=select_by,
        members=members, seed=seed, num_workers=num_workers, contrast_weight=contrast_weight, contrast_pairs=contrast_pairs,
        init_from=str(start) if start is not None else None,
    ))
    if epochs is not None and steps is None:
        iql = replace(iql, steps=None)  # --epochs alone means an epoch budget, even on a step-budget preset

    from qgf_core.critic_training.trainer import train_critic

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

    if not PartialState().is_main_process:
        return
    console.print(
        f"[green]Critic {result.critic_dir}[/green]: {'round' if iql.steps else 'epoch'} {result.selected_epoch} kept "
        + (f"(the last; validation return loss {result.val_td_loss:.5f})" if iql.select_by == "last" else
           f"(selected by validation {iql.select_by} loss {result.val_td_loss:.5f})")
        + f", {result.examples_per_s:.0f} training examples/s."
    )
    if quality:
        from qgf_core.critic_training.quality import measure_and_save

        figures = measure_and_save(result.critic_dir, device=device, console=console)
        print_quality(console, figures, result.critic_dir / "quality.json")
    from qgf_core.critic.artifact import publishable

    publishable(result.critic_dir)  # strict JSON and the model card with the figures: ready for `hf upload`


# The figures `qgf train` prints (every one is in quality.json and `qgf critics --wide`): (key, what it is).
QUALITY_ROWS = [
    ("auroc", "AUROC of Q for eventual success, at matched phase"),
    ("q_terminal_failure", "mean Q on terminal-failure chunks (calibrated: near 0)"),
    ("q_reward", "mean Q on reward chunks (calibrated: near 1)"),
    ("q_success", "mean Q over successful episodes"),
    ("q_failure", "mean Q over failed episodes"),
    ("same_obs_rank_accuracy", "pairs from one observation ranked right"),
    ("action_spread", "std of Q over the sampler's draws for one observation"),
]


def print_quality(console, figures: dict, path) -> None:
    """The quality figures as a short table; a figure that does not apply here is named, never printed as nan."""
    import math

    from rich import box
    from rich.table import Table

    shown = [(k, text) for k, text in QUALITY_ROWS if isinstance(figures.get(k), (int, float)) and math.isfinite(figures[k])]
    table = Table(title=f"Critic quality on {figures.get('val_chunks', 0)} chunks of {figures.get('val_episodes', 0)} validation episodes",
                  title_justify="left", box=box.SIMPLE_HEAD, show_edge=False, padding=(0, 1, 0, 0))
    table.add_column("Figure")
    table.add_column("Value", justify="right", no_wrap=True)
    table.add_column("Key (quality.json)", style="dim")
    for key, text in shown:
        table.add_row(text, f"{figures[key]:.3f}", key)
    console.print(table)
    missing = [k for k, _ in QUALITY_ROWS if k not in dict(shown)]
    why = {"same_obs_rank_accuracy": "no observation with several chunks: record with --scene-repeats",
           "action_spread": "the critic's policy was not loaded here", "q_reward": "no reward chunk",
           "q_terminal_failure": "no terminal-failure chunk", "q_success": "no successful episode", "q_failure": "no failed episode"}
    if missing:
        console.print("Not measured on these episodes: " + "; ".join(f"{k} ({why.get(k, 'not applicable')})" for k in missing) + ".", style="dim")
    console.print(f"Every figure: {path}", style="dim")
