"""The `qgf` typer app: registers one small module per command and turns known errors into one line.

Command modules import only typer/rich at module level; torch, lerobot and mujoco are imported inside
the command functions, so `qgf --help` and `qgf --version` stay fast.
"""

from __future__ import annotations

import importlib
import importlib.util
import sys

import typer

from qgf_core import __version__

app = typer.Typer(
    name="qgf",
    help="Guided Action Flow: make a frozen SmolVLA policy better with an offline IQL critic, without fine-tuning it.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
    rich_markup_mode="rich",
)

# (command name, module under qgf_cli.commands, kind): "command" modules expose `command`,
# "group" modules expose `app` (a typer sub-app). Order is the lifecycle order shown in --help.
COMMANDS: list[tuple[str, str, str]] = [
    ("record", "record", "command"),
    ("label", "label", "command"),
    ("align", "align", "command"),
    ("extract", "extract", "command"),
    ("train", "train", "command"),
    ("serve", "serve", "command"),
    ("export", "export", "command"),
    ("report", "report", "command"),
    ("probe", "probe", "command"),
    ("critics", "critics", "command"),
    ("demo", "demo", "command"),
    ("doctor", "doctor", "command"),
    ("sim", "sim", "group"),
]


def _version_callback(value: bool) -> None:
    if value:
        typer.echo(f"qgf {__version__}")
        raise typer.Exit()


@app.callback()
def _root(
    version: bool = typer.Option(False, "--version", callback=_version_callback, is_eager=True, help="Print the version and exit."),
    debug: bool = typer.Option(False, "--debug", help="Show full tracebacks instead of one-line errors."),
) -> None:
    """Guided Action Flow for a frozen lerobot SmolVLA.

    The lifecycle: record -> label -> align -> extract -> train -> serve / record --critic -> report.
    `qgf demo` runs all of it on the built-in simulator.
    """


def _register() -> None:
    for name, module, kind in COMMANDS:
        modname = f"qgf_cli.commands.{module}"
        if importlib.util.find_spec(modname) is None:  # not written yet
            continue
        mod = importlib.import_module(modname)
        if kind == "group":
            if name == "sim":  # the base-policy trainer lives with its own module but reads as `qgf sim train-base`
                from qgf_cli.commands import base_policy

                mod.app.command("train-base")(base_policy.command)
            app.add_typer(mod.app, name=name)
        else:
            app.command(name)(mod.command)


_register()

from qgf_cli import help as _help  # noqa: E402  (after the commands are registered: it reflows their docstrings)

_help.install(app)


def _caused_by_interrupt(exc: BaseException) -> bool:
    seen = set()
    while exc is not None and id(exc) not in seen:
        if isinstance(exc, KeyboardInterrupt):
            return True
        seen.add(id(exc))
        exc = exc.__cause__ or exc.__context__
    return False


def _interrupted() -> None:
    """Ctrl-C: one line saying what is on disk (commands add to `errors.FINISHED_WORK`), exit 130."""
    from rich.console import Console
    from rich.markup import escape

    from qgf_cli.errors import FINISHED_WORK

    kept = "; ".join(FINISHED_WORK) or "everything written before the interrupt (the step in progress was not saved)"
    Console(stderr=True, soft_wrap=True).print(f"[yellow]Interrupted; finished work kept: {escape(kept)}.[/yellow]", highlight=False)
    sys.exit(130)


def main() -> None:
    """Console entry point: known errors become one red sentence and exit code 2."""
    import os

    debug = "--debug" in sys.argv
    # lerobot saves episodes through `datasets`, whose per-episode "Map" bars would bury our progress bars.
    os.environ.setdefault("HF_DATASETS_DISABLE_PROGRESS_BARS", "1")
    import warnings

    warnings.filterwarnings("ignore", message="Cannot enable progress bars")  # lerobot asks; the variable wins
    try:
        app()
    except SystemExit as exc:
        # typer turns Ctrl-C inside a command into a silent `Exit(130)` (inside a prompt, click's
        # "Aborted." and exit 1): say what was kept, and exit 130 either way.
        if exc.code in (1, 130) and _caused_by_interrupt(exc):
            _interrupted()
        raise
    except KeyboardInterrupt:  # outside typer's handling (e.g. while the command was being set up)
        _interrupted()
    except Exception as exc:  # noqa: BLE001 - the one place that turns errors into messages
        from qgf_cli.errors import friendly_message

        message = friendly_message(exc)
        if message is None or debug:
            raise
        from rich.console import Console

        Console(stderr=True, soft_wrap=True).print(f"[bold red]Error:[/bold red] {message}", highlight=False, markup=True)
        sys.exit(getattr(exc, "exit_code", 2))


if __name__ == "__main__":
    main()
