"""`qgf_session.json`: what a recording session was (condition, policy, critic, beta, seed) and its episodes.

Written by `qgf record` after every finished episode, read by `label`, `align` and `report`.
See docs/architecture.md for the fields.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from qgf_core.errors import QGFError
from qgf_core.files import read_versioned_json, write_json_atomic
from qgf_core.rollouts.layout import SESSION_FILE, is_no_space, no_space_error, session_path

SESSION_FORMAT = "qgf-session"
SESSION_VERSION = 1


@dataclass
class EpisodeRecord:
    episode_index: int  # index inside the LeRobotDataset
    seed: int | None = None  # simulator seed of the episode (None on a real robot)
    sim_outcome: str | None = None  # outcome decided by the simulator / clock, None if the operator decides
    duration_s: float | None = None  # seconds from the first motion to the end (the paper's clock)
    steps: int = 0  # control steps the episode ran (frames stored too, unless the session stores decisions only)
    first_motion_frame: int = 0  # frame at which the clock started
    frames: int | None = None  # frames stored in the dataset when fewer than `steps` (decision frames only); None: steps

    @property
    def stored_frames(self) -> int:
        """Frames this episode holds in the dataset."""
        return self.steps if self.frames is None else self.frames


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
    frames: str = "all"  # "all": every control step is a dataset frame; "decisions": only steps where a chunk was produced
    extra: dict[str, Any] = field(default_factory=dict)  # anything else worth keeping (server address, robot type)
    qgf_version: str = ""  # version that wrote the session
    episodes: list[EpisodeRecord] = field(default_factory=list)

    def to_dict(self) -> dict:
        d = asdict(self)
        return {"format": SESSION_FORMAT, "version": SESSION_VERSION, **d}


def read_session(dataset_dir: Path) -> Session:
    path = session_path(dataset_dir)
    if not Path(dataset_dir).exists():
        raise QGFError(f"Dataset directory {dataset_dir} does not exist.")
    if not path.exists():
        raise QGFError(
            f"{dataset_dir} has no {SESSION_FILE}: it was not recorded by `qgf record` (pass --condition/--policy where "
            f"supported), or its recording was interrupted before the first episode (then `qgf record --out {dataset_dir}` starts it afresh)."
        )
    raw = read_versioned_json(path, SESSION_FORMAT, SESSION_VERSION,
                              fix=f"it cannot be repaired by qgf; record the session again, or restore {SESSION_FILE} from a backup")
    raw = {k: v for k, v in raw.items() if k not in ("format", "version")}
    try:
        episodes = [EpisodeRecord(**e) for e in raw.pop("episodes", [])]
        return Session(**raw, episodes=episodes)
    except TypeError as exc:  # a field this qgf does not know, or a missing one
        raise QGFError(f"{path} does not have the fields of a qgf session ({exc}); it was written by another qgf version or edited by hand.") from None


def write_session(dataset_dir: Path, session: Session) -> None:
    try:
        write_json_atomic(session_path(dataset_dir), session.to_dict())
    except OSError as exc:
        if is_no_space(exc):
            raise no_space_error(Path(dataset_dir), exc, f"write {SESSION_FILE}") from None
        raise
