"""`qgf export`: write a lerobot policy folder ("type": "qgf") from a critic and guidance options."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Optional

import typer

from qgf_cli.options import CriticOpt, DataDirOpt, DeviceOpt, guidance_options

if TYPE_CHECKING:  # `@guidance_options` builds it; typer never sees this parameter
    from qgf_core.guidance.configuration_guidance import GuidanceConfig


@guidance_options
def command(
    out: Annotated[Path, typer.Argument(help="Policy folder to write (lerobot's --policy.path).", show_default=False)],
    critic: CriticOpt = "latest",
    no_critic: Annotated[bool, typer.Option("--no-critic", help="No critic: the folder is the frozen SmolVLA, bit for bit.")] = False,
    policy: Annotated[
        Optional[str],
        typer.Option("--policy", help="SmolVLA checkpoint directory or hub id (default: the policy recorded in the critic; with --no-critic, the shipped policy).", show_default=False),
    ] = None,
    copy: Annotated[bool, typer.Option("--copy", help="Copy the SmolVLA and the critic into the folder (self-contained; named relatively).")] = False,
    overwrite: Annotated[bool, typer.Option("--overwrite", help="Write into a folder that is not empty.")] = False,
    replan_every: Annotated[int, typer.Option("--replan-every", help="Actions executed per 50-step chunk (lerobot's n_action_steps; default: the SmolVLA's).", show_default=False)] = 0,
    noise_seed: Annotated[
        Optional[int], typer.Option("--noise-seed", help="Reset the sampler noise to this seed at each episode start (default: torch's global RNG, as stock SmolVLA).", show_default=False)
    ] = None,
    guidance: GuidanceConfig | None = None,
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
    from qgf_core.paths import resolve_critic

    critic_dir = None if no_critic else resolve_critic(critic or "latest", data_dir, say=typer.echo)
    if critic_dir is not None:
        from qgf_core.critic.artifact import guidance_for

        guidance, why = guidance_for(critic_dir, guidance, getattr(guidance, "beta_given", True))
        typer.echo(f"Beta {guidance.beta:g}: {why}.")
    from qgf_core.lerobot_policy.export import write_policy_folder

    folder = write_policy_folder(
        out, policy=policy, critic=critic_dir, guidance=guidance, noise_seed=noise_seed,
        n_action_steps=replan_every or None, copy=copy, device=device, overwrite=overwrite,
    )
    what = f"guided by critic {critic_dir.name} (beta {guidance.beta:g})" if critic_dir is not None else "unguided (the frozen SmolVLA)"
    typer.echo(f"Wrote lerobot policy folder {folder}: {what}")
    typer.echo(f"Use it: lerobot-eval --env.type=qgf_bottle_box --policy.path={folder} --eval.n_episodes=10 --eval.batch_size=1")
