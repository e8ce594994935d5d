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
    ("push", "push", "command"),
    ("report", "report", "command"),
    ("pair", "pair", "command"),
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


_OUTPUT_ERRNOS = ("ENOSPC", "EDQUOT", "EFBIG", "EIO")  # not EPIPE: `qgf report | head` is fine


def _is_stdout_failure(exc: BaseException) -> bool:
    """True for an OSError raised while writing standard output (`qgf report > /dev/full`, a closed pipe)."""
    import errno

    if not isinstance(exc, OSError) or exc.filename is not None or exc.errno not in {getattr(errno, n) for n in _OUTPUT_ERRNOS}:
        return False
    tb = exc.__traceback__
    while tb is not None:
        names = tb.tb_frame.f_locals
        # print()/click's echo hold stdout as `file`, rich's Console as `self.file`
        if any(v is sys.stdout for v in names.values()) or getattr(names.get("self"), "file", None) is sys.stdout:
            return True
        tb = tb.tb_next
    return False


def _stdout_failed(exc: OSError) -> None:
    """One sentence on stderr, exit 2; stdout is pointed at /dev/null so the interpreter's last flush stays quiet."""
    import os

    from rich.console import Console

    try:
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
    except (OSError, ValueError):
        pass
    reason = exc.strerror or type(exc).__name__
    Console(stderr=True, soft_wrap=True).print(
        f"[bold red]Error:[/bold red] Could not write the output to standard output ({reason}); send it to a file on a disk "
        "with space or to a program that reads it.", highlight=False)
    sys.exit(2)


def _flush_stdout() -> None:
    """Flush stdout inside `main`, so a failing last write is one sentence rather than the interpreter's 'Exception ignored'."""
    try:
        sys.stdout.flush()
    except OSError as exc:
        _stdout_failed(exc)
    except ValueError:  # closed
        pass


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
        _flush_stdout()
        raise
    except KeyboardInterrupt:  # outside typer's handling (e.g. while the command was being set up)
        _interrupted()
    except Exception as exc:  # noqa: BLE001 - the one place that turns errors into messages
        from qgf_cli.errors import friendly_message

        if _is_stdout_failure(exc) and not debug:
            _stdout_failed(exc)
        message = friendly_message(exc)
        if message is None or debug:
            raise
        from rich.console import Console

        Console(stderr=True, soft_wrap=True).print(f"[bold red]Error:[/bold red] {message}", highlight=False, markup=True)
        sys.exit(getattr(exc, "exit_code", 2))


if __name__ == "__main__":
    main()
