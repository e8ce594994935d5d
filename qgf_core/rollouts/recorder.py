"""The episode loop of `qgf record`, the same on the simulator and on a robot.

Per episode, top to bottom:
  1. reset the scene with the episode seed (session seed + episode index) and reseed the source;
  2. ask the source for a chunk, execute its first `replan_every` actions, then ask again;
  3. record every frame (`frames="all"`): both images, the state, the executed action, and on frames
     where a chunk was produced the sampler's normalized chunk with its flag and guidance diagnostics;
     or only the decision frames (`frames="decisions"`), each with its control step, and then the
     cameras are rendered only there (what `qgf align` reads, at a fraction of the cost);
  4. stop at success / failure (simulator or operator) or at the timeout: `timeout_s` from the first
     motion, i.e. the first action of the first chunk (the paper's clock);
  5. save the episode (dataset finalized on disk), label it, append it to `qgf_session.json`.
Everything of an episode is written only after it ends, so Ctrl-C or a kill loses at most the
episode in progress and leaves the dataset readable.
"""

from __future__ import annotations

import contextlib
import signal
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Generator, Iterator, Protocol

import numpy as np

from qgf_core.errors import QGFError
from qgf_core.rollouts.dataset import FPS, rollout_frame
from qgf_core.files import write_json_atomic
from qgf_core.rollouts.labels import set_label
from qgf_core.rollouts.layout import GUIDANCE_FILE
from qgf_core.rollouts.session import EpisodeRecord, Session, write_session
from qgf_core.rollouts.sources import ChunkOutput, ChunkSource
from qgf_core.sim.configuration_sim import TASK

FRAME_MODES = ("all", "decisions")  # what a session stores: every frame, or the frames where a chunk was produced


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
    frames: str = "all"  # "all": store every frame; "decisions": only frames where a chunk was produced
    batch: int = 1  # simulator: episodes in flight per process, their decisions asked of the policy in one call

    def __post_init__(self) -> None:
        if self.scene_repeats < 1:
            raise QGFError(f"--scene-repeats must be at least 1 (got {self.scene_repeats}).")
        if self.workers < 1:
            raise QGFError(f"--workers must be at least 1 (got {self.workers}).")
        if self.episodes < 1:
            raise QGFError(f"--episodes must be at least 1 (got {self.episodes}).")
        if not 1 <= self.replan_every <= 50:
            raise QGFError(f"--replan-every must be between 1 and 50 actions of a 50-step chunk (got {self.replan_every}).")
        if self.timeout_s <= 0:
            raise QGFError(f"--timeout-s must be positive (got {self.timeout_s:g}).")
        if self.batch < 1:
            raise QGFError(f"--batch must be at least 1 (got {self.batch}).")
        if self.frames not in FRAME_MODES:
            raise QGFError(f"--frames must be one of {', '.join(FRAME_MODES)} (got {self.frames!r}).")


class Embodiment(Protocol):
    """What the loop drives: the simulator (`SimEmbodiment`) or a lerobot robot (`rollouts.robot`)."""

    source: str  # "sim" or "robot" (stored in the session)
    label_source: str  # who decides outcomes: "simulator" or "operator"
    episode_index: int  # index of the episode being recorded (set by the loop, shown to the operator)

    def reset(self, seed: int) -> dict[str, Any]: ...  # policy-keyed observation of the new episode
    def step(self, action: np.ndarray, observe: bool = True) -> tuple[dict[str, Any] | None, str | None]: ...  # next observation (None when not asked for), outcome if decided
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

    def step(self, action: np.ndarray, observe: bool = True) -> tuple[dict[str, Any] | None, str | None]:
        _, _, _, info = self.env.advance(action)
        if not observe:  # nobody looks at this frame: skip the two camera renders
            return None, info["outcome"]
        obs = self.env.observe()
        return policy_observation(obs["pixels"], obs["agent_pos"]), info["outcome"]

    def clock(self) -> float:
        return self.env.steps / self.fps  # the first step is the first motion

    def stop_requested(self, elapsed_s: float) -> bool:
        return False

    def final_outcome(self, outcome: str | None, steps: int) -> tuple[str, str]:
        return outcome or "timeout", "simulator"

    def close(self) -> None:
        self.env.close()


def episode_loop(embodiment: Embodiment, writer, *, seed: int, config: RecordConfig,
                 on_frame: Callable[[int, float], None] | None = None) -> Generator[dict[str, Any], ChunkOutput, EpisodeResult]:
    """One episode into the writer's buffer (not saved yet), as a coroutine: it yields each observation
    the policy must decide on and is sent the chunk back, so one driver can run episodes one at a time
    (`run_episode`) and another several in lockstep with batched decisions (`run_episodes_batched`).
    Returns the EpisodeResult. See the module docstring for the steps; seed: the scene seed.
    """
    started = time.perf_counter()
    observation = embodiment.reset(seed)
    queue: list[np.ndarray] = []
    result = EpisodeResult(outcome="timeout", label_source="clock", steps=0, duration_s=0.0, first_motion_frame=0)
    clock_start: float | None = None
    outcome: str | None = None
    every_frame = config.frames == "all"
    frame = 0
    while True:
        chunk: ChunkOutput | None = None
        if not queue:
            chunk = yield observation
            queue = list(np.asarray(chunk.actions, dtype=np.float32)[: config.replan_every])
            result.chunk_frames.append(frame)
            if chunk.diagnostics:
                result.diagnostics.append({"frame_index": frame, **chunk.diagnostics})
        action = queue.pop(0)
        if every_frame:
            writer.add_frame(rollout_frame(observation, action, chunk, config.task))
        elif chunk is not None:
            writer.add_frame(rollout_frame(observation, action, chunk, config.task, control_step=frame))
        if clock_start is None:  # the first action of the first chunk: the robot starts to move
            clock_start = embodiment.clock()
            result.first_motion_frame = frame
        # The next frame is looked at when it is stored or when the policy decides there (queue empty).
        observation, outcome = embodiment.step(action, observe=every_frame or not queue)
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


def run_episode(embodiment: Embodiment, source: ChunkSource, writer, *, seed: int, config: RecordConfig,
                on_frame: Callable[[int, float], None] | None = None, noise: int | None = None) -> EpisodeResult:
    """One episode, its chunks asked of `source` one at a time. seed: the scene seed; noise: the
    sampler-noise seed (default: the scene seed)."""
    loop = episode_loop(embodiment, writer, seed=seed, config=config, on_frame=on_frame)
    observation = next(loop)  # the scene is reset
    start_episode = getattr(source, "start_episode", None)
    if start_episode is not None:
        start_episode(seed if noise is None else noise)
    try:
        while True:
            observation = loop.send(source.next_chunk(observation, config.task))
    except StopIteration as done:
        return done.value


class FrameBuffer:
    """Stands in for the dataset writer while an episode runs beside others: keeps its frames until it is its turn."""

    def __init__(self):
        self.frames: list[dict] = []

    def add_frame(self, frame: dict) -> None:
        self.frames.append(frame)


def run_episodes_batched(embodiments: list[Embodiment], source, jobs: list[tuple[int, int, int]], config: RecordConfig,
                         finished: Callable[[int, FrameBuffer, EpisodeResult], None]) -> None:
    """Episodes `jobs` ((index, scene seed, noise seed), in order) with len(embodiments) of them in flight:
    whenever the episodes in flight all wait for a decision (they always do together: each runs until
    its next one), the policy is asked once for all their chunks (`source.next_chunks`). Each episode
    draws its noise from its own lane's generator, reseeded as the serial loop reseeds it, so its chunks
    do not depend on the others in the batch. `finished` gets the episodes strictly in job order."""
    lanes = [source.fork() for _ in embodiments]
    todo = iter(jobs)
    active: dict[int, list] = {}  # lane -> [job, loop, buffer, observation waiting for a chunk]
    done: dict[int, tuple] = {}
    order = [job[0] for job in jobs]

    def start(lane: int) -> None:
        job = next(todo, None)
        if job is None:
            return
        index, scene, noise = job
        embodiments[lane].episode_index = index
        buffer = FrameBuffer()
        loop = episode_loop(embodiments[lane], buffer, seed=scene, config=config)
        observation = next(loop)
        lanes[lane].start_episode(noise)
        active[lane] = [job, loop, buffer, observation]

    for lane in range(len(embodiments)):
        start(lane)
    while active:
        waiting = sorted(active)
        chunks = source.next_chunks([lanes[k] for k in waiting], [active[k][3] for k in waiting], config.task)
        for lane, chunk in zip(waiting, chunks):
            try:
                active[lane][3] = active[lane][1].send(chunk)
            except StopIteration as stop:
                job, _, buffer, _ = active.pop(lane)
                done[job[0]] = (buffer, stop.value)
                start(lane)
        while order and order[0] in done:  # write in episode order, as the serial loop would
            index = order.pop(0)
            finished(index, *done.pop(index))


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

    path = Path(root) / GUIDANCE_FILE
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
            frames=None if session.frames == "all" else len(result.chunk_frames),
        )
        session.episodes.append(record)
        write_session(root, session)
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
    run_episodes: Callable[[Any, RecordConfig, Callable[[EpisodeResult, int | None], None]], None] | None = None,
) -> SessionProgress:
    """Record `config.episodes` episodes after those already in the dataset; returns the figures.

    `run_episodes(writer, config, finished=...)`, when given, runs the episodes instead of the serial loop
    here and hands each result to `finished` in episode order: `qgf record --workers N` passes
    `parallel.record_parallel` with its worker factory, `--batch K` passes `record_batched` with more
    simulators (the command chooses; this module does not import the pool). The episodes are seeded
    like the serial loop, so the dataset is the same.
    """
    root = writer.root
    figures = SessionProgress()

    def finished(result: EpisodeResult, seed: int | None) -> None:
        save_episode(root, writer, session, result, seed)
        figures.done += 1
        figures.successes += result.outcome == "success"
        figures.steps += result.steps
        figures.wall_s += result.wall_s
        figures.results.append(result)
        if on_episode is not None:
            on_episode(figures)

    with sigterm_as_interrupt():
        if run_episodes is not None:
            run_episodes(writer, config, finished=finished)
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


def record_batched(writer, config: RecordConfig, finished: Callable[[EpisodeResult, int | None], None], *,
                   embodiment: Embodiment, embodiment_factory: Callable[[], Embodiment], source) -> None:
    """`config.episodes` episodes, `config.batch` of them in flight in this process, written in order
    (a `run_episodes` for `record_session`: `embodiment` is the command's simulator, `embodiment_factory`
    builds the others, `source` must offer `fork` and `next_chunks`)."""
    first = writer.num_episodes
    jobs = [(i, episode_seed(config.seed, i, config.scene_repeats), noise_seed(config.seed, i)) for i in range(first, first + config.episodes)]
    embodiments = [embodiment] + [embodiment_factory() for _ in range(min(config.batch, len(jobs)) - 1)]
    last = [time.perf_counter()]

    def write(index: int, buffer: FrameBuffer, result: EpisodeResult) -> None:
        try:
            for frame in buffer.frames:
                writer.add_frame(frame)
        except BaseException:
            writer.discard_episode()
            raise
        # Episodes in flight overlap: count each one's wall time from the previous episode's end, so the
        # figures' steps per second stay true.
        now = time.perf_counter()
        result.wall_s, last[0] = now - last[0], now
        finished(result, jobs[index - first][1])

    try:
        run_episodes_batched(embodiments, source, jobs, config, write)
    finally:
        for extra in embodiments[1:]:
            close = getattr(extra, "close", None)
            if close is not None:
                close()
