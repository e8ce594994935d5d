"""The episode loop of `qgf record`, the same on the simulator and on a robot.

Per episode, top to bottom:
  1. reset the scene with the episode seed (session seed + episode index) and reseed the source;
  2. ask the source for a chunk, execute its first `replan_every` actions, then ask again;
  3. record every frame: both images, the state, the executed action, and on frames where a chunk
     was produced the sampler's normalized chunk with its flag and guidance diagnostics;
  4. stop at success / failure (simulator or operator) or at the timeout: `timeout_s` from the first
     motion, i.e. the first action of the first chunk (the paper's clock);
  5. save the episode (dataset finalized on disk), label it, append it to `qgf_session.json`.
Everything of an episode is written only after it ends, so Ctrl-C or a kill loses at most the
episode in progress and leaves the dataset readable.
"""

from __future__ import annotations

import contextlib
import math
import signal
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterator, Protocol

import numpy as np

from qgf_core.errors import QGFError
from qgf_core.rollouts.dataset import FPS, rollout_frame
from qgf_core.files import write_json_atomic
from qgf_core.rollouts.labels import set_label
from qgf_core.rollouts.session import EpisodeRecord, Session, write_session
from qgf_core.rollouts.sources import ChunkOutput, ChunkSource
from qgf_core.sim.configuration_sim import TASK

GUIDANCE_LOG = "qgf_guidance.json"  # per-chunk guidance diagnostics beside the dataset


@dataclass
class RecordConfig:
    """How episodes are run (what the session stores comes from `Session`)."""

    episodes: int = 10  # episodes to record in this run (appended after any existing ones)
    seed: int = 0  # session seed: episode i is reset with seed + i, and its sampler noise too
    replan_every: int = 50  # actions of each 50-step chunk executed before asking for the next (1..50)
    timeout_s: float = 180.0  # the paper's clock: seconds from the first motion until a timeout
    fps: int = FPS  # control rate (frames per second)
    task: str = TASK  # language instruction given to the policy
    scene_repeats: int = 1  # simulator: K episodes in a row share a scene, each with its own sampler noise
    workers: int = 1  # simulator: episodes run in this many processes, written in episode order

    def __post_init__(self) -> None:
        if self.scene_repeats < 1:
            raise QGFError(f"--scene-repeats must be at least 1 (got {self.scene_repeats}).")
        if self.workers < 1:
            raise QGFError(f"--workers must be at least 1 (got {self.workers}).")
        if self.episodes < 1:
            raise QGFError(f"--episodes must be at least 1 (got {self.episodes}).")
        if not 1 <= self.replan_every <= 50:
            raise QGFError(f"--replan-every must be between 1 and 50 actions of a 50-step chunk (got {self.replan_every}).")
        # NaN passed `<= 0` and crashed the simulator's step count; 1e-9 gave a one-step "timeout" episode.
        if not (isinstance(self.timeout_s, (int, float)) and math.isfinite(self.timeout_s) and self.timeout_s >= 1 / self.fps):
            raise QGFError(f"--timeout-s must be a finite number of seconds, at least one control step (1/{self.fps} s); got {self.timeout_s:g}.")


class Embodiment(Protocol):
    """What the loop drives: the simulator (`SimEmbodiment`) or a lerobot robot (`rollouts.robot`)."""

    source: str  # "sim" or "robot" (stored in the session)
    label_source: str  # who decides outcomes: "simulator" or "operator"
    episode_index: int  # index of the episode being recorded (set by the loop, shown to the operator)

    def reset(self, seed: int) -> dict[str, Any]: ...  # policy-keyed observation of the new episode
    def step(self, action: np.ndarray) -> tuple[dict[str, Any], str | None]: ...  # next observation, outcome if decided
    def clock(self) -> float: ...  # seconds on the episode's clock (sim time or wall time)
    def stop_requested(self, elapsed_s: float) -> bool: ...  # the operator ended the episode early
    def final_outcome(self, outcome: str | None, steps: int) -> tuple[str, str]: ...  # (outcome, label source)


@dataclass
class EpisodeResult:
    outcome: str  # success | failure | timeout
    label_source: str  # simulator | operator | clock
    steps: int  # frames recorded
    duration_s: float  # seconds on the clock from the first motion to the end
    first_motion_frame: int  # frame at which the clock started
    chunk_frames: list[int] = field(default_factory=list)  # frames where a chunk was produced
    diagnostics: list[dict] = field(default_factory=list)  # per chunk: frame_index + guidance diagnostics
    wall_s: float = 0.0  # wall time of the episode (recording included, saving excluded)


def episode_seed(session_seed: int, episode_index: int, scene_repeats: int = 1) -> int:
    """The scene seed of an episode. Seeds are consecutive, so the same --seed gives the same scenes
    across conditions (paired episodes); with scene_repeats K, K episodes in a row share one scene."""
    return int(session_seed) + int(episode_index) // max(1, int(scene_repeats))


def noise_seed(session_seed: int, episode_index: int) -> int:
    """The sampler-noise seed of an episode: seed + index, so repeated scenes still get their own noise
    (and with one episode per scene it equals the scene seed, as sessions before scene repeats had)."""
    return int(session_seed) + int(episode_index)


def policy_observation(pixels: dict[str, np.ndarray], state: np.ndarray) -> dict[str, Any]:
    obs = {f"observation.images.{name}": np.ascontiguousarray(image) for name, image in pixels.items()}
    obs["observation.state"] = np.asarray(state, dtype=np.float32)
    return obs


class SimEmbodiment:
    """The built-in simulator: it decides success / failure and its clock is simulated time."""

    source = "sim"
    label_source = "simulator"

    def __init__(self, env):
        self.env = env
        self.episode_index = 0
        self.fps = env.config.fps

    def reset(self, seed: int) -> dict[str, Any]:
        obs, _ = self.env.reset(seed=seed)
        return policy_observation(obs["pixels"], obs["agent_pos"])

    def step(self, action: np.ndarray) -> tuple[dict[str, Any], str | None]:
        obs, _, _, _, info = self.env.step(action)
        return policy_observation(obs["pixels"], obs["agent_pos"]), info["outcome"]

    def clock(self) -> float:
        return self.env.steps / self.fps  # the first step is the first motion

    def stop_requested(self, elapsed_s: float) -> bool:
        return False

    def final_outcome(self, outcome: str | None, steps: int) -> tuple[str, str]:
        return outcome or "timeout", "simulator"

    def close(self) -> None:
        self.env.close()


def run_episode(embodiment: Embodiment, source: ChunkSource, writer, *, seed: int, config: RecordConfig,
                on_frame: Callable[[int, float], None] | None = None, noise: int | None = None) -> EpisodeResult:
    """One episode into the writer's buffer (not saved yet). See the module docstring for the steps.

    seed: the scene seed; noise: the sampler-noise seed (default: the scene seed).
    """
    started = time.perf_counter()
    observation = embodiment.reset(seed)
    start_episode = getattr(source, "start_episode", None)
    if start_episode is not None:
        start_episode(seed if noise is None else noise)
    queue: list[np.ndarray] = []
    result = EpisodeResult(outcome="timeout", label_source="clock", steps=0, duration_s=0.0, first_motion_frame=0)
    clock_start: float | None = None
    outcome: str | None = None
    frame = 0
    while True:
        chunk: ChunkOutput | None = None
        if not queue:
            chunk = source.next_chunk(observation, config.task)
            queue = list(np.asarray(chunk.actions, dtype=np.float32)[: config.replan_every])
            result.chunk_frames.append(frame)
            if chunk.diagnostics:
                result.diagnostics.append({"frame_index": frame, **chunk.diagnostics})
        action = queue.pop(0)
        writer.add_frame(rollout_frame(observation, action, chunk, config.task))
        if clock_start is None:  # the first action of the first chunk: the robot starts to move
            clock_start = embodiment.clock()
            result.first_motion_frame = frame
        observation, outcome = embodiment.step(action)
        frame += 1
        if on_frame is not None and frame % config.fps == 0:  # about once per second of episode
            on_frame(frame, time.perf_counter() - started)
        elapsed = embodiment.clock() - clock_start
        if outcome is not None:
            break
        if elapsed >= config.timeout_s:
            outcome = "timeout"
            break
        if embodiment.stop_requested(elapsed):
            break
    result.steps = frame
    result.duration_s = float(elapsed)
    if outcome == "timeout" and embodiment.label_source != "simulator":
        result.outcome, result.label_source = "timeout", "clock"
    else:
        result.outcome, result.label_source = embodiment.final_outcome(outcome, frame)
    result.wall_s = time.perf_counter() - started
    return result


@contextlib.contextmanager
def deferred_interrupts() -> Iterator[None]:
    """Hold Ctrl-C / SIGTERM while an episode is being written; raise KeyboardInterrupt afterwards."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    received: list[int] = []
    previous = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM)}
    for sig in previous:
        signal.signal(sig, lambda signum, _frame: received.append(signum))
    try:
        yield
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        if received:
            raise KeyboardInterrupt


@contextlib.contextmanager
def sigterm_as_interrupt() -> Iterator[None]:
    """`kill PID` stops a recording like Ctrl-C: the episode in progress is dropped, the rest kept."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def _raise(signum, _frame):
        raise KeyboardInterrupt

    previous = signal.signal(signal.SIGTERM, _raise)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def _append_diagnostics(root: Path, episode_index: int, diagnostics: list[dict]) -> None:
    import json

    path = Path(root) / GUIDANCE_LOG
    payload = {"format": "qgf-guidance-log", "version": 1, "episodes": {}}
    if path.exists():
        payload = json.loads(path.read_text())
    payload["episodes"][str(episode_index)] = diagnostics
    write_json_atomic(path, payload)


def save_episode(root: Path, writer, session: Session, result: EpisodeResult, seed: int | None) -> EpisodeRecord:
    """Dataset first (finalized), then the label, then the session: each step leaves readable files."""
    with deferred_interrupts():
        episode_index = writer.save_episode()
        set_label(root, episode_index, result.outcome, result.label_source)
        if result.diagnostics:
            _append_diagnostics(root, episode_index, result.diagnostics)
        record = EpisodeRecord(
            episode_index=episode_index,
            seed=seed,
            sim_outcome=result.outcome if result.label_source in ("simulator", "clock") else None,
            duration_s=round(result.duration_s, 4),
            steps=result.steps,
            first_motion_frame=result.first_motion_frame,
        )
        session.episodes.append(record)
        write_session(root, session)
        publish = getattr(writer, "publish_first_episode", None)  # a staged new recording takes its name now
        if publish is not None:
            publish()
    return record


@dataclass
class SessionProgress:
    """Figures the progress bar shows."""

    done: int = 0
    successes: int = 0
    steps: int = 0
    wall_s: float = 0.0
    results: list[EpisodeResult] = field(default_factory=list)

    @property
    def steps_per_s(self) -> float:
        return self.steps / self.wall_s if self.wall_s > 0 else 0.0


def record_session(
    embodiment: Embodiment,
    source: ChunkSource,
    writer,
    session: Session,
    config: RecordConfig,
    on_episode: Callable[[SessionProgress], None] | None = None,
    on_frame: Callable[[SessionProgress, int, float], None] | None = None,
    episode_factory: Callable[[], tuple[Embodiment, ChunkSource]] | None = None,
) -> SessionProgress:
    """Record `config.episodes` episodes after those already in the dataset; returns the figures.

    With `config.workers > 1` and an `episode_factory` (a picklable callable that builds an
    (embodiment, source) pair in a fresh process), episodes run in parallel worker processes; they
    are seeded like the serial loop and written in episode order, so the dataset is the same.
    """
    figures = SessionProgress()

    def finished(result: EpisodeResult, seed: int | None) -> None:
        save_episode(writer.root, writer, session, result, seed)  # writer.root: staged until the first episode
        figures.done += 1
        figures.successes += result.outcome == "success"
        figures.steps += result.steps
        figures.wall_s += result.wall_s
        figures.results.append(result)
        if on_episode is not None:
            on_episode(figures)

    with sigterm_as_interrupt():
        if config.workers > 1 and episode_factory is not None:
            from qgf_core.rollouts.parallel import record_parallel

            record_parallel(writer, config, episode_factory, finished)
            return figures
        for _ in range(config.episodes):
            index = writer.num_episodes
            embodiment.episode_index = index
            scene = episode_seed(config.seed, index, config.scene_repeats)
            try:
                live = None if on_frame is None else (lambda frames, wall: on_frame(figures, frames, wall))
                result = run_episode(embodiment, source, writer, seed=scene, config=config, on_frame=live,
                                     noise=noise_seed(config.seed, index))
            except BaseException:
                writer.discard_episode()  # the episode in progress is dropped; saved ones stay
                raise
            finished(result, scene if embodiment.source == "sim" else None)
    return figures
