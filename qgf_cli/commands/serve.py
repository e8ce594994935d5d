"""`qgf serve`: the frozen SmolVLA, guided by a critic, behind lerobot's async-inference gRPC protocol."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Optional

import typer

from qgf_cli.options import CriticOpt, DataDirOpt, DeviceOpt, guidance_options
from qgf_core.serve.configuration_serve import SERVED_POLICY, ServeConfig  # plain Python: the defaults below are its own

if TYPE_CHECKING:  # `@guidance_options` builds it; typer never sees this parameter
    from qgf_core.guidance.configuration_guidance import GuidanceConfig


@guidance_options
def command(
    critic: CriticOpt = None,  # None: --critic latest, or an exported folder's own critic
    no_critic: Annotated[bool, typer.Option("--no-critic", help="Serve the frozen policy unguided (the baseline), from the same server.")] = False,
    policy: Annotated[
        Optional[str],
        typer.Option(
            "--policy",
            help="SmolVLA checkpoint directory or hub id (default: the policy recorded in the critic; with --no-critic, the shipped policy), "
            "or a folder written by `qgf export` (its SmolVLA, critic and guidance; --critic, --beta and --seed typed here override it).",
            show_default=False,
        ),
    ] = None,
    host: Annotated[str, typer.Option("--host", help="Address to bind. Loopback by default; anything else needs --allow-remote.")] = ServeConfig.host,
    port: Annotated[int, typer.Option("--port", help="TCP port (8080 is what lerobot's robot_client expects by default; 0: any free port).")] = ServeConfig.port,
    device: DeviceOpt = ServeConfig.device,
    allow_remote: Annotated[
        bool, typer.Option("--allow-remote", help="Allow a non-loopback --host. The protocol has no authentication: trusted networks only.")
    ] = False,
    log_every: Annotated[int, typer.Option("--log-every", help="Print a summary line (chunks/s, latency, Q) every N chunks; 0: only at the end.")] = ServeConfig.log_every,
    log_file: Annotated[
        Optional[Path], typer.Option("--log-file", help="Per-chunk JSONL log (default: data/serve/<time>-<critic>.jsonl).", show_default=False)
    ] = None,
    seed: Annotated[
        Optional[int], typer.Option("--seed", help="Seed of the sampler noise, reset for each client (default: fresh noise).", show_default=False)
    ] = None,
    fps: Annotated[int, typer.Option("--fps", help="Robot control rate; spaces the timestamps of the returned actions.")] = ServeConfig.fps,
    guidance: GuidanceConfig | None = None,
    data_dir: DataDirOpt = None,
) -> None:
    """Serve the frozen SmolVLA, guided by the critic, to lerobot's stock robot_client (any lerobot robot).

    Defaults: the newest critic under data/critics/, the policy recorded in that critic, 127.0.0.1:8080.
    Every chunk is logged (policy and guidance time, Q before and after guidance) to data/serve/. Stop with Ctrl-C.

    Example: [bold]qgf serve[/bold]   (the newest critic, or the shipped one, at its own measured beta)
    Example: [bold]qgf serve --beta 2[/bold]   (the paper's beta)
    Example: [bold]qgf serve --no-critic --policy path/to/smolvla --port 9000[/bold]
    Example: [bold]qgf serve --policy data/policies/guided-hub[/bold]   (a `qgf export` folder, as downloaded from the hub)
    Robot side (unchanged lerobot): [bold]python -m lerobot.async_inference.robot_client --server_address=127.0.0.1:8080 --policy_type=smolvla --pretrained_name_or_path=qgf-served --actions_per_chunk=50 --robot.type=...[/bold]
    """
    import logging
    import signal
    import threading

    from rich.console import Console
    from rich.markup import escape

    console = Console(stderr=True, highlight=False, soft_wrap=True)  # one line per message, even in a pipe
    critic_dir = None
    folder = None
    if policy is not None:
        from qgf_core.lerobot_policy.export import read_policy_folder

        folder = read_policy_folder(policy)
    if folder is not None:  # an exported folder: its parts and guidance, unless typed here
        console.print(escape(f"Policy folder {policy} (written by `qgf export`): SmolVLA {folder['smolvla'] or 'the shipped one'}, "
                             f"critic {folder['critic'] or 'none'}."))
        policy, seed = folder["smolvla"], seed if seed is not None else folder["noise_seed"]
        if critic is None and folder["critic"] is None:
            no_critic = True
        if not no_critic and critic is None:
            from dataclasses import replace

            from qgf_core.paths import resolve_critic

            beta_given = getattr(guidance, "beta_given", True)
            critic_dir = resolve_critic(str(folder["critic"]), data_dir)
            guidance = replace(folder["guidance"], beta=guidance.beta) if beta_given else folder["guidance"]
            why = "--beta as given, the rest the folder's" if beta_given else "the folder's own guidance (config.json; --beta overrides)"
            console.print(escape(f"Critic {critic_dir} (the folder's), beta {guidance.beta:g}: {why}."))
    if not no_critic and critic_dir is None:
        from qgf_core.critic.artifact import guidance_for
        from qgf_core.paths import resolve_critic

        critic_dir = resolve_critic(critic or "latest", data_dir, say=lambda text: console.print(escape(text)))
        guidance, why = guidance_for(critic_dir, guidance, getattr(guidance, "beta_given", True))
        console.print(escape(f"Critic {critic_dir} ({'--critic ' + critic if critic else 'the default, --critic latest'}), beta {guidance.beta:g}: {why}."))
    beta = guidance.beta
    config = ServeConfig(
        host=host, port=port, allow_remote=allow_remote, policy=policy, critic=None if no_critic else str(critic_dir),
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
        from qgf_core.critic.artifact import critic_label

        what += f" guided by {critic_label(critic_dir)} ({served['critic']['fingerprint']}, beta {beta:g})"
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
    log = running.servicer.chunk_log
    if log.lost_lines:  # every chunk was served; the log that records them is incomplete
        from qgf_core.errors import QGFError

        raise QGFError(f"{log.lost_lines} line(s) of the chunk log {log.path} could not be written ({log.write_error}); the log is incomplete.")
