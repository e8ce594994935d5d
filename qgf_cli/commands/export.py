"""`qgf export`: write a lerobot policy folder ("type": "qgf") from a critic and guidance options."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Annotated, Optional

import typer

from qgf_cli.options import BetaOpt, CriticOpt, DataDirOpt, DeviceOpt


def command(
    out: Annotated[Path, typer.Argument(help="Policy folder to write (lerobot's --policy.path).", show_default=False)],
    beta: BetaOpt = 2.0,
    critic: CriticOpt = "latest",
    no_critic: Annotated[bool, typer.Option("--no-critic", help="No critic: the folder is the frozen SmolVLA, bit for bit.")] = False,
    policy: Annotated[
        Optional[str],
        typer.Option("--policy", help="SmolVLA checkpoint directory or hub id (default: the policy recorded in the critic; with --no-critic, the shipped policy).", show_default=False),
    ] = None,
    copy: Annotated[bool, typer.Option("--copy", help="Copy the SmolVLA and the critic into the folder (self-contained; named relatively).")] = False,
    overwrite: Annotated[bool, typer.Option("--overwrite", help="Write into a folder that is not empty.")] = False,
    replan_every: Annotated[int, typer.Option("--replan-every", help="Actions executed per 50-step chunk (lerobot's n_action_steps; default: the SmolVLA's).")] = 0,
    noise_seed: Annotated[
        Optional[int], typer.Option("--noise-seed", help="Reset the sampler noise to this seed at each episode start (default: torch's global RNG, as stock SmolVLA).", show_default=False)
    ] = None,
    clip_norm: Annotated[float, typer.Option("--clip-norm", help="Clip the critic gradient to this L2 norm per chunk (0: no clipping).")] = 1.0,
    last_k_steps: Annotated[
        Optional[int], typer.Option("--last-k-steps", help="Guide only the last K of the flow steps (default: all).", show_default=False)
    ] = None,
    ensemble: Annotated[str, typer.Option("--ensemble", help="How critic ensemble members combine: mean or mean_minus_std.")] = "mean",
    ensemble_std_k: Annotated[float, typer.Option("--ensemble-std-k", help="k in mean - k*std for --ensemble mean_minus_std.")] = 1.0,
    gate: Annotated[bool, typer.Option("--gate/--no-gate", help="Scale guidance by exp(-alpha * ensemble std), at least m_min (needs K > 1).")] = False,
    gate_alpha: Annotated[float, typer.Option("--gate-alpha", help="alpha of the disagreement gate.")] = 1.0,
    gate_m_min: Annotated[float, typer.Option("--gate-m-min", help="Lower bound m_min of the disagreement gate.")] = 0.1,
    best_of_n: Annotated[int, typer.Option("--best-of-n", help="Sample N chunks per observation and return the critic's best (1: off).")] = 1,
    best_of_n_unguided: Annotated[
        bool, typer.Option("--best-of-n-unguided", help="Best-of-N over plain SmolVLA samples (V-GPS style) instead of guided ones.")
    ] = False,
    diagnose_unguided: Annotated[
        bool,
        typer.Option("--diagnose-unguided/--no-diagnose-unguided", help="Also sample the unguided chunk from the same noise (as qgf serve; costs a second row)."),
    ] = True,
    device: DeviceOpt = "auto",
    data_dir: DataDirOpt = None,
) -> None:
    """Write a lerobot policy folder: the frozen SmolVLA + critic + guidance, for lerobot's own scripts.

    The folder holds no weights: its config.json ("type": "qgf") names the SmolVLA and the critic
    (absolute paths, or copies inside it with --copy) and the guidance options below, the same knobs
    as `qgf serve`. lerobot finds the type through the installed lerobot_policy_qgf plugin.

    Example: [bold]qgf export data/policies/guided --beta 2[/bold]
    Example: [bold]qgf export data/policies/frozen --no-critic[/bold]
    Then: [bold]lerobot-eval --env.type=qgf_bottle_box --policy.path=data/policies/guided --eval.n_episodes=10 --eval.batch_size=1[/bold]
    """
    from qgf_core.guidance import GuidanceConfig
    from qgf_core.paths import resolve_critic

    critic_dir = None if no_critic else resolve_critic(critic or "latest", data_dir)
    guidance = GuidanceConfig(
        beta=beta,
        clip_norm=clip_norm if clip_norm > 0 and math.isfinite(clip_norm) else None,
        last_k_steps=last_k_steps,
        ensemble_aggregation=ensemble,
        ensemble_std_k=ensemble_std_k,
        gate=gate,
        gate_alpha=gate_alpha,
        gate_m_min=gate_m_min,
        best_of_n=best_of_n,
        best_of_n_guided=not best_of_n_unguided,
        diagnose_unguided=diagnose_unguided,
    )
    from qgf_core.lerobot_policy.export import write_policy_folder

    folder = write_policy_folder(
        out, policy=policy, critic=critic_dir, guidance=guidance, noise_seed=noise_seed,
        n_action_steps=replan_every or None, copy=copy, device=device, overwrite=overwrite,
    )
    what = f"guided by critic {critic_dir.name} (beta {beta:g})" if critic_dir is not None else "unguided (the frozen SmolVLA)"
    typer.echo(f"Wrote lerobot policy folder {folder}: {what}")
    typer.echo(f"Use it: lerobot-eval --env.type=qgf_bottle_box --policy.path={folder} --eval.n_episodes=10 --eval.batch_size=1")
