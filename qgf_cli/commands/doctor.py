"""`qgf doctor`: what is installed, which device, whether rendering and the hub work."""

from __future__ import annotations

import typer
from rich.console import Console
from rich.table import Table


def _probe_hub(timeout_s: float = 3.0) -> tuple[bool, str]:
    import os
    import urllib.request

    if os.environ.get("HF_HUB_OFFLINE", "").lower() in {"1", "true", "yes"}:
        return False, "offline (HF_HUB_OFFLINE is set); local checkpoints and the shipped policy still work"
    endpoint = os.environ.get("HF_ENDPOINT", "https://huggingface.co")
    try:
        urllib.request.urlopen(f"{endpoint}/api/models?limit=1", timeout=timeout_s)  # noqa: S310
        return True, f"reachable ({endpoint})"
    except Exception as exc:  # noqa: BLE001 - any failure means "not reachable"
        return False, f"not reachable ({type(exc).__name__}); local checkpoints and the shipped policy still work"


def command(
    check_hub: bool = typer.Option(True, "--hub/--no-hub", help="Probe whether the Hugging Face hub is reachable."),
) -> None:
    """Report versions, the torch device, offscreen rendering and hub access; exit 1 if something is missing.

    Example: [bold]qgf doctor[/bold]
    """
    import importlib.metadata as md
    import platform

    console = Console()
    table = Table(title="qgf doctor", show_lines=False)
    table.add_column("check")
    table.add_column("status")
    table.add_column("detail", overflow="fold")
    problems = 0

    def row(name: str, ok: bool | None, detail: str) -> None:
        nonlocal problems
        mark = {True: "[green]ok[/green]", False: "[red]missing[/red]", None: "[yellow]note[/yellow]"}[ok]
        if ok is False:
            problems += 1
        table.add_row(name, mark, detail)

    from qgf_core import __version__

    row("qgf", True, __version__)
    py_ok = platform.python_version_tuple()[:2] == ("3", "12")
    row("python", py_ok, platform.python_version() + ("" if py_ok else " (qgf needs Python 3.12)"))
    for dist in ("torch", "lerobot", "mujoco", "h5py", "transformers"):
        try:
            row(dist, True, md.version(dist))
        except md.PackageNotFoundError:
            row(dist, False, "not installed; run ./install.sh")

    try:
        import torch

        from qgf_core.device import resolve_device

        device = resolve_device("auto")
        detail = device
        if device.startswith("cuda"):
            detail += f" ({torch.cuda.get_device_name(0)}, {torch.cuda.device_count()} GPU)"
        else:
            detail += f" ({torch.get_num_threads()} threads)"
        row("torch device", True, detail)
    except Exception as exc:  # noqa: BLE001
        row("torch device", False, f"{type(exc).__name__}: {exc}")

    try:
        from qgf_core.sim.doctor import check_rendering

        result = check_rendering()
        row("offscreen rendering", bool(result["ok"]), f"{result['backend']}: {result['detail']}")
    except ImportError as exc:
        row("offscreen rendering", False, f"simulator unavailable ({exc})")

    try:
        from qgf_core.policy.loading import shipped_policy_dir

        path = shipped_policy_dir()
        row("shipped base policy", path.exists(), str(path) if path.exists() else "not installed with this copy of qgf")
    except ImportError as exc:
        row("shipped base policy", False, f"policy layer unavailable ({exc})")

    if check_hub:
        ok, detail = _probe_hub()
        row("hugging face hub", None, detail)

    console.print(table)
    if problems:
        console.print(f"[red]{problems} problem(s) found.[/red]")
        raise typer.Exit(1)
    console.print("[green]Everything qgf needs is in place.[/green]")
