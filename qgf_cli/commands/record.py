"""`qgf record`: rollouts of the frozen (or critic-guided) policy into a LeRobotDataset, with outcomes."""

from __future__ import annotations

import math
from datetime import datetime
from enum import Enum
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Optional

import typer

from qgf_cli.options import CriticOpt, DataDirOpt, DeviceOpt, PolicyOpt, guidance_options


class FrameMode(str, Enum):
    """`--frames`: what a session stores (qgf_core.rollouts.recorder.FRAME_MODES)."""

    all = "all"
    decisions = "decisions"


if TYPE_CHECKING:  # `@guidance_options` builds it; typer never sees this parameter
    from qgf_core.guidance.configuration_guidance import GuidanceConfig


def default_name(condition: str) -> str:
    safe = "".join(c if c.isalnum() or c in "-_." else "-" for c in condition)
    return f"{safe}-{datetime.now().strftime('%Y%m%d-%H%M%S')}"


@guidance_options
def command(
    episodes: Annotated[int, typer.Option("--episodes", "-n", help="Episodes to record in this run; with --resume, this many more are appended after the finished ones (a count to add, not a total).")] = 10,
    name: Annotated[Optional[str], typer.Option("--name", help="Session name: the dataset goes to data/raw/<name> (default: condition + timestamp).", show_default=False)] = None,
    policy: PolicyOpt = None,
    critic: CriticOpt = None,
    condition: Annotated[Optional[str], typer.Option("--condition", help="Free-text tag stored with the data (default: baseline; with a critic qgf-beta<beta>, qgf-beta<beta>-best-of-<N>, or best-of-<N>-rerank with --best-of-n-unguided).", show_default=False)] = None,
    distractor: Annotated[bool, typer.Option("--distractor", help="Simulator: put the yellow tape-measure distractor into the scene.")] = False,
    seed: Annotated[Optional[int], typer.Option("--seed", help="Session seed: episode i uses seed + i for the scene and the sampler noise (default 0; with --resume the stored one).", show_default=False)] = None,
    timeout_s: Annotated[float, typer.Option("--timeout-s", help="The paper's clock: seconds from the first motion until the episode is a timeout.")] = 180.0,
    replan_every: Annotated[int, typer.Option("--replan-every", help="Execute this many actions of each 50-step chunk before asking for the next (smaller: overlapping chunks).")] = 50,
    image_size: Annotated[int, typer.Option("--image-size", help="Simulator: camera image height = width in pixels (the shipped policy sees 64).")] = 64,
    out: Annotated[Optional[Path], typer.Option("--out", help="Dataset directory (default: data/raw/<name>).", show_default=False)] = None,
    resume: Annotated[bool, typer.Option("--resume", help="Append episodes to an existing dataset recorded with the same settings (an episode an interrupted run left half-saved is rolled back first, and said so).")] = False,
    device: DeviceOpt = "auto",
    data_dir: DataDirOpt = None,
    robot_config: Annotated[Optional[Path], typer.Option("--robot-config", help="A lerobot RobotConfig file (json/yaml, as lerobot-record uses) to record on a robot instead of the simulator.", show_default=False)] = None,
    server: Annotated[Optional[str], typer.Option("--server", help="Get chunks from a `qgf serve` server at HOST:PORT instead of running the policy here.", show_default=False)] = None,
    video: Annotated[Optional[bool], typer.Option("--video/--no-video", help="Store cameras as videos (default: images in the simulator, videos on a robot).", show_default=False)] = None,
    workers: Annotated[Optional[int], typer.Option("--workers", "-j", min=1, help="Simulator: run episodes in this many processes (one per core); episodes are still seeded and written in order. With --ray: this many Ray actors (default: one per CPU of the Ray instance).", show_default=False)] = None,
    ray: Annotated[bool, typer.Option("--ray", help="Simulator: run whole episodes (units of --batch) on Ray actors, one CPU each, on a local Ray instance started for this run (or $RAY_ADDRESS's cluster); this process writes them in seed order, as with --workers, and re-runs the episodes of an actor that died. Needs `pip install qgf[ray]`.")] = False,
    ray_address: Annotated[Optional[str], typer.Option("--ray-address", help="With --ray (implied): the Ray cluster to run on (auto: the one `ray start` started on this machine; HOST:PORT; ray://HOST:PORT). Its nodes need qgf installed and --policy / --critic at the same paths.", show_default=False)] = None,
    scene_repeats: Annotated[int, typer.Option("--scene-repeats", min=1, help="Simulator: K consecutive episodes share a scene, each with its own sampler noise (contrast for critic data).")] = 1,
    frames: Annotated[FrameMode, typer.Option("--frames", help="What the dataset stores: all (every frame, for training and viewing; the default) or decisions (only the frames where the policy produced a chunk: what `qgf align` reads; the simulator then renders only those, about 3x the episodes per core).")] = FrameMode.all,
    batch: Annotated[int, typer.Option("--batch", min=1, help="Simulator: episodes in flight per process (per worker with --workers); when they wait for chunks together the policy answers them in one batched call. Each episode keeps its own sampler noise.")] = 1,
    noise_scale: Annotated[float, typer.Option("--noise-scale", help="Multiply the sampler's initial noise (>1 widens its draws: exploration for critic data; record it as its own --condition).")] = 1.0,
    guidance: GuidanceConfig | None = None,
    outcome_from: Annotated[Optional[str], typer.Option("--outcome-from", help="Robot: answer the end-of-episode questions from this comma-separated list (e.g. success,failure) instead of asking.", show_default=False, hidden=True)] = None,
) -> None:
    """Record episodes of the frozen policy (or, with --critic, of the guided sampler) into a LeRobotDataset.

    Each frame keeps both camera images, the state, the executed action and, where a chunk was
    produced, the sampler's normalized chunk. Simulator episodes are labelled by the simulator; on a
    robot the operator is asked for each outcome (timeouts come from the clock). Ctrl-C, or `kill PID`
    for a run started in the background (where the shell makes it ignore Ctrl-C), keeps every finished
    episode.

    Example: qgf record --episodes 40 --seed 100000

    Example: qgf record --episodes 40 --critic shipped --seed 100000     (QGF at the critic's own beta)

    Example: qgf record --episodes 500 --workers 2 --scene-repeats 4 --condition critic-data --seed 0

    Example: qgf record --episodes 400 --critic shipped --best-of-n 64 --beta 2 --workers 2 --seed 101400

    Example: qgf record --episodes 400 --frames decisions --batch 4 --workers 2 --seed 200000   (an evaluation campaign)

    Example: qgf record --episodes 4000 --frames decisions --batch 4 --ray-address auto --seed 200000   (on the Ray cluster `ray start --head` started)
    """
    from rich.console import Console

    from qgf_core.errors import QGFError
    from qgf_core.paths import raw_dir, resolve_critic
    from qgf_core.rollouts.command import RecordRequest, default_condition, record
    from qgf_core.rollouts.recorder import RecordConfig

    # Counts and the clock are refused here, before any model, dataset or server is touched.
    RecordConfig(episodes=episodes, replan_every=replan_every, timeout_s=timeout_s, scene_repeats=scene_repeats, workers=workers or 1)
    console = Console(stderr=True)
    critic_dir = resolve_critic(critic, data_dir, say=lambda text: console.print(f"[yellow]{text}[/yellow]"))
    if server is not None and critic is not None:
        raise QGFError("--critic and --server do not go together: the server's own critic guides served chunks; leave --critic out.")
    if critic_dir is not None:
        from qgf_core.critic.artifact import critic_label, guidance_for

        guidance, why = guidance_for(critic_dir, guidance, getattr(guidance, "beta_given", True))
        console.print(f"Guided by {critic_label(critic_dir)} ({critic_dir}) at beta {guidance.beta:g}: {why}.")
    beta = guidance.beta  # already validated (a NaN or negative beta was refused before any model loads)
    # With --server the server's critic decides the default condition (filled in once it has answered).
    shown = condition or ("served" if server is not None else default_condition(critic_dir, guidance.to_dict()))
    name = name or (out.name if out is not None else default_name(shown))
    root = out if out is not None else raw_dir(data_dir) / name
    from qgf_core.rollouts.recovery import staging_dir

    if resume and not root.exists() and not staging_dir(root).exists():  # a staged first episode is resumed from
        raise QGFError(f"--resume was given but {root} does not exist; leave --resume out to start a new dataset.")

    remote_source = None
    if server is not None:
        from qgf_core.serve.client import RemoteChunkSource

        remote_source = RemoteChunkSource(server)

    request = RecordRequest(
        root=root, episodes=episodes, policy=policy, critic_dir=critic_dir, guidance=guidance if critic_dir is not None else None,
        condition=condition, distractor=distractor, seed=seed, timeout_s=timeout_s, replan_every=replan_every,
        image_size=image_size, resume=resume, device=device, robot_config=robot_config, server=server, video=video,
        outcome_from=outcome_from.split(",") if outcome_from else None,
        workers=workers, scene_repeats=scene_repeats, noise_scale=noise_scale, remote_source=remote_source, frames=frames.value, batch=batch,
        ray=ray, ray_address=ray_address,
    )
    figures = record(request, console=console)
    rate = f"{figures.successes}/{figures.done}"
    console.print(
        f"[green]Recorded {figures.done} episode(s) into {root}[/green]: {rate} successes, "
        f"{figures.steps} steps, {figures.steps_per_s:.1f} steps/s"
        + ("" if not figures.done else f", {figures.wall_s / figures.done:.2f} s wall per episode")
    )
    if not math.isfinite(beta) and critic_dir is not None:
        console.print("[yellow]beta is inf: the critic only scored the chunks, it did not guide them.[/yellow]")
