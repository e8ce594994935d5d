"""Outcome labels kept beside a dataset (`qgf_labels.json`), with the history of how each was set.

Recorded frames are never rewritten: a label is a separate small file. The simulator labels its
episodes at the end of each one (source "simulator"); an operator's label (source "operator")
overrides it and both stay in the history.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path

from qgf_core.errors import QGFError
from qgf_core.files import read_versioned_json, write_json_atomic
from qgf_core.rollouts.layout import LABELS_FILE, is_no_space, labels_path, no_space_error

LABELS_FORMAT = "qgf-labels"
LABELS_VERSION = 1
OUTCOMES = ("success", "failure", "timeout")  # a timeout is a failure, reported separately
SOURCES = ("simulator", "operator", "clock")


@dataclass
class Label:
    outcome: str  # success | failure | timeout
    source: str  # simulator | operator | clock
    set_at: str  # ISO-8601 UTC time the label was set
    history: list[dict] = field(default_factory=list)  # every earlier (outcome, source, set_at), oldest first

    @property
    def is_success(self) -> bool:
        return self.outcome == "success"


def check_outcome(outcome: str) -> str:
    value = outcome.strip().lower()
    if value not in OUTCOMES:
        raise QGFError(f"Unknown outcome {outcome!r}; use one of: {', '.join(OUTCOMES)}.")
    return value


def read_labels(dataset_dir: Path) -> dict[int, Label]:
    """Episode index -> its current label (episodes without a label are absent)."""
    path = labels_path(dataset_dir)
    if not Path(dataset_dir).exists():
        raise QGFError(f"Dataset directory {dataset_dir} does not exist.")
    if not path.exists():
        return {}
    raw = read_versioned_json(path, LABELS_FORMAT, LABELS_VERSION,
                              fix="restore it from a backup, or delete it and label the episodes again (`qgf label`)")
    try:
        return {int(k): Label(**v) for k, v in raw.get("episodes", {}).items()}
    except (TypeError, ValueError) as exc:
        raise QGFError(f"{path} does not hold qgf labels ({exc}); restore it from a backup, or delete it and label the episodes again.") from None


def write_labels(dataset_dir: Path, labels: dict[int, Label]) -> None:
    payload = {
        "format": LABELS_FORMAT,
        "version": LABELS_VERSION,
        "episodes": {str(k): vars(v) for k, v in sorted(labels.items())},
    }
    try:
        write_json_atomic(labels_path(dataset_dir), payload)
    except OSError as exc:
        if is_no_space(exc):
            raise no_space_error(Path(dataset_dir), exc, f"write {LABELS_FILE}") from None
        raise


def set_label(dataset_dir: Path, episode_index: int, outcome: str, source: str, *, known_episodes: int | None = None) -> Label:
    """Set one episode's outcome; the previous label moves into the history. Returns the new label."""
    outcome = check_outcome(outcome)
    if source not in SOURCES:
        raise QGFError(f"Unknown label source {source!r}; use one of: {', '.join(SOURCES)}.")
    if known_episodes is not None and not 0 <= episode_index < known_episodes:
        raise QGFError(f"Episode {episode_index} does not exist in {dataset_dir} (it has episodes 0-{known_episodes - 1}).")
    labels = read_labels(dataset_dir)
    now = datetime.now(timezone.utc).isoformat(timespec="seconds")
    old = labels.get(episode_index)
    history = []
    if old is not None:
        history = [*old.history, {"outcome": old.outcome, "source": old.source, "set_at": old.set_at}]
    label = Label(outcome=outcome, source=source, set_at=now, history=history)
    labels[episode_index] = label
    write_labels(dataset_dir, labels)
    return label
