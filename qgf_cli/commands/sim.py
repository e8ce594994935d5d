"""`qgf sim ...`: the built-in bottle-to-box simulator (scripted expert runs, camera snapshots)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from qgf_cli.options import SeedOpt

app = typer.Typer(
    help="The built-in MuJoCo bottle-to-box simulator: scripted expert, camera snapshots, base policy.\n\n"
    "Example: [bold]qgf sim expert --episodes 20 --seed 0[/bold]",
    no_args_is_help=True,
    rich_markup_mode="rich",
)

ImageSizeOpt = Annotated[int, typer.Option("--image-size", help="Camera image height and width in pixels.")]
DistractorOpt = Annotated[bool, typer.Option("--distractor", help="Put the yellow tape measure in the workspace.")]
PerturbOpt = Annotated[
    Optional[list[str]],
    typer.Option("--perturb", help="Scene perturbation by name (repeatable): distractor, lighting, table_texture.", show_default=False),
]
BottleJitterOpt = Annotated[Optional[float], typer.Option("--bottle-jitter", help="Bottle placement variation in metres (default 0.04).", show_default=False)]
BoxJitterOpt = Annotated[Optional[float], typer.Option("--box-jitter", help="Box placement variation in metres (default 0.04).", show_default=False)]


def _sim_config(image_size: int, distractor: bool, perturb: Optional[list[str]], bottle_jitter=None, box_jitter=None):
    from qgf_core.sim.configuration_sim import SimConfig

    overrides = {}
    if bottle_jitter is not None:
        overrides["bottle_jitter_m"] = bottle_jitter
    if box_jitter is not None:
        overrides["box_jitter_m"] = box_jitter
    return SimConfig(image_size=image_size, distractor=distractor, perturbations=tuple(perturb or ()), **overrides)


@app.command("expert")
def expert(
    episodes: Annotated[int, typer.Option("--episodes", help="Seeded episodes to run (seeds seed .. seed+episodes-1).")] = 10,
    seed: SeedOpt = 0,
    image_size: ImageSizeOpt = 64,
    distractor: DistractorOpt = False,
    perturb: PerturbOpt = None,
    bottle_jitter: BottleJitterOpt = None,
    box_jitter: BoxJitterOpt = None,
) -> None:
    """Run the scripted IK expert with both cameras rendering; print its success rate and steps/s.

    Example: [bold]qgf sim expert --episodes 20 --seed 0[/bold]
    """
    from rich.console import Console

    from qgf_core.errors import QGFError
    from qgf_core.progress import progress
    from qgf_core.sim.env import BottleToBoxEnv
    from qgf_core.sim.expert import ScriptedExpert
    from qgf_core.sim.expert import run_expert_episode

    if episodes < 1:
        raise QGFError(f"--episodes {episodes} must be at least 1.")
    console = Console()
    env = BottleToBoxEnv(_sim_config(image_size, distractor, perturb, bottle_jitter, box_jitter))
    results = []
    try:
        policy = ScriptedExpert(env)
        with progress() as bar:
            task = bar.add_task("expert episodes", total=episodes, info="")
            for s in range(seed, seed + episodes):
                results.append(run_expert_episode(env, s, policy))
                ok = sum(r["outcome"] == "success" for r in results)
                rate = sum(r["steps"] for r in results) / sum(r["wall_s"] for r in results)
                bar.update(task, advance=1, info=f"{ok} succeeded, {rate:.0f} steps/s")
    finally:
        env.close()
    ok = sum(r["outcome"] == "success" for r in results)
    steps = sum(r["steps"] for r in results)
    wall = sum(r["wall_s"] for r in results)
    fps = env.config.fps
    console.print(
        f"success {ok}/{episodes} ({ok / episodes:.0%}); {steps / episodes:.0f} steps per episode; "
        f"{steps / wall:.1f} control steps/s with {len(env.config.cameras)} cameras at {image_size}x{image_size} "
        f"({steps / wall / fps:.1f}x real time)"
    )
    for r in results:
        if r["outcome"] != "success":
            console.print(f"  seed {r['seed']}: {r['outcome']} ({r['failure_reason']}) after {r['steps']} steps")


@app.command("snapshot")
def snapshot(
    out: Annotated[Path, typer.Option("--out", help="Directory for one PNG per camera (<camera>.png).")] = Path("."),
    seed: SeedOpt = 0,
    image_size: ImageSizeOpt = 256,
    distractor: DistractorOpt = False,
    perturb: PerturbOpt = None,
    steps: Annotated[int, typer.Option("--steps", help="Scripted expert steps to run before the picture (0: the start of the episode).")] = 0,
    prefix: Annotated[str, typer.Option("--prefix", help="File name prefix: <prefix><camera>.png.")] = "",
) -> None:
    """Write one PNG per camera of a seeded scene (optionally a few expert steps into the episode).

    Example: [bold]qgf sim snapshot --out docs --image-size 128 --distractor[/bold]
    """
    import os

    from PIL import Image
    from rich.console import Console

    from qgf_core.errors import QGFError
    from qgf_core.sim.env import BottleToBoxEnv
    from qgf_core.sim.expert import ScriptedExpert

    if out.exists() and not out.is_dir():
        raise QGFError(f"--out {out} is a file; name a directory for the PNGs.")
    out.mkdir(parents=True, exist_ok=True)
    env = BottleToBoxEnv(_sim_config(image_size, distractor, perturb))
    try:
        obs, _ = env.reset(seed=seed)
        policy = ScriptedExpert(env)
        for _ in range(steps):
            obs, _, terminated, truncated, _ = env.step(policy.act(obs))
            if terminated or truncated:
                break
        written = []
        for camera, image in obs["pixels"].items():
            target = out / f"{prefix}{camera}.png"
            tmp = out / f".{prefix}{camera}.png.tmp"
            Image.fromarray(image).save(tmp, format="PNG", optimize=True)
            os.replace(tmp, target)
            written.append(str(target))
    finally:
        env.close()
    Console().print("wrote " + ", ".join(written))
