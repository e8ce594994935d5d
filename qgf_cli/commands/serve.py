"""`qgf serve`: the frozen SmolVLA, guided by a critic, behind lerobot's async-inference gRPC protocol."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Annotated, Optional

import typer

from qgf_cli.options import BetaOpt, CriticOpt, DataDirOpt, DeviceOpt


def command(
    beta: BetaOpt = 2.0,
    critic: CriticOpt = "latest",
    no_critic: Annotated[bool, typer.Option("--no-critic", help="Serve the frozen policy unguided (the baseline), from the same server.")] = False,
    policy: Annotated[
        Optional[str],
        typer.Option("--policy", help="SmolVLA checkpoint directory or hub id (default: the policy recorded in the critic; with --no-critic, the shipped policy).", show_default=False),
    ] = None,
    host: Annotated[str, typer.Option("--host", help="Address to bind. Loopback by default; anything else needs --allow-remote.")] = "127.0.0.1",
    port: Annotated[int, typer.Option("--port", help="TCP port (8080 is what lerobot's robot_client expects by default; 0: any free port).")] = 8080,
    device: DeviceOpt = "auto",
    allow_remote: Annotated[
        bool, typer.Option("--allow-remote", help="Allow a non-loopback --host. The protocol unpickles payloads: trusted networks only.")
    ] = False,
    log_every: Annotated[int, typer.Option("--log-every", help="Print a summary line (chunks/s, latency, Q) every N chunks; 0: only at the end.")] = 10,
    log_file: Annotated[
        Optional[Path], typer.Option("--log-file", help="Per-chunk JSONL log (default: data/serve/<time>-<critic>.jsonl).", show_default=False)
    ] = None,
    seed: Annotated[
        Optional[int], typer.Option("--seed", help="Seed of the sampler noise, reset for each client (default: fresh noise).", show_default=False)
    ] = None,
    fps: Annotated[int, typer.Option("--fps", help="Robot control rate; spaces the timestamps of the returned actions.")] = 15,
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
        typer.Option("--diagnose-unguided/--no-diagnose-unguided", help="Also score the unguided chunk from the same noise (Q before guidance)."),
    ] = True,
    data_dir: DataDirOpt = None,
) -> None:
    """Serve the frozen SmolVLA, guided by the critic, to lerobot's stock robot_client (any lerobot robot).

    Defaults: the newest critic under data/critics/, the policy recorded in that critic, 127.0.0.1:8080.
    Every chunk is logged (policy and guidance time, Q before and after guidance) to data/serve/. Stop with Ctrl-C.

    Example: [bold]qgf serve --beta 2[/bold]
    Example: [bold]qgf serve --no-critic --policy path/to/smolvla --port 9000[/bold]
    Robot side (unchanged lerobot): [bold]python -m lerobot.async_inference.robot_client --server_address=127.0.0.1:8080 --policy_type=smolvla --pretrained_name_or_path=qgf-served --actions_per_chunk=50 --robot.type=...[/bold]
    """
    import logging
    import signal
    import threading

    from rich.console import Console
    from rich.markup import escape

    from qgf_core.guidance import GuidanceConfig
    from qgf_core.serve import SERVED_POLICY, ServeConfig

    console = Console(stderr=True, highlight=False, soft_wrap=True)  # one line per message, even in a pipe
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
    config = ServeConfig(
        host=host, port=port, allow_remote=allow_remote, policy=policy, critic=None if no_critic else (critic or "latest"),
        guidance=guidance, device=device, fps=fps, log_every=log_every, log_path=log_file, data_dir=data_dir, noise_seed=seed,
    )
    from qgf_core.serve.configuration_serve import check_bind_address

    warning = check_bind_address(config.host, config.allow_remote)  # refuse before the slow loading
    with console.status("Loading policy and critic..."):
        from qgf_core.serve.server import start_server

        # lerobot's import configured the root logger to print every INFO line; the summary line replaces them.
        logging.getLogger().setLevel(logging.WARNING)
        running = start_server(config, say=lambda line: console.print(escape(line)))
    if warning:
        console.print(f"[bold yellow]Warning:[/bold yellow] {escape(warning)}")
    served = running.servicer.served()
    ident = served["policy"]
    what = f"policy {ident.get('name')} ({ident.get('fingerprint')})"
    if served["critic"]:
        what += f" guided by critic {served['critic']['name']} (beta {beta:g})"
    else:
        what += " unguided (--no-critic)"
    console.print(f"Serving {escape(what)}")
    console.print(f"Listening on {running.address}")
    console.print(f"Chunk log: {running.log_path}")
    console.print(
        f"Robot side: python -m lerobot.async_inference.robot_client --server_address={running.address} --policy_type=smolvla "
        f"--pretrained_name_or_path={SERVED_POLICY} --actions_per_chunk=50 --robot.type=..."
    )

    stop = threading.Event()
    previous = {sig: signal.signal(sig, lambda *_: stop.set()) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        while not stop.wait(0.5):
            pass
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        console.print("Stopping: finishing in-flight requests...")
        running.stop()
        console.print(f"Stopped. {escape(running.servicer.chunk_log.summary())}")
