"""`qgf probe`: restore held-out simulator states, roll sampled chunks out, and score a critic against the truth."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from qgf_cli.options import CriticOpt, DataDirOpt, DeviceOpt, PolicyOpt


def _default_workers() -> int:
    import os

    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


def command(
    session: Annotated[
        Optional[str],
        typer.Argument(help="A simulator session (data/raw/<name> or its name) whose episodes give the states; leave out for fresh episodes from --seed.", show_default=False),
    ] = None,
    states: Annotated[int, typer.Option("--states", help="States to probe: one per episode (session episodes in order, or scene seeds seed, seed+1, ...).")] = 10,
    chunks: Annotated[int, typer.Option("--chunks", "-N", help="Chunks drawn from the frozen sampler per state.")] = 8,
    rollouts: Annotated[int, typer.Option("--rollouts", "-K", help="Rollouts per chunk (the chunk, then the frozen policy to the episode's end).")] = 4,
    seed: Annotated[int, typer.Option("--seed", help="Fresh episodes: episode j is `qgf record --seed SEED` episode j; also seeds the chunk and rollout noise.")] = 300000,
    at: Annotated[str, typer.Option("--at", help="Which chunk boundary of each episode: random (seeded) or start.")] = "random",
    replan_every: Annotated[int, typer.Option("--replan-every", help="Actions of each 50-step chunk executed before the next chunk in rollouts.")] = 50,
    timeout_s: Annotated[Optional[float], typer.Option("--timeout-s", help="Episode clock limit in seconds (default: the session's, or 180 for fresh episodes).", show_default=False)] = None,
    policy: PolicyOpt = None,
    critic: CriticOpt = None,
    workers: Annotated[Optional[int], typer.Option("--workers", "-j", min=1, help="Processes, each probing whole states (default: one per core). With --ray: this many Ray actors (default: one per CPU of the Ray instance).", show_default=False)] = None,
    ray: Annotated[bool, typer.Option("--ray", help="Probe whole states on Ray actors, one CPU each, on a local Ray instance started for this run (or $RAY_ADDRESS's cluster); the same numbers as in one process. Needs `pip install qgf[ray]`.")] = False,
    ray_address: Annotated[Optional[str], typer.Option("--ray-address", help="With --ray (implied): the Ray cluster to run on (auto: the one `ray start` started on this machine; HOST:PORT; ray://HOST:PORT). Its nodes need qgf installed and --policy / --critic / the session at the same paths.", show_default=False)] = None,
    out: Annotated[Optional[Path], typer.Option("--out", help="Result JSON, written after every state; rerun the same command to resume (default: data/probes/<source>.json).", show_default=False)] = None,
    truth: Annotated[Optional[Path], typer.Option("--truth", help="Rescore: a finished probe JSON whose outcomes score --critic again (same states and chunks, no rollouts; its other settings are used).", show_default=False)] = None,
    distractor: Annotated[bool, typer.Option("--distractor", help="Fresh episodes: put the tape-measure distractor into the scene.")] = False,
    image_size: Annotated[int, typer.Option("--image-size", help="Fresh episodes: camera size in pixels (the shipped policy sees 64).")] = 64,
    device: DeviceOpt = "auto",
    data_dir: DataDirOpt = None,
) -> None:
    """Ground truth for chunk choice from restored simulator states: does the critic rank chunks?

    Only a simulator gives it: from states of held-out episodes, restore the exact
    MuJoCo state, draw N chunks from the frozen sampler, roll each out K times and estimate each chunk's true
    success probability p.

    Reports per state the spread of p (what any chunk choice could gain), the best-of-N oracle and, with
    --critic, the Spearman rank correlation of Q with p, the p of the critic's choice and its regret.

    Example: [bold]qgf probe --states 10 --chunks 8 --rollouts 4 --seed 300000[/bold]

    Example: [bold]qgf probe heldout-run --critic latest --out probe.json[/bold]

    Example: [bold]qgf probe --truth probe.json --critic my-critic[/bold]  (another critic against the same truth, in seconds)

    Example: [bold]qgf probe --states 200 --critic latest --ray-address auto[/bold]  (on the Ray cluster `ray start --head` started)
    """
    import sys

    from rich.console import Console

    from qgf_core.errors import QGFError
    from qgf_core.paths import data_dir as data_root
    from qgf_core.paths import raw_dir, resolve_critic
    from qgf_core.probe.configuration_probe import ProbeConfig

    console = Console(stderr=True)
    session_dir = None
    if session is not None:
        session_dir = Path(session)
        if not session_dir.is_dir() and (raw_dir(data_dir) / session).is_dir():
            session_dir = raw_dir(data_dir) / session
        if not session_dir.is_dir():
            raise QGFError(f"Session {session} not found (looked for {session_dir} and {raw_dir(data_dir) / session}); name a directory written by `qgf record`.")
    critic_dir = resolve_critic(critic, data_dir)
    use_ray = ray or ray_address is not None
    if use_ray and truth is not None:
        raise QGFError("--truth rescores in this process (no rollouts); leave --ray out with it.")
    if use_ray:
        from qgf_core.rollouts.ray_backend import import_ray

        import_ray()  # its one sentence before anything loads
    if truth is not None:
        _rescore(truth, critic_dir, out, device, console)
        return
    config = ProbeConfig(
        session=session_dir, states=states, chunks=chunks, rollouts=rollouts, seed=seed, at=at, replan_every=replan_every,
        timeout_s=timeout_s, policy=policy, critic=critic_dir, workers=1 if use_ray else workers or _default_workers(), device=device,
        image_size=image_size, distractor=distractor,
    )
    if out is None:
        source = session_dir.name if session_dir is not None else f"seeds{seed}"
        out = data_root(data_dir) / "probes" / (f"{source}-n{chunks}k{rollouts}" + (f"-{critic_dir.name}" if critic_dir else "") + ".json")

    from qgf_core.probe.format import table_renderables
    from qgf_core.probe.probe import plan_states, run_probe
    from qgf_core.progress import progress

    plan_states(config)  # bad sessions fail here, before the progress bar

    try:
        from qgf_cli.errors import note_finished  # what Ctrl-C says was kept
    except ImportError:
        note_finished = None

    with progress(console) as bar:
        task = bar.add_task("probe", total=states, info="")

        def on_progress(f: dict) -> None:
            if note_finished is not None and f["states_done"]:
                note_finished(f"states: {f['states_done']}/{f['states_total']} in {out} (rerun the same command to resume)")
            bar.update(task, completed=f["states_done"],
                       info=f"{f['rollouts_done']}/{f['rollouts_total']} rollouts, {f['rollouts_per_s']:.2f} rollouts/s"
                       + (f", {f['resumed']} states resumed" if f["resumed"] else ""))

        payload = run_probe(config, out, on_progress=on_progress, ray=use_ray, ray_address=ray_address, ray_actors=workers)
    stdout = Console(width=None if sys.stdout.isatty() else 160)
    for renderable in table_renderables(payload):
        stdout.print(renderable)
    console.print(f"Wrote {out}")


def _rescore(truth: Path, critic_dir: Path | None, out: Path | None, device: str, console) -> None:
    import sys

    from rich.console import Console

    from qgf_core.errors import QGFError
    from qgf_core.probe.format import table_renderables
    from qgf_core.probe.probe import read_probe_result, rescore_probe
    from qgf_core.progress import progress

    if critic_dir is None:
        raise QGFError("--truth rescores a critic against a finished probe; name the critic with --critic.")
    read_probe_result(truth)  # a bad file fails here, before the progress bar
    out = out or truth.with_name(f"{truth.stem}-rescored-{critic_dir.name}.json")
    with progress(console) as bar:
        task = bar.add_task("rescore", total=None, info="")
        payload = rescore_probe(truth, critic_dir, out, device=device,
                                on_progress=lambda done, total: bar.update(task, completed=done, total=total, info=f"{done}/{total} states"))
    stdout = Console(width=None if sys.stdout.isatty() else 160)
    for renderable in table_renderables(payload):
        stdout.print(renderable)
    console.print(f"Wrote {out}")
