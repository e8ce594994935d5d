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

import collections
import contextlib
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
from qgf_core.sim.configuration_sim import ACTION_NAMES as SIM_ACTION_NAMES  # one spelling, in the sim layer
from qgf_core.sim.configuration_sim import CAMERAS as SIM_CAMERAS
from qgf_core.sim.configuration_sim import STATE_NAMES as SIM_STATE_NAMES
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
        if self.timeout_s <= 0:
            raise QGFError(f"--timeout-s must be positive (got {self.timeout_s:g}).")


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
        if config.workers > 1 and episode_factory is not None:
            _record_parallel(writer, config, episode_factory, finished)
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


class _FrameBuffer:
    """Stands in for the dataset writer inside a worker process: keeps the episode's frames to send back."""

    def __init__(self):
        self.frames: list[dict] = []

    def add_frame(self, frame: dict) -> None:
        self.frames.append(frame)


_WORKER: dict = {}


def _worker_start(factory) -> None:
    """Worker process start-up: build this process's own simulator and chunk source once."""
    import torch

    torch.set_num_threads(1)  # one core per worker; more threads only fight each other
    embodiment, source = factory()
    _WORKER.update(embodiment=embodiment, source=source)


def _worker_episode(job: tuple[int, int, int, RecordConfig]) -> tuple[int, list[dict], EpisodeResult]:
    index, scene, noise, config = job
    buffer = _FrameBuffer()
    embodiment = _WORKER["embodiment"]
    embodiment.episode_index = index
    result = run_episode(embodiment, _WORKER["source"], buffer, seed=scene, config=config, noise=noise)
    return index, buffer.frames, result


def _record_parallel(writer, config: RecordConfig, factory, finished: Callable[[EpisodeResult, int | None], None]) -> None:
    """Episodes in `config.workers` processes (spawned: no inherited rendering context or torch threads),
    each seeded exactly as the serial loop seeds it, and written here strictly in episode order."""
    import multiprocessing as mp

    first = writer.num_episodes
    jobs = [(i, episode_seed(config.seed, i, config.scene_repeats), noise_seed(config.seed, i), config)
            for i in range(first, first + config.episodes)]
    ctx = mp.get_context("spawn")
    workers = min(config.workers, len(jobs))
    pool = ctx.Pool(processes=workers, initializer=_worker_start, initargs=(factory,))
    # At most 2 episodes per worker in flight: writing is serial here, so without a bound the workers run
    # ahead and their finished episodes pile up in this process's memory (measured: +0.3 GB a minute).
    todo, in_flight = iter(jobs), collections.deque()

    def submit() -> None:
        job = next(todo, None)
        if job is not None:
            in_flight.append(pool.apply_async(_worker_episode, (job,)))

    try:
        for _ in range(2 * workers):
            submit()
        while in_flight:
            index, frames, result = in_flight.popleft().get()  # in order, while later ones run
            submit()
            if index != writer.num_episodes:
                raise QGFError(f"Episode {index} came back out of order (the dataset holds {writer.num_episodes}); nothing after it was written.")
            try:
                for frame in frames:
                    writer.add_frame(frame)
            except BaseException:
                writer.discard_episode()
                raise
            finished(result, jobs[index - first][1])
        pool.close()
    except BaseException:
        pool.terminate()  # unfinished episodes are dropped; every written one stays
        raise
    finally:
        pool.join()


# Fields of a session that must agree when --resume appends to it (field, how to name it to the user).
_RESUME_FIELDS = (
    ("condition", "--condition"), ("beta", "--beta"), ("replan_every", "--replan-every"),
    ("timeout_s", "--timeout-s"), ("source", "--robot-config"), ("distractor", "--distractor"), ("fps", "fps"),
)


def _fingerprint(identity: dict | None) -> str | None:
    return (identity or {}).get("fingerprint")


def resume_session(root: Path, wanted: Session, seed: int | None) -> Session:
    """The stored session of `root`, checked against this run's settings; episodes the dataset holds but
    the session missed (a kill between the two writes) get a record rebuilt from the dataset and labels."""
    from qgf_core.rollouts.dataset import episode_lengths
    from qgf_core.rollouts.labels import read_labels
    from qgf_core.rollouts.session import read_session

    stored = read_session(root)
    if _fingerprint(stored.policy) != _fingerprint(wanted.policy):
        raise QGFError(
            f"{root} was recorded with policy {stored.policy.get('name')!r} (fingerprint {_fingerprint(stored.policy)}), "
            f"not {wanted.policy.get('name')!r}; pass the same --policy or record into a new --name."
        )
    if _fingerprint(stored.critic) != _fingerprint(wanted.critic):
        raise QGFError(
            f"{root} was recorded with critic {(stored.critic or {}).get('name')!r}, not {(wanted.critic or {}).get('name')!r}; "
            "pass the same --critic or record into a new --name."
        )
    for name, option in _RESUME_FIELDS:
        if getattr(stored, name) != getattr(wanted, name):
            raise QGFError(
                f"{root} was recorded with {option} {getattr(stored, name)!r}, this run has {getattr(wanted, name)!r}; "
                "use the same settings to --resume or record into a new --name."
            )
    for key, option, default in (("scene_repeats", "--scene-repeats", 1), ("noise_scale", "--noise-scale", 1.0)):
        if stored.extra.get(key, default) != wanted.extra.get(key, default):
            raise QGFError(
                f"{root} was recorded with {option} {stored.extra.get(key, default)!r}, this run has {wanted.extra.get(key, default)!r}; "
                "use the same settings to --resume or record into a new --name."
            )
    if seed is not None and seed != stored.seed:
        raise QGFError(f"{root} was recorded with --seed {stored.seed}; leave --seed out (or pass {stored.seed}) to --resume.")
    known = {e.episode_index for e in stored.episodes}
    labels = read_labels(root)
    for index, length in enumerate(episode_lengths(root)):
        if index not in known:
            label = labels.get(index)
            stored.episodes.append(EpisodeRecord(
                episode_index=index,
                seed=episode_seed(stored.seed, index, stored.extra.get("scene_repeats", 1)) if stored.source == "sim" else None,
                sim_outcome=label.outcome if label is not None and label.source != "operator" else None,
                duration_s=round(length / stored.fps, 4), steps=length,
            ))
    stored.episodes.sort(key=lambda e: e.episode_index)
    write_session(root, stored)
    return stored


# ----------------------------------------------------------------------------- `qgf record` end to end



@dataclass
class RecordRequest:
    """Everything `qgf record` was asked for (the CLI fills it; tests may too)."""

    root: Path  # dataset directory (data/raw/<name>)
    episodes: int = 10  # episodes to record in this run
    policy: str | None = None  # checkpoint dir or hub id; None: the shipped simulator policy
    critic_dir: Path | None = None  # critic directory; None records the frozen baseline
    guidance: "GuidanceConfig | None" = None  # how the critic steers (beta, clip, ensemble, gate, best-of-N); None: the paper's defaults
    condition: str | None = None  # free-text tag stored in the session (None: baseline or qgf-beta<beta>)
    distractor: bool = False  # simulator tape-measure distractor
    seed: int | None = None  # session seed (None: 0, or the stored one with resume)
    timeout_s: float = 180.0  # the paper's clock
    replan_every: int = 50  # actions executed per chunk
    image_size: int = 64  # simulator camera size
    resume: bool = False  # append to an existing dataset
    device: str = "auto"  # torch device of the policy and critic
    robot_config: Path | None = None  # lerobot RobotConfig file: record on that robot
    server: str | None = None  # HOST:PORT of `qgf serve`: chunks come from there
    video: bool | None = None  # cameras as videos (None: images in sim, videos on a robot)
    workers: int = 1  # simulator: parallel episode processes (episodes still seeded and written in order)
    scene_repeats: int = 1  # simulator: K consecutive episodes share a scene (each its own sampler noise)
    noise_scale: float = 1.0  # multiply the sampler's initial noise (exploration for critic data; 1: stock)
    remote_source: Any = None  # with `server`: the connected qgf_core.serve.client.RemoteChunkSource
    outcome_from: list[str] | None = None  # robot: scripted operator answers (tests, unattended runs)
    prompt: Callable[[str], str] | None = None  # robot: how the operator is asked (default: the terminal)
    operator_stop: Callable[[int, float], bool] | None = None  # robot: scripted "end this episode now" (episode, s since first motion)


def _scripted_prompt(answers: list[str]) -> Callable[[str], str]:
    pending = list(answers)

    def prompt(question: str) -> str:
        if "outcome" not in question:
            return ""  # "press Enter to start"
        if not pending:
            raise QGFError("--outcome-from ran out of answers; give one outcome per episode.")
        return pending.pop(0)

    return prompt


def _terminal_prompt(question: str) -> str:
    from rich.prompt import Prompt

    return Prompt.ask(question, default="" if "Enter" in question else None) or ""


def _chunk_source(request: RecordRequest, seed: int):
    """(source, policy identity, critic identity, guidance dict, policy camera keys or None)."""
    from qgf_core.device import resolve_device

    if request.server is not None:
        # Built by the caller (qgf_cli imports qgf_core.serve.client): rollouts stays below serve.
        if request.remote_source is None:
            raise QGFError("--server needs a remote chunk source; record through `qgf record --server` (or pass RecordRequest.remote_source).")
        source = request.remote_source
        # What the server runs (policy, critic, guidance) is what this session records.
        return source, source.policy_identity, source.critic_identity, source.guidance, list(source.camera_keys) or None

    from qgf_core.policy import load_policy

    device = resolve_device(request.device)
    policy = load_policy(request.policy, device=device)
    critic, guidance, critic_id = _load_critic(request, policy, device)
    from qgf_core.rollouts.sources import LocalPolicySource

    source = LocalPolicySource(policy, critic=critic, guidance=guidance, seed=seed, noise_scale=request.noise_scale)
    return source, policy.identity, critic_id, (guidance.to_dict() if guidance else None), list(policy.camera_keys)


def _load_critic(request: RecordRequest, policy, device: str):
    """(critic or None, GuidanceConfig or None, critic identity or None) for an in-process source."""
    if request.critic_dir is None:
        return None, None, None
    from qgf_core.critic import critic_identity, load_critic
    from qgf_core.guidance import GuidanceConfig

    critic = load_critic(request.critic_dir, policy=policy.identity, token_form=policy.token_form, device=device)
    return critic, request.guidance or GuidanceConfig(), critic_identity(request.critic_dir)


@dataclass
class SimEpisodeFactory:
    """Builds (simulator embodiment, in-process chunk source) in a worker process: picklable settings only."""

    policy: str | None
    critic_dir: Path | None
    guidance: dict | None
    device: str
    seed: int
    noise_scale: float
    image_size: int
    distractor: bool
    timeout_s: float

    def __call__(self):
        from qgf_core.device import resolve_device
        from qgf_core.guidance import GuidanceConfig
        from qgf_core.policy import load_policy
        from qgf_core.rollouts.sources import LocalPolicySource
        from qgf_core.sim import BottleToBoxEnv, SimConfig

        device = resolve_device(self.device)
        policy = load_policy(self.policy, device=device)
        request = RecordRequest(root=Path("."), critic_dir=self.critic_dir,
                                guidance=GuidanceConfig.from_dict(self.guidance) if self.guidance else None)
        critic, guidance, _ = _load_critic(request, policy, device)
        source = LocalPolicySource(policy, critic=critic, guidance=guidance, seed=self.seed, noise_scale=self.noise_scale)
        env = BottleToBoxEnv(SimConfig(image_size=self.image_size, distractor=self.distractor, timeout_s=self.timeout_s))
        return SimEmbodiment(env), source


def _embodiment(request: RecordRequest, use_videos: bool | None):
    """(embodiment, features, robot_type)."""
    from qgf_core.rollouts.dataset import rollout_features

    if request.robot_config is not None:
        from qgf_core.rollouts.robot import RobotEmbodiment, load_robot_config, make_robot, robot_features

        robot = make_robot(load_robot_config(request.robot_config))
        videos = True if use_videos is None else use_videos
        hw, cameras, state_names, action_names = robot_features(robot, videos)
        features = rollout_features(cameras, state_names, action_names, use_videos=videos)
        for key in (k for k in hw if k.startswith("observation.images.")):
            features[key] = hw[key]  # keep lerobot-record's exact camera spec (depth flag)
        prompt = request.prompt or (_scripted_prompt(request.outcome_from) if request.outcome_from else _terminal_prompt)
        robot.connect()
        embodiment = RobotEmbodiment(robot, state_names, action_names, list(cameras), fps=FPS, prompt=prompt,
                                     keyboard=request.outcome_from is None and request.prompt is None,
                                     stop=request.operator_stop)
        return embodiment, features, robot.name

    from qgf_core.sim import BottleToBoxEnv, SimConfig

    env = BottleToBoxEnv(SimConfig(image_size=request.image_size, distractor=request.distractor, timeout_s=request.timeout_s))
    size = (request.image_size, request.image_size)
    features = rollout_features({cam: size for cam in SIM_CAMERAS}, list(SIM_STATE_NAMES), list(SIM_ACTION_NAMES),
                                use_videos=bool(use_videos))
    return SimEmbodiment(env), features, "qgf_sim"


def record(request: RecordRequest, console=None) -> SessionProgress:
    """`qgf record`: set up source, embodiment, dataset and session; record with a progress bar."""
    from qgf_core import __version__
    from qgf_core.progress import progress
    from qgf_core.rollouts.dataset import RolloutWriter
    from qgf_core.rollouts.recovery import open_recording
    from qgf_core.rollouts.session import read_session

    request.resume = open_recording(request.root, resume=request.resume, episodes=request.episodes, console=console)  # torn episode rolled back
    seed = request.seed
    if request.resume and seed is None:
        seed = read_session(request.root).seed
    seed = 0 if seed is None else int(seed)
    parallel = request.workers > 1 and request.robot_config is None and request.server is None
    config = RecordConfig(episodes=request.episodes, seed=seed, replan_every=request.replan_every, timeout_s=request.timeout_s,
                          scene_repeats=request.scene_repeats, workers=request.workers if parallel else 1)
    if request.noise_scale != 1.0 and request.server is not None:
        raise QGFError("--noise-scale applies to the in-process sampler; leave it out with --server.")
    if not (request.noise_scale > 0) or request.noise_scale == float("inf"):
        raise QGFError(f"--noise-scale must be a positive number (got {request.noise_scale}).")
    source, policy_id, critic_id, guidance, policy_cameras = _chunk_source(request, seed)
    embodiment, features, robot_type = _embodiment(request, request.video)
    factory = None
    if parallel:
        factory = SimEpisodeFactory(policy=request.policy, critic_dir=request.critic_dir, guidance=guidance, device=request.device,
                                    seed=seed, noise_scale=request.noise_scale, image_size=request.image_size,
                                    distractor=request.distractor, timeout_s=request.timeout_s)
    beta = (guidance or {}).get("beta")
    beta = None if critic_id is None or beta is None else (float(beta) if beta != "inf" else float("inf"))
    condition = request.condition or (f"qgf-beta{beta:g}" if critic_id is not None else "baseline")
    try:
        recorded = [k.removeprefix("observation.images.") for k in features if k.startswith("observation.images.")]
        if policy_cameras is not None:
            missing = [k for k in policy_cameras if k.removeprefix("observation.images.") not in recorded]
            if missing:
                raise QGFError(f"The policy needs cameras {missing} but the {embodiment.source} gives {recorded}; name the robot's cameras like the policy's.")
        session = Session(
            condition=condition, policy=policy_id, critic=critic_id, beta=beta, guidance=guidance, seed=seed,
            replan_every=request.replan_every, timeout_s=request.timeout_s, fps=FPS, source=embodiment.source,
            distractor=request.distractor if embodiment.source == "sim" else False,
            extra={k: v for k, v in {"server": request.server, "robot_type": robot_type,
                                     "robot_config": str(request.robot_config) if request.robot_config else None,
                                     "scene_repeats": request.scene_repeats if request.scene_repeats != 1 else None,
                                     "noise_scale": request.noise_scale if request.noise_scale != 1.0 else None}.items() if v},
            qgf_version=__version__,
        )
        writer = RolloutWriter(request.root, features, fps=FPS, robot_type=robot_type, resume=request.resume)
        if request.resume:
            session = resume_session(request.root, session, request.seed)
        else:
            write_session(request.root, session)  # a session file from the start, so --resume works after a kill
        with progress(console) as bar:
            task = bar.add_task(f"record {request.root.name}", total=config.episodes, info="0 successes")

            def on_episode(figures: SessionProgress) -> None:
                bar.update(task, completed=figures.done,
                           info=f"{figures.successes} successes, {figures.steps_per_s:.0f} steps/s")

            def on_frame(figures: SessionProgress, frames: int, wall_s: float) -> None:
                rate = (figures.steps + frames) / max(figures.wall_s + wall_s, 1e-9)
                bar.update(task, info=f"{figures.successes} successes, {rate:.0f} steps/s (episode frame {frames})")

            return record_session(embodiment, source, writer, session, config, on_episode=on_episode,
                                  on_frame=None if parallel else on_frame, episode_factory=factory)
    finally:
        for part in (embodiment, source):
            close = getattr(part, "close", None)
            if close is not None:
                close()
