"""Configuration of `qgf probe` (one dataclass, every field one line)."""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path

from qgf_core.errors import QGFError

AT_CHOICES = ("random", "start")


@dataclass
class ProbeConfig:
    """Which states are probed, how many chunks and rollouts per state, and how rollouts are run."""

    session: Path | None = None  # recorded simulator session (data/raw/<name>) whose episodes give the states; None: fresh episodes from `seed`
    states: int = 10  # states probed: state j comes from episode j (session episodes in order, or scene seed seed + j)
    chunks: int = 8  # N: candidate chunks drawn from the frozen sampler for each state's observation
    rollouts: int = 4  # K: rollouts per chunk (the chunk, then the frozen policy to the end of the episode)
    seed: int = 300000  # fresh episodes: episode j has scene and sampler seed seed + j (as `qgf record --seed`); also seeds chunk and rollout noise
    at: str = "random"  # which chunk boundary of an episode is the state: "random" (seeded, uniform over its chunk boundaries) or "start" (frame 0)
    replan_every: int = 50  # actions of each 50-step chunk executed before the next chunk, in every rollout (1..50)
    timeout_s: float | None = None  # seconds from the episode's first motion until a timeout; None: the session's, or 180 for fresh episodes
    policy: str | None = None  # SmolVLA checkpoint directory or hub id; None: the shipped simulator policy
    critic: Path | None = None  # critic directory; None reports the headroom only
    workers: int = 1  # processes (one per core is the most useful); each probes whole states
    device: str = "cpu"  # torch device of the policy and critic in every worker
    image_size: int = 64  # camera size of fresh episodes (a session's own size is used for its episodes)
    distractor: bool = False  # fresh episodes: place the tape-measure distractor (a session's own setting is used for its episodes)

    def __post_init__(self) -> None:
        if self.states < 1:
            raise QGFError(f"--states must be at least 1 (got {self.states}).")
        if self.chunks < 2:
            raise QGFError(f"--chunks must be at least 2 to compare chunks (got {self.chunks}).")
        if self.rollouts < 1:
            raise QGFError(f"--rollouts must be at least 1 (got {self.rollouts}).")
        if not 1 <= self.replan_every <= 50:
            raise QGFError(f"--replan-every must be between 1 and 50 actions of a 50-step chunk (got {self.replan_every}).")
        if self.timeout_s is not None and not self.timeout_s > 0:
            raise QGFError(f"--timeout-s must be positive (got {self.timeout_s:g}).")
        if self.at not in AT_CHOICES:
            raise QGFError(f"--at must be one of {', '.join(AT_CHOICES)} (got {self.at!r}).")
        if self.workers < 1:
            raise QGFError(f"--workers must be at least 1 (got {self.workers}).")

    def to_dict(self) -> dict:
        d = asdict(self)
        for key in ("session", "critic"):
            d[key] = None if d[key] is None else str(d[key])
        return d
