"""`qgf label`: show and set the outcome of each recorded episode (labels live beside the dataset)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

SHORTCUTS = {"s": "success", "f": "failure", "t": "timeout"}


def _episode_rows(dataset: Path) -> list[dict]:
    """Index, duration, outcome and how it was set, for every complete episode of the dataset.

    Reads a torn recording too (an interrupted `qgf record`): its incomplete last episode is left out
    of the table, and the consistency check below the table says so.
    """
    from qgf_core.errors import QGFError
    from qgf_core.rollouts.dataset import read_info
    from qgf_core.rollouts.labels import read_labels
    from qgf_core.rollouts.layout import INFO_BACKUP
    from qgf_core.rollouts.recovery import scan_recording
    from qgf_core.rollouts.session import read_session

    if not (Path(dataset) / INFO_BACKUP).exists():
        read_info(dataset)  # one sentence when it does not exist or is not a LeRobotDataset
    scan = scan_recording(dataset)
    lengths = [scan.rows[i].length for i in range(scan.complete)]
    labels = read_labels(dataset)
    try:
        session = read_session(dataset)
        records = {e.episode_index: e for e in session.episodes}
        fps = session.fps
    except QGFError:  # a LeRobotDataset not recorded by qgf: durations from the frame count
        records, fps = {}, 15
    rows = []
    for index, length in enumerate(lengths):
        record = records.get(index)
        label = labels.get(index)
        duration = record.duration_s if record is not None and record.duration_s is not None else length / fps
        rows.append({
            "index": index, "frames": length, "duration_s": duration,
            "outcome": label.outcome if label else None, "source": label.source if label else None,
            "set_at": label.set_at if label else None, "changes": len(label.history) if label else 0,
        })
    return rows


def _table(dataset: Path, rows: list[dict]):
    from rich.table import Table

    table = Table(title=f"{dataset}  ({len(rows)} episodes)")
    for column in ("episode", "frames", "seconds", "outcome", "set by", "set at (UTC)", "changes"):
        table.add_column(column, justify="right" if column in ("episode", "frames", "seconds", "changes") else "left", no_wrap=True)
    colour = {"success": "green", "failure": "red", "timeout": "yellow"}
    for r in rows:
        outcome = r["outcome"] or "-"
        table.add_row(
            str(r["index"]), str(r["frames"]), f"{r['duration_s']:.1f}",
            f"[{colour.get(outcome, 'dim')}]{outcome}[/]", r["source"] or "-", (r["set_at"] or "-")[:16].replace("T", " "), str(r["changes"]),
        )
    return table


def _interactive(dataset: Path, console) -> None:
    """Ask for episode / outcome pairs until the operator enters an empty episode."""
    from qgf_core.errors import QGFError
    from qgf_core.rollouts.labels import check_outcome, set_label

    while True:
        rows = _episode_rows(dataset)
        console.print(_table(dataset, rows))
        answer = typer.prompt("Episode to label (empty to finish)", default="", show_default=False).strip()
        if not answer:
            return
        try:
            index = int(answer)
            outcome = typer.prompt("Outcome [s]uccess / [f]ailure / [t]imeout").strip().lower()
            outcome = check_outcome(SHORTCUTS.get(outcome, outcome))
            label = set_label(dataset, index, outcome, "operator", known_episodes=len(rows))
        except ValueError:
            console.print(f"[red]{answer!r} is not an episode number.[/red]")
            continue
        except QGFError as exc:  # a typo should not end the session
            console.print(f"[red]{exc}[/red]")
            continue
        console.print(f"Episode {index}: [bold]{label.outcome}[/bold] (set by operator)")


def command(
    dataset: Annotated[Path, typer.Argument(help="A dataset directory written by `qgf record` (data/raw/<name>).", show_default=False)],
    episode: Annotated[Optional[int], typer.Option("--episode", "-e", help="Episode index to label (with --outcome).", show_default=False)] = None,
    outcome: Annotated[Optional[str], typer.Option("--outcome", "-o", help="success, failure or timeout (with --episode).", show_default=False)] = None,
    list_only: Annotated[bool, typer.Option("--list", help="Print the table of episodes and their outcomes and check that the dataset, labels and session agree; change nothing.")] = False,
    repair: Annotated[bool, typer.Option("--repair", help="Roll an interrupted recording back to its last complete episode so every file agrees, then print the table.")] = False,
) -> None:
    """Show each episode's outcome and how it was set; set outcomes by hand.

    Simulator episodes arrive labelled by the simulator; a label set here is recorded as the
    operator's and overrides it, and every earlier label stays in the history
    (`qgf_labels.json` beside the dataset). Recorded frames are never rewritten.
    Without options the table is shown and you are asked for episodes and outcomes.

    Example: qgf label data/raw/baseline-20250101-120000 --episode 3 --outcome failure

    Example: qgf label data/raw/baseline-20250101-120000 --list

    `--list` ends with one line saying whether meta/info.json, the episode metadata, qgf_session.json
    and qgf_labels.json agree; `--repair` (and any labelling) first rolls back an episode that an
    interrupted `qgf record` left half-saved.
    """
    from rich.console import Console
    from rich.markup import escape

    from qgf_core.errors import QGFError
    from qgf_core.rollouts.dataset import read_info
    from qgf_core.rollouts.labels import check_outcome, set_label
    from qgf_core.rollouts.recovery import check_consistency, recover_recording

    console = Console()
    if (episode is None) != (outcome is None):
        raise QGFError("Pass --episode N and --outcome success|failure|timeout together (or neither, to label interactively).")
    if list_only and (episode is not None or repair):
        raise QGFError("--list only prints the table; leave out --episode/--outcome/--repair, or --list.")
    if not list_only:  # any change to the labels starts from a recording whose files agree
        if not Path(dataset).is_dir():
            read_info(dataset)  # says that it does not exist
        report = recover_recording(dataset)
        if report.busy:
            raise QGFError(f"{dataset} is being recorded right now; label it once `qgf record` has finished.")
        for line in report.lines():
            console.print(escape(line))
    rows = _episode_rows(dataset)  # also checks that the dataset exists and is a LeRobotDataset
    if list_only or repair:
        console.print(_table(dataset, rows))
        check = check_consistency(dataset)
        for line in check.lines():
            console.print(escape(line), style=None if check.ok else "red", soft_wrap=True)
        return
    if episode is not None:
        value = check_outcome(SHORTCUTS.get(outcome.strip().lower(), outcome))
        label = set_label(dataset, episode, value, "operator", known_episodes=len(rows))
        previous = label.history[-1] if label.history else None
        was = f" (was {previous['outcome']}, set by {previous['source']})" if previous else ""
        console.print(f"Episode {episode} of {dataset}: [bold]{label.outcome}[/bold], set by operator{was}.")
        return
    _interactive(dataset, console)
