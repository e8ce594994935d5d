"""`qgf_session.json`: what a recording session was (condition, policy, critic, beta, seed) and its episodes.

Written by `qgf record` after every finished episode, read by `label`, `align` and `report`.
See docs/architecture.md for the fields.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from qgf_core.errors import QGFError
from qgf_core.files import write_json_atomic

SESSION_FILE = "qgf_session.json"
SESSION_FORMAT = "qgf-session"
SESSION_VERSION = 1


@dataclass
class EpisodeRecord:
    episode_index: int  # index inside the LeRobotDataset
    seed: int | None = None  # simulator seed of the episode (None on a real robot)
    sim_outcome: str | None = None  # outcome decided by the simulator / clock, None if the operator decides
    duration_s: float | None = None  # seconds from the first motion to the end (the paper's clock)
    steps: int = 0  # control steps recorded
    first_motion_frame: int = 0  # frame at which the clock started


@dataclass
class Session:
    condition: str  # free-text tag, e.g. baseline, qgf-beta2, tape-distractor
    policy: dict[str, Any]  # policy identity (name, path, fingerprint)
    critic: dict[str, Any] | None = None  # critic identity or None for the frozen baseline
    beta: float | None = None  # guidance strength (None when unguided)
    guidance: dict[str, Any] | None = None  # GuidanceConfig as a dict
    seed: int = 0  # session seed; episode seeds derive from it
    replan_every: int = 50  # actions executed per chunk before asking for the next
    timeout_s: float = 180.0  # the paper's clock: seconds from the first motion
    fps: int = 15  # control rate
    source: str = "sim"  # "sim" or "robot"
    distractor: bool = False  # simulator tape-measure distractor
    extra: dict[str, Any] = field(default_factory=dict)  # anything else worth keeping (server address, robot type)
    qgf_version: str = ""  # version that wrote the session
    episodes: list[EpisodeRecord] = field(default_factory=list)

    def to_dict(self) -> dict:
        d = asdict(self)
        return {"format": SESSION_FORMAT, "version": SESSION_VERSION, **d}


def session_path(dataset_dir: Path) -> Path:
    return Path(dataset_dir) / SESSION_FILE


def read_session(dataset_dir: Path) -> Session:
    path = session_path(dataset_dir)
    if not Path(dataset_dir).exists():
        raise QGFError(f"Dataset directory {dataset_dir} does not exist.")
    if not path.exists():
        raise QGFError(
            f"{dataset_dir} has no {SESSION_FILE}: it was not recorded by `qgf record` (pass --condition/--policy where "
            f"supported), or its recording was interrupted before the first episode (then `qgf record --out {dataset_dir}` starts it afresh)."
        )
    try:
        raw = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise QGFError(f"{path} is not valid JSON ({exc.msg} at line {exc.lineno}).") from None
    if raw.get("format") != SESSION_FORMAT:
        raise QGFError(f"{path} is not a qgf session file.")
    if raw.get("version") != SESSION_VERSION:
        raise QGFError(f"{path} has session version {raw.get('version')}, this qgf reads {SESSION_VERSION}; upgrade qgf.")
    raw = {k: v for k, v in raw.items() if k not in ("format", "version")}
    episodes = [EpisodeRecord(**e) for e in raw.pop("episodes", [])]
    return Session(**raw, episodes=episodes)


def write_session(dataset_dir: Path, session: Session) -> None:
    from qgf_core.rollouts.recovery import is_no_space, no_space_error

    try:
        write_json_atomic(session_path(dataset_dir), session.to_dict())
    except OSError as exc:
        if is_no_space(exc):
            raise no_space_error(Path(dataset_dir), exc, f"write {SESSION_FILE}") from None
        raise
