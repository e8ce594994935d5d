"""`qgf demo`: the whole QGF lifecycle on the built-in simulator, one real command at a time.

Each step runs as its own `qgf` process and is printed first, so the output is the sequence a user
would type. `--full` runs the paper's protocol at its scale (hours on a CPU).
"""

from __future__ import annotations

import shlex
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Optional

import typer


@dataclass
class DemoPlan:
    critic_episodes: int  # base-policy rollouts the critic learns from
    eval_episodes: int  # episodes per evaluation condition (baseline, guided)
    distractor_episodes: int  # episodes per condition with the tape-measure distractor (0: skip)
    epochs: int  # critic training epochs
    timeout_s: float  # the paper's clock per episode (180 s in the paper)
    betas: tuple[float, ...]  # guided conditions to evaluate (the first is the main one)
    critic_dim_model: int | None = None  # critic width override (None: the paper's 256)
    critic_layers: int | None = None  # critic depth override (None: the paper's 3)
    critic_seed: int = 0  # seeds of the critic's rollouts start here
    eval_seed: int = 100_000  # evaluation seeds start here: never used for the critic's data
    workers: int = 2  # recording processes (one per core); episodes stay seeded and in order
    shipped_critic: bool = True  # also evaluate the critic shipped with the package on the same seeds


QUICK = DemoPlan(critic_episodes=16, eval_episodes=48, distractor_episodes=0, epochs=4, timeout_s=60.0, betas=(2.0,))
FULL = DemoPlan(critic_episodes=100, eval_episodes=40, distractor_episodes=12, epochs=20, timeout_s=180.0, betas=(2.0, 0.5, 4.0))


def steps_for(plan: DemoPlan, root: Path, extra_record: list[str]) -> list[list[str]]:
    """The qgf command lines of the lifecycle, in order (without the leading `qgf`)."""
    d = ["--data-dir", str(root)]
    t = ["--timeout-s", f"{plan.timeout_s:g}"]
    steps = [
        ["record", "--episodes", str(plan.critic_episodes), "--name", "critic-rollouts", "--condition", "critic-rollouts",
         "--seed", str(plan.critic_seed), *t, *d, *extra_record],
        ["align", str(root / "raw" / "critic-rollouts"), "--out", str(root / "chunks.h5"), *d],
        ["extract", str(root / "chunks.h5"), *d],
        ["train", str(root / "chunks.h5"), "--epochs", str(plan.epochs), "--name", "demo-critic", *d,
         *(["--dim-model", str(plan.critic_dim_model)] if plan.critic_dim_model else []),
         *(["--layers", str(plan.critic_layers)] if plan.critic_layers else [])],
        ["record", "--episodes", str(plan.eval_episodes), "--name", "eval-baseline", "--condition", "baseline",
         "--seed", str(plan.eval_seed), *t, *d, *extra_record],
    ]
    names = ["eval-baseline"]
    for beta in plan.betas:
        name = f"eval-qgf-beta{beta:g}"
        names.append(name)
        steps.append(["record", "--episodes", str(plan.eval_episodes), "--name", name, "--critic", "latest",
                      "--beta", f"{beta:g}", "--seed", str(plan.eval_seed), *t, *d, *extra_record])
    if plan.distractor_episodes:
        for name, guided in (("eval-distractor-baseline", False), ("eval-distractor-qgf", True)):
            names.append(name)
            cond = "tape-distractor-qgf-beta2" if guided else "tape-distractor-baseline"
            steps.append(["record", "--episodes", str(plan.distractor_episodes), "--name", name, "--condition", cond,
                          "--distractor", "--seed", str(plan.eval_seed + 50_000), *t, *d, *extra_record,
                          *(["--critic", "latest", "--beta", "2"] if guided else [])])
    from qgf_core.paths import shipped_critic_dir

    # The shipped critic belongs to the shipped policy: evaluated only when the demo runs that policy, in the
    # cheapest configuration that helps: one sampler draw per decision at the critic's own beta (docs/results.md).
    shipped = plan.shipped_critic and "--policy" not in extra_record and (shipped_critic_dir() / "config.json").exists()
    if shipped:
        names.append("eval-shipped-critic")
        steps.append(["record", "--episodes", str(plan.eval_episodes), "--name", "eval-shipped-critic", "--condition",
                      "shipped-critic-qgf", "--critic", "shipped", "--seed", str(plan.eval_seed), *t, *d, *extra_record])
    steps.append(["report", *[str(root / "raw" / n) for n in names], "--baseline", "baseline", "--plot", str(root / "report.png"), *d])
    if shipped:  # something to look at: a seed the frozen policy failed and guidance won, replayed side by side
        steps.append(["pair", str(root / "raw" / "eval-baseline"), str(root / "raw" / "eval-shipped-critic"),
                      "--out", str(root / "pair.png"), *d])
    return steps


def command(
    data_dir: Annotated[Path, typer.Option("--data-dir", help="Where everything the demo makes is kept.")] = Path("data/demo"),
    full: Annotated[bool, typer.Option("--full", help="The paper's protocol at its scale: 100 critic rollouts, 20 epochs, 40+40 evaluation episodes, 12+12 with the distractor, beta 0.5/2/4 (hours on a CPU).")] = False,
    critic_episodes: Annotated[Optional[int], typer.Option("--critic-episodes", help="Override: rollouts for the critic.", show_default=False)] = None,
    eval_episodes: Annotated[Optional[int], typer.Option("--eval-episodes", help="Override: episodes per evaluation condition.", show_default=False)] = None,
    epochs: Annotated[Optional[int], typer.Option("--epochs", help="Override: critic training epochs.", show_default=False)] = None,
    timeout_s: Annotated[Optional[float], typer.Option("--timeout-s", help="Override: episode clock in seconds of simulated time.", show_default=False)] = None,
    critic_dim_model: Annotated[Optional[int], typer.Option("--critic-dim-model", help="Override: critic width (the paper's is 256).", show_default=False)] = None,
    critic_layers: Annotated[Optional[int], typer.Option("--critic-layers", help="Override: critic Transformer layers (the paper's is 3).", show_default=False)] = None,
    policy: Annotated[Optional[str], typer.Option("--policy", help="Policy checkpoint (default: the shipped simulator policy).", show_default=False)] = None,
    workers: Annotated[int, typer.Option("--workers", min=1, help="Recording processes (one per core).")] = 2,
    fresh: Annotated[bool, typer.Option("--fresh", help="Delete the data directory first (otherwise it must not exist).")] = False,
) -> None:
    """Run the whole lifecycle on the built-in simulator: record, align, extract, train, evaluate, report.

    The default is small enough for a few minutes on a 2-core CPU; it prints each command first and ends with
    report.png and pair.png (a seed the frozen policy failed and guidance won, side by side).

    Examples:
      [bold]qgf demo[/bold]
      [bold]qgf demo --full --data-dir data/paper[/bold]
    """
    import dataclasses
    import shutil

    from rich.console import Console

    from qgf_core.errors import QGFError

    console = Console()
    plan = FULL if full else QUICK
    overrides = {k: v for k, v in dict(critic_episodes=critic_episodes, eval_episodes=eval_episodes, epochs=epochs, timeout_s=timeout_s,
                                            critic_dim_model=critic_dim_model, critic_layers=critic_layers, workers=workers).items() if v is not None}
    plan = dataclasses.replace(plan, **overrides)
    if data_dir.exists() and any(data_dir.iterdir()):
        if not fresh:
            raise QGFError(f"{data_dir} is not empty; pass --fresh to start over or --data-dir for a new one.")
        shutil.rmtree(data_dir)
    data_dir.mkdir(parents=True, exist_ok=True)
    # Evaluation campaigns store decision frames only and batch 4 episodes per process: about 3x the episodes per core.
    extra = (["--policy", policy] if policy else []) + ["--workers", str(plan.workers), "--frames", "decisions", "--batch", "4"]
    steps = steps_for(plan, data_dir, extra)
    t_start = time.time()
    for i, args in enumerate(steps, 1):
        console.rule(f"[bold]step {i}/{len(steps)}")
        console.print(f"[bold cyan]$ qgf {' '.join(shlex.quote(a) for a in args)}[/bold cyan]", highlight=False)
        t0 = time.time()
        rc = subprocess.call([sys.executable, "-m", "qgf_cli", *args])
        if rc != 0 and args[0] == "pair":  # no seed where guidance turned a failure around: nothing to picture, not an error
            console.print("[yellow]No paired episode to picture this time (see the report above).[/yellow]")
            continue
        if rc != 0:
            raise QGFError(f"Step {i} (`qgf {args[0]}`) failed with exit code {rc}; its output is above, and {data_dir} keeps what finished.")
        console.print(f"[dim]step {i} took {time.time() - t0:.0f} s[/dim]")
    console.rule()
    console.print(f"[green]Demo finished in {time.time() - t_start:.0f} s.[/green] Everything is under {data_dir}/.")
    pictures = [p for p in (data_dir / "report.png", data_dir / "pair.png") if p.exists()]
    if pictures:
        console.print("To look at: " + ", ".join(str(p) for p in pictures) + ".")
    console.print(
        f"[yellow]{plan.eval_episodes} paired episodes per condition show the direction, not a measurement[/yellow]: "
        "telling a 10-point change apart from chance takes a few hundred paired episodes per condition. The measured "
        "results (seeds, commands, machine) are in docs/results.md."
    )
