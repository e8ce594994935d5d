"""`qgf sim train-base`: expert demonstrations -> the small base SmolVLA the simulator ships with."""

from __future__ import annotations

import shlex
import sys
from pathlib import Path
from typing import Annotated, Optional

import typer

from qgf_cli.options import DataDirOpt


def command(
    episodes: Annotated[int, typer.Option("--episodes", help="Expert demonstrations to record (15 made the shipped policy).")] = 15,
    steps: Annotated[int, typer.Option("--steps", help="Training steps (batch 32).")] = 3000,
    demos: Annotated[Optional[Path], typer.Option("--demos", help="Demonstration dataset dir (default: data/demos/expert-<episodes>); reused if it exists.", show_default=False)] = None,
    out: Annotated[Optional[Path], typer.Option("--out", help="Checkpoint dir (default: data/base_policy).", show_default=False)] = None,
    seed: Annotated[int, typer.Option("--seed", help="Training seed (init, data order, flow noise).")] = 0,
    demo_seed: Annotated[int, typer.Option("--demo-seed", help="Seed of the first demonstration episode.")] = 10_000,
    workers: Annotated[int, typer.Option("--workers", help="Simulator processes for the demonstrations.")] = 2,
    bottle_jitter: Annotated[Optional[float], typer.Option("--bottle-jitter", help="Nominal bottle placement variation in metres (default: the simulator's).", show_default=False)] = None,
    box_jitter: Annotated[Optional[float], typer.Option("--box-jitter", help="Nominal box placement variation in metres (default: the simulator's).", show_default=False)] = None,
    ship: Annotated[bool, typer.Option("--ship", help="Copy the result into the package as the shipped default policy.")] = False,
    data_dir: DataDirOpt = None,
) -> None:
    """Record scripted-expert demonstrations and train a small SmolVLA on them (CPU, offline).

    Uses lerobot's own SmolVLA flow-matching loss (`SmolVLAPolicy.forward`). The checkpoint records
    the exact command, seeds and data that produced it (qgf_base_policy.json).

    Example: [bold]qgf sim train-base --episodes 15 --steps 3000 --ship[/bold] (how the shipped policy was made)
    """
    import shutil

    from rich.console import Console

    from qgf_core.base_policy.configuration_base_policy import DemoConfig, ModelConfig, TrainConfig
    from qgf_core.base_policy.demos import record_demonstrations
    from qgf_core.base_policy.train import train_base_policy
    from qgf_core.errors import QGFError
    from qgf_core.paths import data_dir as resolve_data_dir
    from qgf_core.progress import progress

    console = Console(stderr=True)
    root = resolve_data_dir(data_dir)
    demos = demos or root / "demos" / f"expert-{episodes}"
    out = out or root / "base_policy"
    if out.exists() and any(out.iterdir()):
        raise QGFError(f"{out} already holds a checkpoint; pass a new --out or delete it.")
    demo_cfg = DemoConfig(episodes=episodes, seed=demo_seed, workers=workers, bottle_jitter_m=bottle_jitter, box_jitter_m=box_jitter)
    if not demos.exists():
        with progress(console) as bar:
            task = bar.add_task("expert demonstrations", total=episodes, info="")
            counts = {"ok": 0, "steps": 0}

            def on_episode(seed, outcome, n):
                counts["ok"] += outcome == "success"
                counts["steps"] += n
                bar.update(task, advance=1, info=f"{counts['ok']} succeeded, {counts['steps']} frames")

            demo_summary = record_demonstrations(demos, demo_cfg, on_episode=on_episode)
        console.print(f"demonstrations: {demo_summary}")
    else:
        console.print(f"reusing demonstrations in {demos}")
    train_cfg = TrainConfig(steps=steps, seed=seed)
    import subprocess

    from qgf_core import __version__

    try:  # the code that made the demonstrations matters as much as the seed
        commit = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, timeout=5,
                                cwd=Path(__file__).parent).stdout.strip() or None
    except (OSError, subprocess.SubprocessError):
        commit = None
    provenance = {
        "command": "qgf " + " ".join(shlex.quote(a) for a in sys.argv[1:]),
        "qgf_version": __version__,
        "git_commit": commit,
        "demo_config": vars(demo_cfg),
    }
    with progress(console) as bar:
        task = bar.add_task("training base SmolVLA", total=steps, info="")
        summary = train_base_policy(
            demos, out, ModelConfig(), train_cfg, provenance=provenance,
            on_step=lambda s, loss: bar.update(task, completed=s, info=f"loss {loss:.4f}"),
        )
    console.print(f"[green]saved[/green] {out} ({summary['parameters'] / 1e6:.2f} M parameters, {summary['train_seconds']:.0f} s, final loss {summary['final_loss']:.4f})")
    if ship:
        from qgf_core.policy.loading import shipped_policy_dir

        target = shipped_policy_dir()
        if target.exists():
            shutil.rmtree(target)
        shutil.copytree(out, target)
        console.print(f"[green]shipped[/green] as the default policy: {target}")
